"""PFDMonitorWrapper: the monitor's score and alarm in a Gymnasium env's ``info``."""

from __future__ import annotations

import math
import weakref
from typing import Any

import gymnasium as gym
from torch import nn

from ..metrics import first_alarm
from ..monitors import Monitor
from ..scoring import RunningWindow, nanmax
from .tap import PolicyTap, build_runner, resolve_threshold


def is_vector_env(env) -> bool:
    return isinstance(env, gym.vector.VectorEnv) or hasattr(env, "num_envs")


class PFDMonitorWrapper(gym.Wrapper):
    """Reports a failure monitor's score and alarm in ``info`` at every step.

    The wrapper attaches the monitor to the policy's chunk computation, so the
    user's own loop stays as it is: ``policy.select_action`` returns the base
    policy's actions, unchanged, and each new chunk yields one raw score u_t.
    ``close()`` (or garbage collection of the wrapper) gives the policy back
    exactly as it was.

    ``info`` keys, prefixed by the monitor's name (``pfd_`` for PFD):

    - ``pfd_score``: U_t, the windowed score after the latest inference
    - ``pfd_raw_score``: u_t of the latest inference
    - ``pfd_alarm``: ``pfd_score > pfd_threshold``
    - ``pfd_threshold``: the threshold (``inf`` without one)
    - ``pfd_inference``: t, the 1-based index of the latest inference (0 before the first)
    - ``pfd_terminated``: whether this step ended the episode because of the alarm
    - ``pfd_score_delay``: the alarm's delay, in env steps: how many steps after the
      step its chunk started on the latest score arrived (always 0 in the synchronous mode)
    - ``pfd_pending``: inferences made whose scores have not arrived yet (0 in the synchronous mode)
    - ``pfd_unscored``: inferences of this episode the monitor could not score (``on_error="continue"``;
      their ``pfd_raw_score`` and ``pfd_score`` are NaN and raise no alarm)
    - ``pfd_episode`` (only on the last step of an episode): ``score_trace`` (U_t per
      inference), ``raw_score_trace``, ``max_score`` (U_max), ``first_alarm`` (1-based or None)

    Args:
        env: any Gymnasium env (a vector env needs :class:`PFDMonitorVectorWrapper`).
        policy: the lerobot policy that drives it.
        monitor: a pfd-gym monitor of ``policy``, or a monitor name for
            `pfd_gym.monitors.make_monitor` (``None``: PFD with the preset defaults).
        threshold: a float, a :class:`~pfd_gym.CalibrationRecord` or a path to one.
        terminate_on_alarm: end the episode (``terminated=True``) on the first alarm.
        window: T_w, the number of inferences U_t averages over.
        aggregate: how U_t is made from the u_t (`pfd_gym.scoring.AGGREGATES`; the paper's
            zero-padded window mean by default, ``"running_mean"`` or ``"cusum"`` for baseline-relative
            scores).
        asynchronous: score off the critical path (`pfd_gym.monitors.AsyncMonitor`):
            ``select_action`` returns as soon as the executed chunk is computed
            and the other variants run in a worker thread while the chunk
            executes; scores then arrive ``pfd_score_delay`` steps late, and all
            of an episode's scores are in by its last step (which waits for them).
            The scores and the executed actions are the synchronous mode's.
        on_error: when the monitor cannot score an inference (its forward raised, its worker failed,
            the observation holds NaN or inf): ``"stop"`` raises `pfd_gym.wrapper.tap.MonitorFault`
            (the inference's action is never returned), ``"continue"`` returns the policy's own
            chunk, logs a warning and reports the inference as unscored. The executed action is the
            unmonitored policy's either way.

    Example (``policy`` and its ``preprocessor``: a lerobot SmolVLA and its
    pre-processor, e.g. ``pfd_gym.policies.load_reference_policy("smolvla_mw4")``):
        >>> import gymnasium as gym
        >>> import pfd_gym.envs
        >>> from pfd_gym import PFDMonitorWrapper
        >>> from pfd_gym.policies import to_policy_batch
        >>> env = gym.make("pfd_gym/MetaWorld-v0", task="drawer-open-v3", max_episode_steps=10)
        >>> env = PFDMonitorWrapper(env, policy, threshold=0.02)
        >>> obs, info = env.reset(seed=0)
        >>> policy.reset()  # a new episode for the policy's action queue
        >>> batch = to_policy_batch({k: v[None] for k, v in obs.items()}, preprocessor, info["task"])
        >>> action = policy.select_action(batch)
        >>> obs, reward, terminated, truncated, info = env.step(action[0].numpy())
        >>> info["pfd_inference"], info["pfd_score"] > 0, info["pfd_threshold"]
        (1, True, 0.02)
        >>> env.close()
    """

    def __init__(
        self,
        env: gym.Env,
        policy: nn.Module,
        monitor: Monitor | str | None = None,
        threshold=None,
        terminate_on_alarm: bool = False,
        window: int = 5,
        asynchronous: bool = False,
        aggregate: str = "padded_mean",
        on_error: str = "stop",
    ):
        if is_vector_env(env):
            raise TypeError(
                "PFDMonitorWrapper wraps a single env; for a vector env use "
                "pfd_gym.PFDMonitorVectorWrapper(env, policy, ...)"
            )
        super().__init__(env)
        self.policy = policy
        self.monitor, runner = build_runner(policy, monitor, asynchronous)
        self.prefix = f"{self.monitor.name}_"
        self.window = RunningWindow(window, aggregate)
        self.threshold = resolve_threshold(threshold, self.monitor, window, aggregate)
        self.terminate_on_alarm = bool(terminate_on_alarm)
        # env steps of the episode so far, in a cell the tap reads: a reference to self would keep
        # the wrapper alive through the policy (which holds the tap) and defeat the finalizer
        self._clock = clock = [0]
        self._tap = PolicyTap(policy, self.monitor, runner, stamp=lambda: clock[0], on_error=on_error)
        self._tap.attach()
        self._finalizer = weakref.finalize(self, self._tap.release)
        self._new_episode()

    @property
    def asynchronous(self) -> bool:
        return self._tap.runner is not None

    def _new_episode(self) -> None:
        self.window.reset()
        self._tap.take()  # inferences on the previous episode's last observation
        self._first_alarm: int | None = None
        self._clock[0] = 0
        self._delay = 0

    def _keys(self, terminated_by_alarm: bool = False) -> dict[str, Any]:
        p = self.prefix
        score = self.window.trace[-1] if self.window.trace else 0.0
        return {
            f"{p}score": score,
            f"{p}raw_score": self.window.raw[-1] if self.window.raw else 0.0,
            f"{p}alarm": bool(score > self.threshold),
            f"{p}threshold": self.threshold,
            f"{p}inference": len(self.window.trace),
            f"{p}terminated": terminated_by_alarm,
            f"{p}score_delay": self._delay,
            f"{p}pending": self._tap.outstanding,
            f"{p}unscored": sum(math.isnan(u) for u in self.window.raw),
        }

    def episode_summary(self) -> dict[str, Any]:
        """The current episode's score trace, U_max and first alarm."""
        trace = list(self.window.trace)
        return {
            "score_trace": trace,
            "raw_score_trace": list(self.window.raw),
            "max_score": nanmax(trace),
            "first_alarm": first_alarm(trace, self.threshold),
        }

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._tap.reset_monitor(seed=seed)
        self._new_episode()
        return obs, {**info, **self._keys()}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._clock[0] += 1
        steps = self._clock[0]
        # the episode's summary needs all its scores: at its end, wait for those still computing
        for u, started in self._tap.take_stamped(wait=terminated or truncated):
            self._delay = steps - 1 - started
            if u.shape != (1,):
                raise ValueError(
                    f"the policy ran on a batch of {u.shape[0]} observations, but a single env has one; "
                    f"use PFDMonitorVectorWrapper for a vector env"
                )
            self.window.push(float(u[0]))
        keys = self._keys()
        stop = False
        if keys[f"{self.prefix}alarm"] and self._first_alarm is None:
            self._first_alarm = keys[f"{self.prefix}inference"]
            stop = self.terminate_on_alarm
        if stop and not terminated:
            terminated = True
            keys[f"{self.prefix}terminated"] = True
        info = {**info, **keys}
        if terminated or truncated:
            info[f"{self.prefix}episode"] = self.episode_summary()
        return obs, reward, terminated, truncated, info

    def close(self):
        """Give the policy back as it was, then close the env."""
        self._finalizer()
        super().close()
