"""pfd-handover-value: uncertainty-triggered hand-over against hand-over at random times, same budget.

    pfd-handover-value --policy smolvla_mw4 --suite mw4 --shift pos --episodes-per-task 10

What it measures (issue 14, point 6): on a Meta-World shift, how many of the
policy's failures a hand-over to the scripted expert at the monitor's first
alarm avoids, how many successes it loses and how many expert frames it
collects, against hand-overs at random times with the same number of
hand-overs. Everything is paired on the same episodes:

1. **Threshold.** ``--calib-episodes-per-task`` monitored in-distribution
   episodes (shift ``none``, seeds from `HANDOVER_CALIB_SEED_BASE`), split
   conformal on the successes' U_max at ``--alpha`` (`CalibrationRecord`,
   at least 19 successes for alpha 0.05); or ``--calibration FILE`` /
   ``--threshold X``.
2. **Policy alone.** The monitored policy runs every evaluation episode under
   the shift (seeds from `HANDOVER_EVAL_SEED_BASE`, the formula of
   `collect_seed`) to success or the time limit, with `collect.run_episode`
   (the live code of ``pfd-collect``, no alarm): its executed actions, the
   observed hand state and a digest of every frame, the U_t trace.
3. **Replay check.** Meta-World under MuJoCo is deterministic: each
   episode's recorded actions are replayed from ``env.reset(seed)`` with
   rendering, and every observation (hand state and frame) and the episode's
   end must equal the recording, else the run stops.
4. **Outcome table.** For every inference t of every episode at which a
   hand-over can happen, the env is replayed to the hand-over frame
   ``h = (t - 1) * n_action_steps + 1`` (the alarm's frame still executes the
   policy's action, as ``pfd-collect --handover`` does; the hand state there
   is checked against the recording) and the expert (`expert_handover`) acts
   until success or the time limit: success, expert frames. Env steps only,
   no policy inference.
5. **Strategies**, read off the table: ``uncertainty`` hands over at the
   first inference with U_t > threshold; the random strategies make exactly
   as many hand-overs (the budget: one hand-over is one call on the expert),
   ``--draws`` seeded draws each: ``random-episode`` picks that many
   episodes uniformly and a hand-over inference uniformly within each,
   ``random-rate`` raises an alarm at every inference with one constant
   probability, blind to the state, keeping the draws with exactly that many
   hand-overs (it reaches long episodes more often, as a real random alarm
   would). Expert frames are an outcome, not matched.

Writes under ``--out`` (default ``~/.cache/pfd_gym/handover/<policy>_<shift>``):
``calibration.json`` (the record), ``calibration_episodes.json``,
``episodes.json`` (policy alone), ``outcomes.json`` (the table), each reused
by a later run with the same settings (``--fresh`` redoes them);
``handover_value.md`` (the tables), ``handover_value.png`` (failures avoided
and expert frames against the number of hand-overs, the uncertainty strategy
swept over thresholds, the random ones with their 95% ranges) and
``handover_value.json`` (all numbers).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import time
import warnings
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pfd_gym.seeds import HANDOVER_CALIB_SEED_BASE, HANDOVER_EVAL_SEED_BASE

from .collect import MonitorOptions, _recording, collect_seed, expert_handover, load_policy, run_episode
from .record import ACTION_KEY, IMAGE_KEY, STATE_KEY

DEFAULT_HANDOVER_HOME = Path("~/.cache/pfd_gym/handover")
REPORT_FILE = "handover_value.md"
PLOT_FILE = "handover_value.png"
RESULT_FILE = "handover_value.json"
#: the strategies compared, in the tables' order
STRATEGIES = ("uncertainty", "random-episode", "random-rate")
#: render nothing after reset (hand-over replays need no images)
NO_RENDER = 10**9


class ReplayMismatch(RuntimeError):
    """Replaying an episode's recorded actions did not reproduce its recorded observations."""


def frame_digest(image: np.ndarray) -> str:
    """A short digest of one uint8 frame (shape and bytes)."""
    image = np.ascontiguousarray(image, dtype=np.uint8)
    return hashlib.sha1(repr(image.shape).encode() + image.tobytes()).hexdigest()[:16]


@dataclass
class Scene:
    """The env every episode of a run uses (the policy's training image size and camera)."""

    shift: str = "pos"
    strength: float | None = None
    image_size: int = 64
    camera: str = "oblique"
    max_episode_steps: int = 200

    def make(self, task: str, *, shift: str | None = None, render_every: int = 1):
        import gymnasium as gym

        import pfd_gym.envs  # noqa: F401  (registers the env)

        return gym.make(
            "pfd_gym/MetaWorld-v0",
            task=task,
            shift=self.shift if shift is None else shift,
            strength=self.strength,
            image_size=self.image_size,
            camera=self.camera,
            max_episode_steps=self.max_episode_steps,
            render_every=render_every,
        )


