"""pfd-collect: a monitored policy collects Meta-World episodes into a LeRobotDataset.

    pfd-collect --policy smolvla_mw4 --suite mw4 --shift pos --episodes-per-task 5 \\
        --calibration calib.json --terminate-on-alarm --root /tmp/collected
    pfd-collect --policy smolvla_mw4 --tasks drawer-open-v3 --threshold 0.01 --handover --root /tmp/dagger

The policy drives ``pfd_gym/MetaWorld-v0`` through `PFDMonitorWrapper`; each
frame (the observation the policy saw and the action executed on it) carries
the monitor's score columns (`pfd_gym.data.columns`). At the first alarm the
episode either ends (``--terminate-on-alarm``: its last frame is the alarm's
frame, the episode is saved with end reason ``alarm``) or, with
``--handover``, the env's scripted expert drives the rest of it and its frames
are marked ``intervention`` (end reason ``hand-over``). The threshold comes
from a calibration record (checked against the monitor and the policy's
weights, as ``lerobot-eval --monitor.calibration`` does) or ``--threshold``.

Seeds (`pfd_gym.seeds`): episode ``e`` of the ``j``-th task runs with env seed
``COLLECT_SEED_BASE + SEEDS_PER_TASK * j + e`` (``--first-seed`` moves the
base). The env seed is also the monitor's episode number and seeds the
generation noise of every inference (`inference_noise`), so that
`pfd_gym.data.score_dataset` can replay the very same computation from the
recorded frames.
"""

from __future__ import annotations

import json
import math
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pfd_gym.policies.loading import load_policy
from pfd_gym.seeds import COLLECT_SEED_BASE, SEEDS_PER_TASK

from . import columns as C
from .durable import DurableEpisodes, full_disk_error, nothing_recorded, recover_dataset, write_json_atomic
from .record import ACTION_KEY, FPS, IMAGE_KEY, STATE_KEY, dataset_features
from .video import video_backend

#: File next to lerobot's meta/ files that says how a collected dataset was made (and the live traces).
COLLECT_INFO = "meta/pfd_gym_collect.json"
#: First word of the generation-noise seed sequence (keeps it apart from the factors' (seed, episode) streams).
NOISE_STREAM = 0x6E6F6973  # "nois"


def collect_seed(task_number: int, episode: int, first_seed: int = COLLECT_SEED_BASE) -> int:
    """The env seed of collected `episode` of the `task_number`-th task."""
    return int(first_seed) + SEEDS_PER_TASK * int(task_number) + int(episode)


def inference_noise(monitor, episode_seed: int, inference: int) -> torch.Tensor | None:
    """z0 of the `inference`-th (1-based) inference of an episode: a function of the seed and the index only.

    ``None`` for a deterministic policy (ACT). A standard normal of the
    policy's noise shape for batch 1, drawn on the CPU from a generator seeded
    by ``(NOISE_STREAM, episode_seed, inference)``, so that a replay draws it
    again without the live run's global RNG state.
    """
    shape = monitor.adapter.noise_shape(1)
    if shape is None:
        return None
    entropy = np.random.SeedSequence([NOISE_STREAM, int(episode_seed) & 0xFFFFFFFF, int(inference)])
    generator = torch.Generator(device="cpu").manual_seed(int(entropy.generate_state(1, dtype=np.uint64)[0] >> 1))
    noise = torch.randn(shape, generator=generator, device="cpu")
    device = next(monitor.policy.parameters()).device
    return noise.to(device)


def policy_inputs(batch: dict) -> dict:
    """The policy's inputs only (a pre-processed batch also carries bookkeeping keys)."""
    return {k: v for k, v in batch.items() if k.startswith("observation.") or k == "task"}


