"""The three kinds of shard work, each a plain function of its parameters that writes one file.

- ``record``: run a block of seeds of one (policy, task, shift) with the base
  policy while an `InputRecorder` keeps every inference's inputs and noise;
- ``fit``: fit one monitor (ACE, PCA-KMeans, RND) on the reference set and
  keep its learned state;
- ``score``: score the recorded inferences of one recording shard with one
  monitor (`score_rollouts`), giving raw u_t traces;
- ``embed``: the policy's embedding e_t of every recorded inference of one
  shard (what PCA-KMeans and RND read), for the baselines matched in it.

Jobs run in the main process or in worker processes; they depend only on
their parameters (torch runs with a fixed number of threads), so where they
run does not change what they write.
"""

from __future__ import annotations

import math
import os
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from ..files import read_pickle, write_atomic, write_json, write_pickle
from ..monitors import InputRecorder, RecordedRollout, ReferenceSet, load_rollouts, make_monitor, save_rollouts, score_rollouts
from ..policies.loading import load_policy


def init_worker() -> None:
    """Process set-up before any job: offline hubs, quiet warnings, GL chosen before mujoco loads."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    warnings.filterwarnings("ignore")
    import pfd_gym.envs  # noqa: F401  (registers the env, picks MUJOCO_GL)


class _Threads:
    def __init__(self, n: int):
        self.n = n

    def __enter__(self):
        self.saved = torch.get_num_threads()
        torch.set_num_threads(self.n)

    def __exit__(self, *exc):
        torch.set_num_threads(self.saved)


def run_job(job: dict) -> dict:
    """Run one job (``kind``, ``params``, ``out``); returns what it did."""
    start = time.perf_counter()
    init_worker()
    with _Threads(job["params"].get("threads", 1)), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        info = {"record": record, "fit": fit, "score": score, "embed": embed}[job["kind"]](job["params"], Path(job["out"]))
    return {"kind": job["kind"], "out": job["out"], "seconds": time.perf_counter() - start, **(info or {})}


# --------------------------------------------------------------------------- recording
def _policy_batch(batch: dict) -> dict:
    """The policy's inputs only (to_policy_batch also carries the env transition's bookkeeping keys)."""
    return {k: v for k, v in batch.items() if k.startswith("observation.") or k == "task"}


def _compress(rollout: RecordedRollout) -> None:
    """Images in [0, 1] that are exactly k/255 are stored as uint8 (lossless, 4x smaller)."""
    keys = set()
    for inference in rollout.inferences:
        for key, value in list(inference.batch.items()):
            if "image" not in key or not isinstance(value, torch.Tensor) or value.dtype != torch.float32:
                continue
            u8 = (value * 255).round().clamp(0, 255).to(torch.uint8)
            if torch.equal(u8.to(torch.float32) / 255, value):
                inference.batch[key] = u8
                keys.add(key)
    rollout.meta["uint8_keys"] = sorted(keys)


def decompress(rollout: RecordedRollout) -> RecordedRollout:
    keys = set(rollout.meta.get("uint8_keys", ()))
    for inference in rollout.inferences:
        for key in keys:
            value = inference.batch.get(key)
            if isinstance(value, torch.Tensor) and value.dtype == torch.uint8:
                inference.batch[key] = value.to(torch.float32) / 255  # as lerobot's preprocess_observation
    return rollout


def load_shard(path: str | Path, seeds=None) -> list[RecordedRollout]:
    rollouts = [decompress(r) for r in load_rollouts(path)]
    if seeds is not None:
        wanted = set(int(s) for s in seeds)
        rollouts = [r for r in rollouts if r.seed in wanted]
    return rollouts


def make_env(params: dict, render_every: int = 1):
    """The env of a recording shard; ``render_every``: the policy's camera cadence (it changes no frame it reads)."""
    import gymnasium as gym

    from ..envs import ENV_ID

    return gym.make(
        ENV_ID,
        task=params["task"],
        shift=params["shift"],
        strength=params["strength"],
        image_size=params["image_size"],
        max_episode_steps=params["max_episode_steps"],
        terminate_on_success=not params.get("fixed_length", False),
        render_every=render_every,
    )


def run_episode(wrapper, loaded, recorder: InputRecorder, seed: int, frames: list | None = None,
                successes: list | None = None):
    """One closed-loop episode under the recorder; (env success, steps, last info).

    ``successes`` receives the env's ``is_success`` of every step (what a
    fixed-length episode does after its first success).
    """
    from ..policies import to_policy_batch

    policy, pre, post = loaded.policy, loaded.preprocessor, loaded.postprocessor
    obs, info = wrapper.reset(seed=seed)
    policy.reset()
    torch.manual_seed(seed)
    task = info["task"]
    prefix = f"{recorder.name}_inference"
    count, steps, success = 0, 0, False
    while True:
        batch = _policy_batch(to_policy_batch({k: v[None] for k, v in obs.items()}, pre, task))
        with torch.inference_mode():
            action = post(policy.select_action(batch))
        pixels = obs["pixels"]
        obs, _, terminated, truncated, info = wrapper.step(action[0].cpu().numpy())
        steps += 1
        success = success or bool(info["is_success"])
        if successes is not None:
            successes.append(bool(info["is_success"]))
        if frames is not None and info[prefix] > count:  # this step's action came from a new inference
            frames.extend([pixels] * (info[prefix] - count))
        count = info[prefix]
        if terminated or truncated:
            return success, steps, info


def label(rule: str, seed: int, env_success: bool) -> bool:
    if rule == "seed_parity":
        return seed % 2 == 0
    return bool(env_success)