@dataclass
class PolicyEpisode:
    """One policy-alone monitored episode: what a replay needs and what the monitor saw."""

    task: str  # the Meta-World task name
    task_index: int
    seed: int
    length: int
    success: bool
    n_action_steps: int
    actions: list[list[float]]  # executed a_t, float32 values
    states: list[list[float]]  # observed agent_pos o_t (hand x, y, z, gripper), float32 values
    frames: list[str]  # frame_digest of each observed image o_t
    raw_score_trace: list[float]
    score_trace: list[float]

    @property
    def max_score(self) -> float:
        return max(self.score_trace) if self.score_trace else math.nan

    def handover_frames(self) -> list[int]:
        """h_t for inference t = 1..T: the frame from which the expert acts after an alarm at t.

        ``None``-free: only the inferences after whose alarm frame the episode
        goes on (an alarm on the episode's last frame hands nothing over).
        """
        n = self.n_action_steps
        return [(t - 1) * n + 1 for t in range(1, len(self.score_trace) + 1) if (t - 1) * n + 1 < self.length]

    def first_alarm(self, threshold: float) -> int | None:
        from pfd_gym.metrics import first_alarm

        return first_alarm(self.score_trace, threshold)


def policy_episode(frames: list[dict], ep, task: str, task_index: int, n_action_steps: int) -> PolicyEpisode:
    """A `PolicyEpisode` of Meta-World task `task` from `collect.run_episode`'s output."""
    return PolicyEpisode(
        task=task,
        task_index=int(task_index),
        seed=int(ep.seed),
        length=int(ep.length),
        success=bool(ep.success),
        n_action_steps=int(n_action_steps),
        actions=[np.asarray(f[ACTION_KEY], np.float32).tolist() for f in frames],
        states=[np.asarray(f[STATE_KEY], np.float32).tolist() for f in frames],
        frames=[frame_digest(f[IMAGE_KEY]) for f in frames],
        raw_score_trace=list(ep.raw_score_trace),
        score_trace=list(ep.score_trace),
    )


def run_policy_alone(
    loaded,
    options: MonitorOptions,
    tasks,
    episodes_per_task: int,
    scene: Scene,
    *,
    first_seed: int,
    shift: str | None = None,
    progress: bool = True,
    desc: str = "policy alone",
) -> list[PolicyEpisode]:
    """The monitored policy on every episode, no alarm (scores only), with `collect.run_episode`."""
    from tqdm import tqdm

    from pfd_gym.wrapper import PFDMonitorWrapper

    mon = options.build(loaded)
    n = int(loaded.policy.config.n_action_steps)
    episodes: list[PolicyEpisode] = []
    bar = tqdm(total=episodes_per_task * len(tasks), desc=desc, unit="ep", disable=not progress)
    try:
        for j, task in enumerate(tasks):
            wrapper = PFDMonitorWrapper(
                scene.make(task, shift=shift), loaded.policy, mon, threshold=math.inf, window=options.window
            )
            try:
                for e in range(episodes_per_task):
                    frames, ep = run_episode(wrapper, loaded, collect_seed(j, e, first_seed))
                    episodes.append(policy_episode(frames, ep, task, j, n))
                    bar.update(1)
                    bar.set_postfix(task=task, success=ep.success)
            finally:
                wrapper.close()
    finally:
        bar.close()
    return episodes


def _check_observation(episode: PolicyEpisode, t: int, obs: dict, frames: bool) -> None:
    state = np.asarray(obs["agent_pos"], np.float32)
    if not np.array_equal(state, np.asarray(episode.states[t], np.float32)):
        raise ReplayMismatch(
            f"seed {episode.seed}: the replayed hand state at frame {t} is {state.tolist()}, the recording's "
            f"{episode.states[t]}"
        )
    if frames and frame_digest(obs["pixels"]) != episode.frames[t]:
        raise ReplayMismatch(f"seed {episode.seed}: the replayed image at frame {t} differs from the recording's")


def verify_replay(env, episode: PolicyEpisode) -> None:
    """Replay the recorded actions from ``env.reset(seed)``; every observation and the end must be the recording's.

    ``env`` must render every frame (``render_every=1``) so that the images
    are compared too. Raises `ReplayMismatch`.
    """
    obs, info = env.reset(seed=episode.seed)
    success = False
    for t, action in enumerate(episode.actions):
        _check_observation(episode, t, obs, frames=True)
        obs, _, terminated, truncated, info = env.step(np.asarray(action, np.float32))
        success = success or bool(info.get("is_success", False))
        if (terminated or truncated) != (t == episode.length - 1):
            raise ReplayMismatch(f"seed {episode.seed}: the replay ended at frame {t}, the recording after {episode.length}")
    if success != episode.success:
        raise ReplayMismatch(f"seed {episode.seed}: replay success {success}, recorded {episode.success}")