@dataclass
class MonitorOptions:
    """The monitor a collection (and its replay) runs: `pfd_gym.monitors.make_monitor` name and keywords."""

    name: str = "pfd"
    sigma: float | None = None
    num_variants: int = 5
    rank: int = 64
    seed: int = 0
    window: int = 5
    aggregate: str = "padded_mean"  # how U_t is made from u_t (pfd_gym.scoring.AGGREGATES)
    baseline: str | None = None  # pfd_gym.baseline.parse_baseline's BY[:FORM]; needs ``reference``
    reference: str | None = None  # a directory holding a reference set (reference.pt) for ``baseline``

    def build(self, loaded):
        from pfd_gym.monitors import MONITORS, make_monitor

        if self.name not in MONITORS:
            raise ValueError(f"unknown monitor {self.name!r}; choose from {', '.join(MONITORS)}")
        if MONITORS[self.name].requires_reference:
            raise ValueError(
                f"monitor {self.name!r} needs a reference set; pfd-collect and pfd-score-dataset run "
                f"monitors without one (pfd, sampling)"
            )
        kwargs: dict[str, Any] = {"num_variants": self.num_variants, "seed": self.seed}
        if self.name == "pfd":
            kwargs.update(sigma=self.sigma, rank=self.rank)
        if self.baseline and not self.reference:
            raise ValueError(f"baseline={self.baseline!r} is fitted on a reference set: give reference=<dir holding "
                             "reference.pt> (lerobot-eval --monitor.record_reference=<dir> writes one)")
        monitor = make_monitor(self.name, loaded.policy, preprocessor=loaded.preprocessor,
                               postprocessor=loaded.postprocessor, baseline=self.baseline or None, **kwargs)
        if self.baseline:
            from pfd_gym.monitors import ReferenceSet

            monitor.fit(ReferenceSet.load(Path(self.reference).expanduser() / "reference.pt"))
        return monitor

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class CollectedEpisode:
    """What the live run saw of one episode (also written to `COLLECT_INFO`)."""

    episode_index: int
    task: str
    seed: int
    length: int
    end_reason: str
    success: bool
    raw_score_trace: list[float]
    score_trace: list[float]
    first_alarm: int | None
    handover_frame: int | None = None

    @property
    def max_score(self) -> float:
        return max(self.score_trace) if self.score_trace else math.nan


@dataclass
class CollectResult:
    dataset: Any
    episodes: list[CollectedEpisode]
    info: dict = field(default_factory=dict)


def expert_handover(task: str) -> Callable[[dict], np.ndarray]:
    """The env's scripted Meta-World expert as a hand-over callback: ``info -> action``."""
    from pfd_gym.envs import make_expert

    expert = make_expert(task)
    return lambda info: np.clip(np.asarray(expert.get_action(info["state"]), dtype=np.float32), -1.0, 1.0)