def record(params: dict, out: Path) -> dict:
    from ..wrapper import PFDMonitorWrapper

    loaded = load_policy(params["policy"])
    # the policy reads the camera once per n_action_steps steps: render only those frames
    env = make_env(params, render_every=int(getattr(loaded.policy.config, "n_action_steps", 1) or 1))
    recorder = InputRecorder(loaded.policy)
    wrapper = PFDMonitorWrapper(env, loaded.policy, recorder, threshold=math.inf)
    rollouts, summary = [], []
    try:
        for seed in params["seeds"]:
            frames: list[np.ndarray] = []
            flags: list[bool] = []
            env_success, steps, _ = run_episode(wrapper, loaded, recorder, int(seed), frames, flags)
            # after the first success (fixed-length episodes go on): the share of steps still successful
            first = flags.index(True) + 1 if env_success else None
            after = flags[first:] if first is not None else []
            outcome = {"first_success_step": first, "final_success": bool(flags[-1]) if flags else False,
                       "success_kept": float(np.mean(after)) if after else None}
            success = label(params["label_rule"], int(seed), env_success)
            rollout = recorder.finish(
                success=success,
                seed=int(seed),
                task=params["task"],
                shift=params["shift"],
                strength=params["strength"],
                env_success=bool(env_success),
                steps=steps,
                **outcome,
                frames=torch.from_numpy(np.stack(frames)) if frames else torch.zeros(0, dtype=torch.uint8),
            )
            if len(rollout.inferences) != len(frames):
                raise RuntimeError(f"{len(rollout.inferences)} inferences but {len(frames)} frames")
            _compress(rollout)
            rollouts.append(rollout)
            summary.append({"seed": int(seed), "success": success, "env_success": bool(env_success),
                            "steps": steps, "inferences": len(rollout.inferences), **outcome})
    finally:
        wrapper.close()
    write_atomic(out, lambda tmp: save_rollouts(rollouts, tmp))
    params = {k: v for k, v in params.items() if k != "root"}
    write_json(summary_path(out), {"params": params, "rollouts": summary})
    return {"rollouts": len(rollouts)}


def summary_path(out: str | Path) -> Path:
    return Path(out).with_suffix(".json")


# --------------------------------------------------------------------------- monitors
def build_monitor(loaded, spec: dict):
    """The monitor of ``spec`` (``method`` plus its keyword arguments) for a loaded policy.

    Built by `pfd_gym.monitors.make_monitor` with the policy's processors, as
    the wrapper and the plugin build it; ACE on Meta-World gets delta
    positions at the env's action scale.  Raises ``ValueError`` where a method
    does not apply (Sampling and ACE for a deterministic policy).
    """
    from ..envs import METAWORLD_ACTION_SCALE

    kwargs = {k: v for k, v in spec.items() if k != "method"}
    if spec["method"] == "ensemble":  # the spec names the members (and their fingerprints): load them
        from ..policies.checkpoints import ensemble_member_dir

        kwargs.pop("member_ids", None)
        kwargs["members"] = [load_policy(str(ensemble_member_dir(m))).policy for m in kwargs["members"]]
    if spec["method"] == "ace":
        kwargs.setdefault("scale", METAWORLD_ACTION_SCALE)
    return make_monitor(
        spec["method"], loaded.policy, preprocessor=loaded.preprocessor, postprocessor=loaded.postprocessor, **kwargs
    )


def load_fitted(loaded, spec: dict, path: str | Path):
    """The monitor of ``spec`` with the state a ``fit`` job stored (refused if fitted on other weights)."""
    return build_monitor(loaded, spec).load_fitted_state(read_pickle(path))


def _resolve(params: dict, rel: str) -> Path:
    """A path of the output directory from its relative form (parameters never hold the root)."""
    return Path(params["root"]) / rel


def reference_set(params: dict) -> ReferenceSet:
    rollouts = []
    for shard in params["reference"]:
        rollouts.extend(load_shard(_resolve(params, shard["path"]), shard["seeds"]))
    return ReferenceSet(rollouts)


def fit(params: dict, out: Path) -> dict:
    loaded = load_policy(params["policy"])
    monitor = build_monitor(loaded, params["spec"])
    reference = reference_set(params)
    monitor.fit(reference)
    write_pickle(out, monitor.fitted_state())
    return {"rollouts": len(reference)}


def score(params: dict, out: Path) -> dict:
    loaded = load_policy(params["policy"])
    if params.get("fit"):
        monitor = load_fitted(loaded, params["spec"], _resolve(params, params["fit"]))
    else:
        monitor = build_monitor(loaded, params["spec"])
    rollouts = load_shard(_resolve(params, params["shard"]), params["seeds"])
    raw = score_rollouts(monitor, rollouts, max_batch=params.get("score_batch", 32))
    params = {k: v for k, v in params.items() if k != "root"}
    write_json(out, {"params": params, "scores": {str(r.seed): [float(x) for x in u] for r, u in zip(rollouts, raw)}})
    return {"rollouts": len(rollouts)}


def embed(params: dict, out: Path) -> dict:
    """e_t (T, D) of every rollout of a shard, float32, by seed (`pfd_gym.monitors.EmbeddingMonitor.embed`)."""
    from ..monitors import EmbeddingMonitor

    loaded = load_policy(params["policy"])
    monitor = EmbeddingMonitor(loaded.policy)
    rollouts = load_shard(_resolve(params, params["shard"]), params["seeds"])
    out_rows = {}
    for rollout in rollouts:
        monitor.reset(seed=rollout.seed, num_entries=1)
        rows = [monitor.embed(batch, noise)[1].cpu().numpy() for batch, noise in rollout.batches(params.get("score_batch", 32))]
        out_rows[int(rollout.seed)] = (np.concatenate(rows) if rows else np.zeros((0, 0))).astype(np.float32)
    write_pickle(out, out_rows)
    return {"rollouts": len(rollouts)}