@dataclass
class HandoverOutcome:
    """Hand-over after an alarm at inference ``t``: the expert acts from frame ``frame`` on."""

    t: int
    frame: int
    success: bool
    length: int  # frames in the episode with the hand-over

    @property
    def expert_frames(self) -> int:
        return self.length - self.frame


def handover_outcome(env, episode: PolicyEpisode, frame: int, expert: Callable[[dict], np.ndarray]) -> tuple[bool, int]:
    """(success, episode length) when the expert acts from `frame` on: the recorded actions before it, then the expert.

    The hand state at `frame` is checked against the recording (`ReplayMismatch`).
    """
    if not 1 <= frame < episode.length:
        raise ValueError(f"a hand-over frame must lie in [1, {episode.length - 1}], got {frame}")
    obs, info = env.reset(seed=episode.seed)
    for t in range(frame):
        obs, _, terminated, truncated, info = env.step(np.asarray(episode.actions[t], np.float32))
        if terminated or truncated:
            raise ReplayMismatch(f"seed {episode.seed}: the replay ended at frame {t}, before the hand-over at {frame}")
    _check_observation(episode, frame, obs, frames=False)
    length, success = frame, False
    while True:
        obs, _, terminated, truncated, info = env.step(expert(info))
        length += 1
        success = success or bool(info.get("is_success", False))
        if terminated or truncated:
            return success, length


def episode_outcomes(episode: PolicyEpisode, scene: Scene, verify: bool = True) -> list[HandoverOutcome]:
    """Verify one episode's replay (with images) and the outcome of a hand-over at each of its inferences."""
    if verify:
        env = scene.make(episode.task, render_every=1)
        try:
            verify_replay(env, episode)
        finally:
            env.close()
    env = scene.make(episode.task, render_every=NO_RENDER)
    expert = expert_handover(episode.task)
    try:
        out = []
        for t, frame in enumerate(episode.handover_frames(), start=1):
            success, length = handover_outcome(env, episode, frame, expert)
            out.append(HandoverOutcome(t=t, frame=frame, success=success, length=length))
        return out
    finally:
        env.close()


def _outcomes_job(args) -> list[dict]:
    warnings.filterwarnings("ignore", message="Constant")  # Meta-World's expert gains
    episode, scene, verify = args
    return [asdict(o) for o in episode_outcomes(PolicyEpisode(**episode), Scene(**scene), verify)]


def outcome_table(
    episodes: list[PolicyEpisode], scene: Scene, *, workers: int = 1, verify: bool = True, progress: bool = True
) -> list[list[HandoverOutcome]]:
    """`episode_outcomes` of every episode, in order (``workers`` > 1: that many spawned processes)."""
    from tqdm import tqdm

    jobs = [(asdict(e), asdict(scene), verify) for e in episodes]
    bar = tqdm(total=len(jobs), desc="hand-over outcomes", unit="ep", disable=not progress)
    try:
        if workers <= 1:
            results = []
            for job in jobs:
                results.append(_outcomes_job(job))
                bar.update(1)
        else:
            import multiprocessing

            # spawn: a GL context inherited through fork hangs (pfd_gym.envs)
            with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
                results = []
                for r in pool.map(_outcomes_job, jobs):
                    results.append(r)
                    bar.update(1)
    finally:
        bar.close()
    return [[HandoverOutcome(**o) for o in rows] for rows in results]


# ----------------------------------------------------------------- strategies


@dataclass
class Table:
    """The outcome table as arrays: episode e, candidate c (inference c + 1)."""

    policy_success: np.ndarray  # (N,) bool
    candidates: np.ndarray  # (N,) int: inferences at which a hand-over can happen
    success: np.ndarray  # (N, C) bool, False where c >= candidates[e]
    expert_frames: np.ndarray  # (N, C) int, 0 where c >= candidates[e]

    @classmethod
    def build(cls, episodes: list[PolicyEpisode], outcomes: list[list[HandoverOutcome]]) -> "Table":
        n = len(episodes)
        width = max([len(o) for o in outcomes] + [1])
        success = np.zeros((n, width), bool)
        frames = np.zeros((n, width), np.int64)
        for e, rows in enumerate(outcomes):
            for c, o in enumerate(rows):
                success[e, c], frames[e, c] = o.success, o.expert_frames
        return cls(
            policy_success=np.array([ep.success for ep in episodes], bool),
            candidates=np.array([len(o) for o in outcomes], np.int64),
            success=success,
            expert_frames=frames,
        )

    def evaluate(self, choice: np.ndarray) -> dict[str, np.ndarray]:
        """Counts for hand-over choices ``(D, N)`` (candidate index, -1 = no hand-over): arrays of length D."""
        choice = np.atleast_2d(np.asarray(choice, np.int64))
        handed = choice >= 0
        if (choice >= self.candidates[None, :]).any():
            raise ValueError("a choice names a hand-over the episode cannot make")
        idx = np.where(handed, choice, 0)
        rows = np.arange(choice.shape[1])[None, :]
        after = np.where(handed, self.success[rows, idx], self.policy_success[None, :])
        ps = self.policy_success[None, :]
        return {
            "handovers": handed.sum(1),
            "failures_avoided": (~ps & after).sum(1),
            "successes_lost": (ps & ~after).sum(1),
            "successes": after.sum(1),
            "expert_frames": np.where(handed, self.expert_frames[rows, idx], 0).sum(1),
        }