def run_episode(
    wrapper,
    loaded,
    seed: int,
    *,
    handover: Callable[[dict], np.ndarray] | None = None,
) -> tuple[list[dict], CollectedEpisode]:
    """One monitored episode: (its frames without ``task``, what the monitor saw).

    Frame t holds o_t, the executed a_t and the wrapper's ``info`` of that
    step. With ``handover`` the callback drives every step after the first
    alarm (``info`` of the last step in, action out).
    """
    from pfd_gym.policies import to_policy_batch

    policy, pre, post = loaded.policy, loaded.preprocessor, loaded.postprocessor
    monitor = wrapper.monitor
    name = monitor.name
    n = int(policy.config.n_action_steps)
    stochastic = monitor.adapter.noise_shape(1) is not None
    obs, info = wrapper.reset(seed=seed)
    policy.reset()
    task = info["task"]
    frames: list[dict] = []
    handed_at: int | None = None
    success = False
    k = 0  # policy-driven steps so far
    while True:
        t = len(frames)
        if handed_at is None:
            batch = policy_inputs(to_policy_batch({key: v[None] for key, v in obs.items()}, pre, task))
            kwargs = {}
            if stochastic and k % n == 0:
                kwargs["noise"] = inference_noise(monitor, seed, k // n + 1)
            with torch.inference_mode():
                action = post(policy.select_action(batch, **kwargs))[0].cpu().numpy().astype(np.float32)
        else:
            action = np.asarray(handover(info), dtype=np.float32)
        image, state = obs["pixels"], np.asarray(obs["agent_pos"], dtype=np.float32)
        obs, reward, terminated, truncated, info = wrapper.step(action)
        if handed_at is None:
            if info[f"{name}_inference"] != k // n + 1:
                raise RuntimeError(
                    f"the policy ran {info[f'{name}_inference']} inferences in {k + 1} steps; pfd-collect expects "
                    f"one every n_action_steps = {n} steps (a policy that refills its action queue otherwise "
                    f"cannot be replayed by pfd-score-dataset)"
                )
            k += 1
        success = success or bool(info.get("is_success", False))
        frames.append(
            {
                IMAGE_KEY: image,
                STATE_KEY: state,
                ACTION_KEY: action,
                **C.monitor_frame(info, name),
                "_intervention": handed_at is not None,
                "_reward": float(reward),
                "_success": bool(info.get("is_success", False)),
                "_done": bool(terminated or truncated),
            }
        )
        if handover is not None and handed_at is None and info[f"{name}_alarm"] and not (terminated or truncated):
            handed_at = t + 1  # the expert drives from the next frame on
        if terminated or truncated:
            break
    summary = info[f"{name}_episode"]
    # the order every recorder uses (columns.end_reason): an alarm that ended the episode on its success step wins
    reason = C.end_reason(alarm=bool(info.get(f"{name}_terminated")), handover=handed_at is not None, success=success)
    episode = CollectedEpisode(
        episode_index=-1,
        task=task,
        seed=int(seed),
        length=len(frames),
        end_reason=reason,
        success=bool(success),
        raw_score_trace=[float(x) for x in summary["raw_score_trace"]],
        score_trace=[float(x) for x in summary["score_trace"]],
        first_alarm=summary["first_alarm"],
        handover_frame=handed_at,
    )
    return frames, episode


def _add_episode(dataset, frames: list[dict], episode: CollectedEpisode) -> None:
    for f in frames:
        extra = C.episode_frame(
            intervention=f.pop("_intervention"),
            reward=f.pop("_reward"),
            success=f.pop("_success"),
            done=f.pop("_done"),
            seed=episode.seed,
            end_reason=episode.end_reason,
        )
        dataset.add_frame({**f, **extra, "task": episode.task})
    dataset.save_episode()


def video_encoder(quality: str):
    """lerobot's encoder settings: ``"near-lossless"`` (pfd-record's, h264 yuv444p crf 0) or ``"default"`` (lerobot's own)."""
    if quality == "default":
        return {}
    if quality == "near-lossless":
        from lerobot.configs.video import RGBEncoderConfig

        return {"rgb_encoder": RGBEncoderConfig(vcodec="h264", pix_fmt="yuv444p", crf=0, g=2)}
    raise ValueError(f"video quality must be 'near-lossless' or 'default', got {quality!r}")


def collect(
    root: str | Path,
    policy,
    tasks: list[str] | tuple[str, ...],
    episodes_per_task: int,
    *,
    shift: str = "none",
    strength: float | None = None,
    threshold=None,
    terminate_on_alarm: bool = False,
    handover: bool | Callable[[str], Callable[[dict], np.ndarray]] = False,
    monitor: MonitorOptions | None = None,
    image_size: int | None = None,
    camera: str | None = None,
    max_episode_steps: int = 200,
    use_videos: bool = False,
    video_quality: str = "near-lossless",
    first_seed: int = COLLECT_SEED_BASE,
    repo_id: str | None = None,
    overwrite: bool = False,
    resume: bool = False,
    on_error: str = "stop",
    progress: bool = True,
) -> CollectResult:
    """Run the monitored `policy` for `episodes_per_task` episodes per task; write a LeRobotDataset at `root`.

    `policy`: a shipped checkpoint name, a checkpoint directory, a tiny random
    policy name or a loaded `LoadedPolicy`. `threshold`: a float, a
    `CalibrationRecord` or a path to one (checked against the monitor and the
    weights), or None (scores only, no alarm). `handover`: ``True`` hands over
    to the task's scripted expert at the first alarm (`expert_handover`); a
    callable ``task -> (info -> action)`` supplies another one. Every episode
    is kept, whatever its end. Returns the finalised dataset and the live
    traces (also in ``meta/pfd_gym_collect.json``).

    Every episode is durable once saved (`pfd_gym.data.durable`): a crash loses
    at most the episode in progress. ``resume=True`` (``--resume``) recovers a
    crashed or stopped collection at `root` made with the same arguments and
    collects only the episodes it lacks; seeds being a function of the episode,
    the result is the dataset an uninterrupted run writes.

    `on_error` (`pfd_gym.wrapper.tap.ON_ERROR`): what happens when the monitor
    cannot score an inference. ``"stop"`` ends the collection with the error
    (the finished episodes are kept); ``"continue"`` executes the policy's own
    chunk and records the inference as unscored (NaN in the score columns).
    """
    import gymnasium as gym
    from lerobot.datasets import LeRobotDataset
    from tqdm import tqdm

    import pfd_gym.envs  # noqa: F401  (registers the env)
    from pfd_gym.calibration import settings_for
    from pfd_gym.wrapper import PFDMonitorWrapper
    from pfd_gym.wrapper.tap import resolve_threshold

    if terminate_on_alarm and handover:
        raise ValueError("terminate_on_alarm and handover exclude each other: the alarm either ends the episode or hands it over")
    if (terminate_on_alarm or handover) and threshold is None:
        raise ValueError("terminate_on_alarm and handover need a threshold (a calibration record or a float)")
    loaded = load_policy(policy)
    options = monitor or MonitorOptions()
    recording = loaded.recording
    image_size = int(image_size or loaded.image_size or 64)
    camera = camera or recording.get("camera", "oblique")
    image_feature = loaded.policy.config.input_features.get(IMAGE_KEY)
    if image_feature is not None and tuple(image_feature.shape)[-1] != image_size:
        raise ValueError(f"the policy takes {tuple(image_feature.shape)[-1]} px images, not {image_size}")

    mon = options.build(loaded)
    # A record made for another policy or other monitor settings is refused here, before anything is written.
    threshold = math.inf if threshold is None else resolve_threshold(threshold, mon, options.window, options.aggregate)

    root = Path(root).expanduser()
    if resume and overwrite:
        raise ValueError("resume and overwrite exclude each other: resume continues the collection at root, "
                         "overwrite replaces it")
    settings = {
        "policy": loaded.name,
        "policy_type": loaded.type,
        "n_action_steps": int(loaded.policy.config.n_action_steps),
        "monitor": options.to_dict(),
        "monitor_settings": settings_for(mon, options.window, options.aggregate),
        "threshold": None if math.isinf(threshold) else float(threshold),
        "terminate_on_alarm": bool(terminate_on_alarm),
        "handover": bool(handover),
        "tasks": list(tasks),
        "episodes_per_task": int(episodes_per_task),
        "shift": shift,
        "strength": strength,
        "image_size": image_size,
        "camera": camera,
        "max_episode_steps": max_episode_steps,
        "use_videos": use_videos,
        "video_quality": video_quality if use_videos else None,
        "first_seed": int(first_seed),
        "fps": FPS,
    }
    repo_id = repo_id or f"pfd_gym/{root.name}"
    episodes: list[CollectedEpisode] = []
    seconds_before = 0.0
    dataset = None
    if resume and root.exists():
        episodes, seconds_before = _resumed_episodes(root, settings)
        if episodes:
            dataset = LeRobotDataset.resume(repo_id, root=root, video_backend=video_backend(),
                                            **(video_encoder(video_quality) if use_videos else {}))
        else:
            shutil.rmtree(root)  # no finished episode: start afresh
    elif root.exists():
        if not overwrite:
            raise FileExistsError(f"{root} exists; pass overwrite=True (--overwrite) to replace it, or resume=True "
                                  f"(--resume) to continue it")
        shutil.rmtree(root)
    if dataset is None:
        features = {**dataset_features(image_size, use_videos), **C.monitor_features(options.name),
                    **C.episode_features()}
        dataset = LeRobotDataset.create(
            repo_id=repo_id,
            fps=FPS,
            features=features,
            root=root,
            robot_type="sawyer",
            use_videos=use_videos,
            video_backend=video_backend(),
            **(video_encoder(video_quality) if use_videos else {}),
        )
    durable = DurableEpisodes(dataset)
    start = time.perf_counter()

    def write_info(complete: bool) -> dict:
        info = {**settings, "complete": complete, "seconds": round(seconds_before + time.perf_counter() - start, 1),
                "frames": dataset.meta.total_frames, "episodes": [dict(e.__dict__) for e in episodes]}
        write_json_atomic(root / COLLECT_INFO, info)
        return info

    write_info(complete=False)
    done = len(episodes)
    bar = tqdm(total=episodes_per_task * len(tasks), initial=done, desc="collect", unit="ep", disable=not progress)
    try:
        for j, task in enumerate(tasks):
            if done >= (j + 1) * episodes_per_task:
                continue  # collected before the interruption
            env = gym.make(
                "pfd_gym/MetaWorld-v0",
                task=task,
                shift=shift,
                strength=strength,
                image_size=image_size,
                camera=camera,
                max_episode_steps=max_episode_steps,
            )
            wrapper = PFDMonitorWrapper(
                env, loaded.policy, mon, threshold=threshold, terminate_on_alarm=terminate_on_alarm,
                window=options.window, aggregate=options.aggregate, on_error=on_error,
            )
            takeover = None
            if handover:
                takeover = (expert_handover if handover is True else handover)(task)
            try:
                for e in range(max(0, done - j * episodes_per_task), episodes_per_task):
                    frames, ep = run_episode(wrapper, loaded, collect_seed(j, e, first_seed), handover=takeover)
                    ep.episode_index = len(episodes)
                    try:
                        _add_episode(dataset, frames, ep)
                        episodes.append(ep)
                        # the record first: a crash between the two leaves it one episode ahead; recovery cuts it back
                        write_info(complete=False)
                        durable.after_save()  # from here a crash cannot lose this episode
                    except Exception as err:
                        full = full_disk_error(root, err, f"episode {ep.episode_index}")
                        if full is not None:
                            raise full from err
                        raise
                    bar.update(1)
                    bar.set_postfix(task=task, end=ep.end_reason)
            finally:
                wrapper.close()
    finally:
        bar.close()
        dataset.finalize()
    info = write_info(complete=True)
    return CollectResult(dataset, episodes, info)


def _resumed_episodes(root: Path, settings: dict) -> tuple[list[CollectedEpisode], float]:
    """The finished episodes of the collection at `root` (recovered if it crashed), refused if made otherwise."""
    path = root / COLLECT_INFO
    if not path.is_file() and nothing_recorded(root):
        return [], 0.0  # killed before its first episode began: start afresh
    if not path.is_file():
        raise FileExistsError(f"{root} exists but is no pfd-collect collection ({COLLECT_INFO} is missing); "
                              f"give a new --root, or --overwrite to replace it")
    old = json.loads(path.read_text())  # written atomically: whole, and at most one episode ahead of the dataset
    differ = [k for k, v in settings.items() if json.dumps(old.get(k), sort_keys=True) != json.dumps(v, sort_keys=True)]
    if differ:
        raise ValueError(f"--resume continues the collection at {root} with the arguments it was started with; these "
                         f"differ: {', '.join(differ)} (was {', '.join(repr(old.get(k)) for k in differ)})")
    n = recover_dataset(root).episodes
    old = json.loads(path.read_text())
    if len(old["episodes"]) != n:
        raise ValueError(f"{root}: {COLLECT_INFO} lists {len(old['episodes'])} episodes, the dataset holds {n}; "
                         f"it was changed after the crash: collect afresh with --overwrite")
    return [CollectedEpisode(**e) for e in old["episodes"]], float(old.get("seconds") or 0.0)


def end_reason_counts(episodes) -> dict[str, int]:
    return {r: sum(e.end_reason == r for e in episodes) for r in C.END_REASONS}
