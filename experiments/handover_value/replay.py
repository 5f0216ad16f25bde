"""The policy alone, the replay check and the outcome table: what a hand-over at each inference would give.

Meta-World under MuJoCo is deterministic, so an episode recorded once (its
executed actions, hand states and frame digests) can be replayed from
``env.reset(seed)``. `verify_replay` checks that the replay reproduces every
observation and the end; `outcome_table` then replays each episode to the
frame of a hand-over after an alarm at every inference and lets the scripted
expert act to success or the time limit: env steps only, no policy inference.
"""

from __future__ import annotations

import hashlib
import math
import warnings
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass

import numpy as np

from pfd_gym.data.collect import MonitorOptions, collect_seed, expert_handover, run_episode
from pfd_gym.data.record import ACTION_KEY, IMAGE_KEY, STATE_KEY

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