def uncertainty_choice(episodes: list[PolicyEpisode], table: Table, threshold: float) -> np.ndarray:
    """Hand over at the first alarm (U_t > threshold), where the episode goes on after the alarm's frame."""
    choice = np.full(len(episodes), -1, np.int64)
    for e, ep in enumerate(episodes):
        t = ep.first_alarm(threshold)
        if t is not None and t <= table.candidates[e]:
            choice[e] = t - 1
    return choice


def random_episode_choices(table: Table, budget: int, draws: int, rng: np.random.Generator) -> np.ndarray:
    """`budget` episodes drawn uniformly (among those that can hand over), a uniform inference within each."""
    eligible = table.candidates > 0
    budget = min(int(budget), int(eligible.sum()))
    n = len(table.candidates)
    keys = np.where(eligible[None, :], rng.random((draws, n)), np.inf)
    chosen = np.zeros((draws, n), bool)
    if budget:
        picks = np.argsort(keys, axis=1)[:, :budget]
        np.put_along_axis(chosen, picks, True, axis=1)
    within = np.floor(rng.random((draws, n)) * np.maximum(table.candidates, 1)[None, :]).astype(np.int64)
    return np.where(chosen, within, -1)


def alarm_rate_for(table: Table, budget: int) -> float:
    """The per-inference alarm probability p with sum_e P(alarm before episode e ends) = budget."""
    c = table.candidates[table.candidates > 0].astype(float)
    if budget <= 0:
        return 0.0
    if budget >= len(c):
        return 1.0
    lo, hi = 0.0, 1.0
    for _ in range(100):
        p = (lo + hi) / 2
        if (1 - (1 - p) ** c).sum() < budget:
            lo = p
        else:
            hi = p
    return (lo + hi) / 2


def random_rate_choices(
    table: Table, budget: int, draws: int, rng: np.random.Generator, max_tries: int = 200
) -> np.ndarray:
    """A state-blind alarm at every inference with one probability p; the draws with exactly `budget` hand-overs.

    p is `alarm_rate_for` the budget; a budget of every episode that can hand
    over needs p = 1, so then every episode hands over at its first inference.
    """
    n = len(table.candidates)
    eligible = table.candidates > 0
    budget = min(int(budget), int(eligible.sum()))
    p = alarm_rate_for(table, budget)
    if p <= 0.0:
        return np.full((draws, n), -1, np.int64)
    if p >= 1.0:
        return np.tile(np.where(eligible, 0, -1), (draws, 1))
    kept: list[np.ndarray] = []
    have = 0
    for _ in range(max_tries):
        first = rng.geometric(p, size=(4 * draws, n)) - 1  # 0-based index of the first alarm
        choice = np.where(first < table.candidates[None, :], first, -1)
        good = choice[(choice >= 0).sum(1) == budget]
        kept.append(good)
        have += len(good)
        if have >= draws:
            return np.concatenate(kept)[:draws]
    raise RuntimeError(f"random-rate: fewer than {draws} draws with exactly {budget} hand-overs in {max_tries} tries")


def summarize(counts: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """Mean and the 2.5 / 97.5 percentiles of each count over the draws."""
    return {
        k: {"mean": float(v.mean()), "lo": float(np.percentile(v, 2.5)), "hi": float(np.percentile(v, 97.5))}
        for k, v in counts.items()
    }


def compare(
    episodes: list[PolicyEpisode], table: Table, threshold: float, *, draws: int = 2000, seed: int = 0
) -> dict[str, Any]:
    """The policy alone, the uncertainty strategy at `threshold` and both random strategies at its budget."""
    none = table.evaluate(np.full(len(episodes), -1))
    unc_choice = uncertainty_choice(episodes, table, threshold)
    unc = {k: int(v[0]) for k, v in table.evaluate(unc_choice).items()}
    budget = unc["handovers"]
    rng = np.random.default_rng(np.random.SeedSequence([0x68616E64, int(seed)]))  # "hand"
    out: dict[str, Any] = {
        "episodes": len(episodes),
        "policy_alone": {
            "successes": int(none["successes"][0]),
            "failures": int(len(episodes) - none["successes"][0]),
        },
        # failures that a hand-over at some inference turns into a success: the most any strategy can avoid
        "rescuable_failures": int(((~table.policy_success) & table.success.any(axis=1)).sum()),
        "rescuable_failures_at_first_frame": int(((~table.policy_success) & table.success[:, 0]).sum()),
        "threshold": float(threshold),
        "budget": budget,
        "draws": int(draws),
        "draw_seed": int(seed),
        "uncertainty": unc,
        "uncertainty_choice": unc_choice.tolist(),
    }
    for name, make in (("random-episode", random_episode_choices), ("random-rate", random_rate_choices)):
        counts = table.evaluate(make(table, budget, draws, rng))
        out[name] = summarize(counts)
        out[name]["p_at_least_uncertainty"] = {
            "failures_avoided": float((counts["failures_avoided"] >= unc["failures_avoided"]).mean()),
            "net": float(
                (counts["failures_avoided"] - counts["successes_lost"]
                 >= unc["failures_avoided"] - unc["successes_lost"]).mean()
            ),
        }
        if name == "random-rate":
            out[name]["alarm_rate"] = alarm_rate_for(table, budget)
    return out


def sweep(
    episodes: list[PolicyEpisode], table: Table, *, draws: int = 500, seed: int = 1
) -> dict[str, Any]:
    """Every threshold (the uncertainty strategy's curve) and every budget (the random strategies' curves)."""
    values = np.unique(np.concatenate([np.asarray(e.score_trace, float) for e in episodes if e.score_trace] + [[0.0]]))
    thresholds = np.concatenate([[-np.inf], values])  # below all: every episode at its first inference
    unc = [{"threshold": float(d), **{k: int(v[0]) for k, v in table.evaluate(uncertainty_choice(episodes, table, d)).items()}}
           for d in thresholds]
    rng = np.random.default_rng(np.random.SeedSequence([0x73776565, int(seed)]))  # "swee"
    budgets = range(int((table.candidates > 0).sum()) + 1)
    curves = {}
    for name, make in (("random-episode", random_episode_choices), ("random-rate", random_rate_choices)):
        curves[name] = [{**summarize(table.evaluate(make(table, m, draws, rng))), "handovers": m} for m in budgets]
    return {"uncertainty": unc, **curves, "draws": int(draws)}


# ---------------------------------------------------------------- the command


@dataclass
class HandoverConfig:
    """Everything a run depends on (a stage's cached output is reused only when its part of this is equal)."""

    policy: str = "smolvla_mw4"
    tasks: list[str] = field(default_factory=list)
    shift: str = "pos"
    strength: float | None = None
    episodes_per_task: int = 10
    calib_episodes_per_task: int = 6
    alpha: float = 0.05
    first_seed: int = HANDOVER_EVAL_SEED_BASE
    calib_first_seed: int = HANDOVER_CALIB_SEED_BASE
    max_episode_steps: int = 200
    monitor: MonitorOptions = field(default_factory=MonitorOptions)
    draws: int = 2000
    draw_seed: int = 0
    curve_draws: int = 500


def _load_stage(path: Path, key: dict) -> Any:
    key = json.loads(json.dumps(key))  # as stored (tuples become lists)
    if path.exists():
        data = json.loads(path.read_text())
        if data.get("key") == key:
            return data["value"]
    return None


def _save_stage(path: Path, key: dict, value: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"key": key, "value": value}))


def calibrate(loaded, cfg: HandoverConfig, scene: Scene, *, progress: bool = True):
    """(CalibrationRecord, its episodes): split conformal on the successes' U_max of in-distribution episodes."""
    from pfd_gym.calibration import CalibrationRecord, min_calibration_rollouts, settings_for
    from pfd_gym.monitors import describe_policy

    episodes = run_policy_alone(
        loaded, cfg.monitor, cfg.tasks, cfg.calib_episodes_per_task, scene,
        first_seed=cfg.calib_first_seed, shift="none", progress=progress, desc="calibration (in distribution)",
    )
    u_max = [e.max_score for e in episodes if e.success]
    if len(u_max) < min_calibration_rollouts(cfg.alpha):
        raise ValueError(
            f"{len(u_max)} of {len(episodes)} in-distribution calibration episodes succeeded; split conformal at "
            f"alpha {cfg.alpha} needs {min_calibration_rollouts(cfg.alpha)}: raise --calib-episodes-per-task"
        )
    mon = cfg.monitor.build(loaded)
    record = CalibrationRecord.from_scores(
        u_max, cfg.alpha, settings_for(mon, cfg.monitor.window), policy=describe_policy(loaded.policy)
    )
    return record, episodes


def measure(
    cfg: HandoverConfig,
    out: str | Path,
    *,
    threshold=None,
    workers: int = 1,
    fresh: bool = False,
    progress: bool = True,
    plot: bool = True,
    loaded=None,
) -> dict[str, Any]:
    """Run (or reuse) every stage and write the report; returns the result (also ``handover_value.json``).

    `threshold`: None (calibrate here), a float, a `CalibrationRecord` or a path to one.
    `loaded`: an already loaded policy (`LoadedPolicy`) instead of loading ``cfg.policy``.
    """
    from pfd_gym.calibration import CalibrationRecord, settings_for
    from pfd_gym.wrapper.tap import resolve_threshold

    out = Path(out).expanduser()
    out.mkdir(parents=True, exist_ok=True)
    loaded = load_policy(cfg.policy if loaded is None else loaded)
    recording = _recording(loaded)
    scene = Scene(
        shift=cfg.shift,
        strength=cfg.strength,
        image_size=int(loaded.image_size or 64),
        camera=recording.get("camera", "oblique"),
        max_episode_steps=cfg.max_episode_steps,
    )
    mon = cfg.monitor.build(loaded)
    settings = settings_for(mon, cfg.monitor.window)
    base_key = {"policy": cfg.policy, "settings": settings, "scene": asdict(scene), "tasks": list(cfg.tasks)}
    timings: dict[str, float] = {}

    # 1. the threshold
    calibration: dict[str, Any]
    if threshold is None:
        key = {**base_key, "episodes_per_task": cfg.calib_episodes_per_task, "first_seed": cfg.calib_first_seed,
               "alpha": cfg.alpha}
        cached = None if fresh else _load_stage(out / "calibration_episodes.json", key)
        start = time.perf_counter()
        if cached is not None and (out / "calibration.json").exists():
            record = CalibrationRecord.load(out / "calibration.json", monitor=settings)
            calib_episodes = [PolicyEpisode(**e) for e in cached]
        else:
            record, calib_episodes = calibrate(loaded, cfg, scene, progress=progress)
            record.save(out / "calibration.json")
            _save_stage(out / "calibration_episodes.json", key, [asdict(e) for e in calib_episodes])
        timings["calibration"] = time.perf_counter() - start
        delta = float(record.threshold)
        calibration = {
            "source": "calibrated here",
            "file": str(out / "calibration.json"),
            "episodes": len(calib_episodes),
            "successes": int(sum(e.success for e in calib_episodes)),
            "alpha": cfg.alpha,
            "first_seed": cfg.calib_first_seed,
            "episodes_per_task": cfg.calib_episodes_per_task,
        }
    else:
        delta = float(resolve_threshold(threshold, mon, cfg.monitor.window))
        calibration = {"source": str(threshold) if isinstance(threshold, str | Path) else "given"}

    # 2. the policy alone under the shift
    key = {**base_key, "episodes_per_task": cfg.episodes_per_task, "first_seed": cfg.first_seed}
    cached = None if fresh else _load_stage(out / "episodes.json", key)
    start = time.perf_counter()
    if cached is not None:
        episodes = [PolicyEpisode(**e) for e in cached]
    else:
        episodes = run_policy_alone(
            loaded, cfg.monitor, cfg.tasks, cfg.episodes_per_task, scene, first_seed=cfg.first_seed,
            progress=progress, desc=f"policy alone ({cfg.shift})",
        )
        _save_stage(out / "episodes.json", key, [asdict(e) for e in episodes])
    timings["policy_alone"] = time.perf_counter() - start

    # 3.-4. replay check and the outcome table (env steps only)
    key = {**key, "expert": "metaworld scripted (expert_handover)"}
    cached = None if fresh else _load_stage(out / "outcomes.json", key)
    start = time.perf_counter()
    if cached is not None:
        outcomes = [[HandoverOutcome(**o) for o in rows] for rows in cached]
    else:
        outcomes = outcome_table(episodes, scene, workers=workers, progress=progress)
        _save_stage(out / "outcomes.json", key, [[asdict(o) for o in rows] for rows in outcomes])
    timings["outcomes"] = time.perf_counter() - start

    # 5. the strategies
    table = Table.build(episodes, outcomes)
    result = compare(episodes, table, delta, draws=cfg.draws, seed=cfg.draw_seed)
    curves = sweep(episodes, table, draws=cfg.curve_draws, seed=cfg.draw_seed + 1)
    result.update(
        {
            "config": {**asdict(cfg), "monitor": cfg.monitor.to_dict()},
            "scene": asdict(scene),
            "monitor_settings": settings,
            "calibration": calibration,
            "env_steps": int(sum(sum(o.length for o in rows) for rows in outcomes)
                             + sum(e.length for e in episodes)),
            "seconds": {k: round(v, 1) for k, v in timings.items()},
            "per_episode": per_episode_rows(episodes, outcomes, table, result_choice=result["uncertainty_choice"]),
            "curves": curves,
        }
    )
    (out / RESULT_FILE).write_text(json.dumps(result, indent=1))
    (out / REPORT_FILE).write_text(report(result))
    if plot:
        plot_curves(result, out / PLOT_FILE)
    return result


def per_episode_rows(episodes, outcomes, table: Table, result_choice) -> list[dict[str, Any]]:
    rows = []
    for e, (ep, outs) in enumerate(zip(episodes, outcomes)):
        c = result_choice[e]
        rows.append(
            {
                "task": ep.task,
                "seed": ep.seed,
                "frames": ep.length,
                "inferences": len(ep.score_trace),
                "policy_success": ep.success,
                "u_max": ep.max_score,
                "first_alarm": None if c < 0 else c + 1,
                "handover_frame": None if c < 0 else outs[c].frame,
                "success_after": ep.success if c < 0 else outs[c].success,
                "expert_frames": 0 if c < 0 else outs[c].expert_frames,
                "rescue_rate": float(np.mean([o.success for o in outs])) if outs else math.nan,
            }
        )
    return rows


def _range(s: dict[str, float], digits: int = 1) -> str:
    return f"{s['mean']:.{digits}f} [{s['lo']:.0f}, {s['hi']:.0f}]"


def report(result: dict[str, Any]) -> str:
    """The Markdown report of `measure`'s result."""
    cfg = result["config"]
    pa = result["policy_alone"]
    n = result["episodes"]
    unc = result["uncertainty"]
    cal = result["calibration"]
    lines = [
        f"# Hand-over value: `{cfg['policy']}` on {', '.join(cfg['tasks'])}, shift `{cfg['shift']}`",
        "",
        f"{n} episodes ({cfg['episodes_per_task']} per task, seeds from {cfg['first_seed']}), at most "
        f"{result['scene']['max_episode_steps']} steps. Policy alone: {pa['successes']} successes, "
        f"**{pa['failures']} failures**, of which {result['rescuable_failures']} succeed after a hand-over at some "
        f"inference (the most any strategy can avoid; {result['rescuable_failures_at_first_frame']} when handed over "
        f"at frame 1).",
        "",
    ]
    if cal["source"] == "calibrated here":
        lines.append(
            f"Threshold {result['threshold']:.6g}: split conformal at alpha {cal['alpha']} on the U_max of the "
            f"{cal['successes']} successful of {cal['episodes']} in-distribution episodes "
            f"({cal['episodes_per_task']} per task, seeds from {cal['first_seed']})."
        )
    else:
        lines.append(f"Threshold {result['threshold']:.6g} ({cal['source']}).")
    lines += [
        "",
        f"Budget: **{result['budget']} hand-overs** (the uncertainty strategy's count); each random strategy makes "
        f"exactly as many, {result['draws']} seeded draws (seed {result['draw_seed']}), mean [2.5%, 97.5%].",
        "",
        "| strategy | hand-overs | failures avoided | successes lost | successes (of "
        f"{n}) | expert frames | expert frames / hand-over |",
        "|---|---|---|---|---|---|---|",
        f"| policy alone | 0 | - | - | {pa['successes']} | 0 | - |",
    ]
    per = unc["expert_frames"] / unc["handovers"] if unc["handovers"] else math.nan
    lines.append(
        f"| uncertainty (first alarm) | {unc['handovers']} | {unc['failures_avoided']} | {unc['successes_lost']} | "
        f"{unc['successes']} | {unc['expert_frames']} | {per:.1f} |"
    )
    for name, label in (("random-episode", "random episodes, uniform time"),
                        ("random-rate", "random alarm, constant rate")):
        r = result[name]
        per = r["expert_frames"]["mean"] / result["budget"] if result["budget"] else math.nan
        lines.append(
            f"| {label} | {result['budget']} | {_range(r['failures_avoided'])} | {_range(r['successes_lost'])} | "
            f"{_range(r['successes'])} | {_range(r['expert_frames'], 0)} | {per:.1f} |"
        )
    lines += [""]
    for name in ("random-episode", "random-rate"):
        p = result[name]["p_at_least_uncertainty"]
        lines.append(
            f"- `{name}`: P(random avoids at least as many failures as uncertainty) = {p['failures_avoided']:.3f}; "
            f"P(at least as many net, avoided minus lost) = {p['net']:.3f}"
            + (f"; alarm rate {result[name]['alarm_rate']:.4f} per inference" if "alarm_rate" in result[name] else "")
            + "."
        )
    lines += [
        "",
        "Per episode (uncertainty strategy; rescue rate: the share of its possible hand-over inferences after "
        "which the expert succeeds):",
        "",
        "| task | seed | frames | policy alone | U_max | first alarm | hand-over frame | after hand-over | "
        "expert frames | rescue rate |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["per_episode"]:
        lines.append(
            f"| {r['task']} | {r['seed']} | {r['frames']} | {'success' if r['policy_success'] else 'failure'} | "
            f"{r['u_max']:.4g} | {r['first_alarm'] or '-'} | {r['handover_frame'] or '-'} | "
            f"{'success' if r['success_after'] else 'failure'} | {r['expert_frames']} | {r['rescue_rate']:.2f} |"
        )
    s = result["seconds"]
    lines += [
        "",
        f"Env steps simulated: {result['env_steps']:,}. Seconds: "
        + ", ".join(f"{k} {v}" for k, v in s.items())
        + " (a reused stage counts its loading time).",
        "",
    ]
    return "\n".join(lines)


def plot_curves(result: dict[str, Any], path: str | Path) -> Path:
    """Failures avoided and expert frames against the number of hand-overs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = result["curves"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, key, label in ((axes[0], "failures_avoided", "failures avoided"), (axes[1], "expert_frames", "expert frames")):
        for name, color in (("random-episode", "tab:gray"), ("random-rate", "tab:orange")):
            pts = curves[name]
            m = [p["handovers"] for p in pts]  # the budget (every draw makes exactly that many)
            ax.plot(m, [p[key]["mean"] for p in pts], color=color, label=f"{name} (mean, 95% range)")
            ax.fill_between(m, [p[key]["lo"] for p in pts], [p[key]["hi"] for p in pts], color=color, alpha=0.2)
        unc = sorted(curves["uncertainty"], key=lambda p: (p["handovers"], p[key]))
        ax.plot([p["handovers"] for p in unc], [p[key] for p in unc], "o", ms=3, color="tab:blue",
                label="uncertainty, every threshold")
        u = result["uncertainty"]
        ax.plot([u["handovers"]], [u[key]], "*", ms=14, color="tab:red", label="uncertainty, calibrated threshold")
        if key == "failures_avoided":
            ax.axhline(result["rescuable_failures"], ls="--", color="k", lw=0.8, label="rescuable failures")
        ax.set_xlabel("hand-overs")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="upper left")
    cfg = result["config"]
    fig.suptitle(f"{cfg['policy']}, shift {cfg['shift']}: {result['episodes']} episodes, "
                 f"{result['policy_alone']['failures']} failures of the policy alone", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> None:
    from pfd_gym.envs import suite_tasks

    parser = argparse.ArgumentParser(prog="pfd-handover-value", description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="smolvla_mw4", help="shipped checkpoint name or checkpoint directory")
    parser.add_argument("--suite", default="mw4")
    parser.add_argument("--tasks", default=None, help="comma-separated tasks (overrides --suite)")
    parser.add_argument("--shift", default="pos", help="pos, env or obj (or none)")
    parser.add_argument("--strength", type=float, default=None)
    parser.add_argument("--episodes-per-task", type=int, default=10)
    parser.add_argument("--calib-episodes-per-task", type=int, default=6,
                        help="in-distribution episodes per task for the threshold (>= 19 successes in all)")
    parser.add_argument("--alpha", type=float, default=0.05)
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--calibration", default=None, help="use this calibration record instead of calibrating")
    group.add_argument("--threshold", type=float, default=None, help="use this threshold instead of calibrating")
    parser.add_argument("--monitor", default="pfd", help="pfd or sampling")
    parser.add_argument("--sigma", type=float, default=None)
    parser.add_argument("--num-variants", type=int, default=5)
    parser.add_argument("--rank", type=int, default=64)
    parser.add_argument("--monitor-seed", type=int, default=0)
    parser.add_argument("--window", type=int, default=5)
    parser.add_argument("--max-episode-steps", type=int, default=200)
    parser.add_argument("--first-seed", type=int, default=HANDOVER_EVAL_SEED_BASE)
    parser.add_argument("--calib-first-seed", type=int, default=HANDOVER_CALIB_SEED_BASE)
    parser.add_argument("--draws", type=int, default=2000, help="random draws at the uncertainty strategy's budget")
    parser.add_argument("--curve-draws", type=int, default=500, help="random draws per budget for the plot")
    parser.add_argument("--draw-seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=1, help="processes for the hand-over replays")
    parser.add_argument("--out", default=None, help="default: ~/.cache/pfd_gym/handover/<policy>_<shift>")
    parser.add_argument("--fresh", action="store_true", help="redo every stage instead of reusing its output")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore", message="Constant")  # Meta-World's expert gains

    cfg = HandoverConfig(
        policy=args.policy,
        tasks=args.tasks.split(",") if args.tasks else list(suite_tasks(args.suite)),
        shift=args.shift,
        strength=args.strength,
        episodes_per_task=args.episodes_per_task,
        calib_episodes_per_task=args.calib_episodes_per_task,
        alpha=args.alpha,
        first_seed=args.first_seed,
        calib_first_seed=args.calib_first_seed,
        max_episode_steps=args.max_episode_steps,
        monitor=MonitorOptions(args.monitor, args.sigma, args.num_variants, args.rank, args.monitor_seed, args.window),
        draws=args.draws,
        draw_seed=args.draw_seed,
        curve_draws=args.curve_draws,
    )
    out = Path(args.out) if args.out else DEFAULT_HANDOVER_HOME / f"{Path(args.policy).name}_{args.shift}"
    threshold = args.calibration if args.calibration else args.threshold
    result = measure(cfg, out, threshold=threshold, workers=args.workers, fresh=args.fresh,
                     progress=not args.no_progress)
    print(report(result))
    print(f"report, plot and numbers: {out.expanduser()}")


if __name__ == "__main__":
    main()
