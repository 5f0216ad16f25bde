"""PFDMonitorVectorWrapper: one score stream per sub-env of a Gymnasium vector env."""

from __future__ import annotations

import weakref
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from torch import nn

from ..metrics import first_alarm
from ..monitors import Monitor
from ..scoring import RunningWindow, nanmax
from .tap import PolicyTap, build_runner, resolve_threshold


def with_final_infos(final_info: dict, step_info: dict, mask: np.ndarray, num_envs: int) -> dict:
    """``final_info`` with the last-step infos of the sub-envs in ``mask`` (those the alarm ended), as a
    SAME_STEP vector env fills it for the sub-envs it ends itself; what the vector env put there for its
    own ends stays.  Readers of ``final_info`` (lerobot 0.6.1's rollout reads success from
    ``final_info["is_success"]``, and counts an empty one as success for every sub-env) then see the
    alarm-ended episodes' own last infos."""
    out = dict(final_info)
    for key, value in step_info.items():
        if key.startswith("_") or key in ("final_obs", "final_info"):
            continue
        if not isinstance(value, np.ndarray) or value.shape[:1] != (num_envs,):
            continue
        have = out.get(key)
        if have is None:
            merged = np.array(value, copy=True)
        else:
            merged = np.array(have, copy=True)
            merged[mask] = value[mask]
        out[key] = merged
        out[f"_{key}"] = np.asarray(out.get(f"_{key}", np.zeros(num_envs, dtype=bool)), dtype=bool) | mask
    return out



def autoreset_mode(env) -> AutoresetMode:
    """How the vector env ``env`` resets a finished sub-env (its ``metadata``; gymnasium's default NEXT_STEP)."""
    return AutoresetMode(env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP))

class PFDMonitorVectorWrapper(gym.vector.VectorWrapper):
    """The vector form of :class:`PFDMonitorWrapper`.

    Each sub-env has its own window, its own episode (its own perturbation
    factors) and its own inference counter; the policy runs on the whole batch
    at once.  ``info`` holds the same keys as the single-env wrapper, each an
    array over sub-envs with Gymnasium's ``_key`` mask beside it;
    ``pfd_episode`` is an object array filled (and masked) only for the
    sub-envs whose episode ended on this step.

    Autoreset modes: with ``NEXT_STEP`` (Gymnasium's default) the step after an
    episode's end resets that sub-env and the inference made on its final
    observation is discarded; with ``SAME_STEP`` the sub-env's new episode
    starts right after the step that ended the old one; with ``DISABLED`` the
    user resets sub-envs with ``reset(options={"reset_mask": mask})``.
    ``terminate_on_alarm`` needs ``SAME_STEP`` or ``DISABLED``: under
    ``NEXT_STEP`` the vector env itself decides which sub-env to reset, so an
    episode ended by the wrapper would not be reset.

    ``asynchronous=True`` scores off the critical path, as for the single-env
    wrapper; ``pfd_score_delay`` and ``pfd_pending`` are then per sub-env, and a
    step on which any sub-env's episode ends waits for the outstanding scores.
    ``on_error`` as for the single-env wrapper: an inference the monitor cannot
    score is unscored for every sub-env (NaN scores, no alarm).

    Example (``policy`` and ``preprocessor`` as for :class:`PFDMonitorWrapper`):
        >>> import gymnasium as gym
        >>> import pfd_gym.envs
        >>> from pfd_gym import PFDMonitorVectorWrapper
        >>> from pfd_gym.policies import to_policy_batch
        >>> envs = gym.make_vec("pfd_gym/MetaWorld-v0", num_envs=2, task="drawer-open-v3", max_episode_steps=10)
        >>> envs = PFDMonitorVectorWrapper(envs, policy, threshold=0.02)
        >>> obs, info = envs.reset(seed=0)
        >>> policy.reset()  # a new episode for the policy's action queue
        >>> batch = to_policy_batch(obs, preprocessor, list(info["task"]))
        >>> obs, reward, terminated, truncated, info = envs.step(policy.select_action(batch).numpy())
        >>> info["pfd_score"].shape, info["pfd_inference"].tolist()
        ((2,), [1, 1])
        >>> envs.close()
    """

    def __init__(
        self,
        env: gym.vector.VectorEnv,
        policy: nn.Module,
        monitor: Monitor | str | None = None,
        threshold=None,
        terminate_on_alarm: bool = False,
        window: int = 5,
        asynchronous: bool = False,
        aggregate: str = "padded_mean",
        on_error: str = "stop",
    ):
        if isinstance(env, gym.vector.VectorEnv):
            super().__init__(env)
        elif all(hasattr(env, a) for a in ("num_envs", "reset", "step")):
            # Vector envs that only quack like one (lerobot's lazy AsyncVectorEnv).
            self.env = env
            self._observation_space = self._action_space = None
            self._single_observation_space = self._single_action_space = None
            self._metadata = None
        else:
            raise TypeError(f"expected a Gymnasium vector env, got {type(env).__name__}")
        self.policy = policy
        self.monitor, runner = build_runner(policy, monitor, asynchronous)
        self.prefix = f"{self.monitor.name}_"
        self.window_length = window
        self.aggregate = aggregate
        self.threshold = resolve_threshold(threshold, self.monitor, window, aggregate)
        self.autoreset_mode = autoreset_mode(self.env)
        self.terminate_on_alarm = bool(terminate_on_alarm)
        if self.terminate_on_alarm and self.autoreset_mode == AutoresetMode.NEXT_STEP:
            raise ValueError(
                "terminate_on_alarm on a vector env needs autoreset_mode SAME_STEP or DISABLED "
                "(e.g. gym.make_vec(..., vector_kwargs={'autoreset_mode': gym.vector.AutoresetMode.SAME_STEP}))"
            )
        n = self.num_envs
        self.windows = [RunningWindow(window, aggregate) for _ in range(n)]
        self._first_alarm: list[int | None] = [None] * n
        self._prev_done = np.zeros(n, dtype=bool)
        self._delays = np.zeros(n, dtype=int)
        # what each inference is stamped with: (steps so far, episode number per sub-env, sub-envs whose
        # observation was an episode's last); in a cell, since a reference to self would keep the
        # wrapper alive through the policy, which holds the tap
        self._state = state = {"steps": 0, "episodes": np.zeros(n, dtype=int), "prev_done": self._prev_done}
        self._tap = PolicyTap(
            policy, self.monitor, runner,
            stamp=lambda: (state["steps"], state["episodes"].copy(), state["prev_done"].copy()), on_error=on_error,
        )
        self._tap.attach()
        self._finalizer = weakref.finalize(self, self._tap.release)

    @property
    def asynchronous(self) -> bool:
        return self._tap.runner is not None

    # ---- per-sub-env episode bookkeeping
    def _start(self, indices) -> None:
        for i in indices:
            self.windows[i].reset()
            self._first_alarm[i] = None
            self._prev_done[i] = False
            self._delays[i] = 0
            self._state["episodes"][i] += 1

    def _summary(self, i: int) -> dict[str, Any]:
        trace = list(self.windows[i].trace)
        return {
            "score_trace": trace,
            "raw_score_trace": list(self.windows[i].raw),
            "max_score": nanmax(trace),
            "first_alarm": first_alarm(trace, self.threshold),
        }

    def _episode_ended(self, index: int, summary: dict[str, Any]) -> None:
        """Called for each sub-env whose episode ended on this step, before its new episode starts."""

    def _keys(self) -> dict[str, np.ndarray]:
        p, n = self.prefix, self.num_envs
        score = np.array([w.trace[-1] if w.trace else 0.0 for w in self.windows])
        values = {
            f"{p}score": score,
            f"{p}raw_score": np.array([w.raw[-1] if w.raw else 0.0 for w in self.windows]),
            f"{p}alarm": score > self.threshold,
            f"{p}threshold": np.full(n, self.threshold),
            f"{p}inference": np.array([len(w.trace) for w in self.windows]),
            f"{p}terminated": np.zeros(n, dtype=bool),
            f"{p}score_delay": self._delays.copy(),
            f"{p}pending": np.full(n, self._tap.outstanding),
            f"{p}unscored": np.array([int(np.isnan(w.raw).sum()) for w in self.windows]),
        }
        return values

    @staticmethod
    def _with_masks(info: dict, values: dict[str, np.ndarray], mask: np.ndarray | None = None) -> dict:
        out = dict(info)
        for key, value in values.items():
            out[key] = value
            out[f"_{key}"] = np.ones(len(value), dtype=bool) if mask is None else mask.copy()
        return out

    def _push(self, wait: bool) -> None:
        """Add the scores that are ready (all, with ``wait``) to the windows of the episodes they belong to."""
        n, steps = self.num_envs, self._state["steps"]
        next_step = self.autoreset_mode == AutoresetMode.NEXT_STEP
        for u, (started, episodes, stale) in self._tap.take_stamped(wait=wait):
            if u.shape != (n,):
                raise ValueError(f"the policy ran on a batch of {u.shape[0]} observations for {n} sub-envs")
            # an inference on an episode's last observation (NEXT_STEP) or on an episode already over is dropped
            current = (episodes == self._state["episodes"]) & ~(stale if next_step else np.zeros(n, bool))
            for i in np.flatnonzero(current):
                self.windows[i].push(float(u[i]))
                self._delays[i] = steps - 1 - started

    def flush(self) -> None:
        """Wait for the scores still computing (asynchronous mode) and add them, e.g. before reading the windows
        of episodes a caller's step limit cut off."""
        self._push(wait=True)

    # ---- Gymnasium API
    def reset(self, *, seed=None, options: dict[str, Any] | None = None):
        mask = None if options is None else options.get("reset_mask")
        obs, info = self.env.reset(seed=seed, options=options)
        indices = range(self.num_envs) if mask is None else np.flatnonzero(mask)
        if mask is None:
            self._tap.reset_monitor(seed=seed, num_entries=self.num_envs)
        else:
            seeds = seed if seed is None or isinstance(seed, int) else [seed[i] for i in indices]
            self._tap.reset_monitor(seed=seeds, entries=list(indices))
        self._tap.take()
        self._start(indices)
        return obs, self._with_masks(info, self._keys())

    def step(self, actions):
        obs, rewards, terminations, truncations, info = self.env.step(actions)
        terminations = np.array(terminations, dtype=bool)
        n, p = self.num_envs, self.prefix
        self._state["steps"] += 1
        resetting = self._prev_done.copy() if self.autoreset_mode == AutoresetMode.NEXT_STEP else np.zeros(n, bool)
        ending = terminations | np.asarray(truncations, dtype=bool)
        # an episode's summary needs all its scores: when one ends, wait for those still computing
        self._push(wait=bool(ending.any() or resetting.any()))
        if resetting.any():  # this step reset those sub-envs: their new episode starts now
            self._tap.reset_monitor(entries=list(np.flatnonzero(resetting)))
            self._start(np.flatnonzero(resetting))
        values = self._keys()
        for i in np.flatnonzero(values[f"{p}alarm"] & ~resetting):
            if self._first_alarm[i] is None:
                self._first_alarm[i] = int(values[f"{p}inference"][i])
                if self.terminate_on_alarm and not (terminations[i] or truncations[i]):
                    terminations[i] = True
                    values[f"{p}terminated"][i] = True
        done = terminations | np.asarray(truncations, dtype=bool)
        info = self._with_masks(info, values)
        if done.any():
            episodes = np.full(n, None, dtype=object)
            for i in np.flatnonzero(done):
                episodes[i] = self._summary(i)
                self._episode_ended(i, episodes[i])
            info[f"{p}episode"] = episodes
            info[f"_{p}episode"] = done.copy()
        alarm_stops = values[f"{p}terminated"]
        if alarm_stops.any() and self.autoreset_mode == AutoresetMode.SAME_STEP:
            obs, info = self._reset_after_alarm(obs, info, alarm_stops)
        if self.autoreset_mode == AutoresetMode.SAME_STEP:
            ended = np.flatnonzero(done)
            if len(ended):
                self._tap.reset_monitor(entries=list(ended))
                self._start(ended)
        else:
            self._prev_done[:] = done
        return obs, rewards, terminations, truncations, info

    def _reset_after_alarm(self, obs, info, mask: np.ndarray):
        """SAME_STEP: reset the sub-envs the alarm ended, as the vector env does for its own ends."""
        final_obs = info.get("final_obs", np.full(self.num_envs, None, dtype=object))
        final_info = info.get("final_info", {})
        final_mask = info.get("_final_obs", np.zeros(self.num_envs, dtype=bool)).copy()
        for i in np.flatnonzero(mask):
            final_obs[i] = self._index(obs, i)
            final_mask[i] = True
        new_obs, reset_info = self.env.reset(options={"reset_mask": mask})
        obs = self._merge(obs, new_obs, mask)
        info = dict(info)
        info["final_obs"], info["_final_obs"] = final_obs, final_mask
        info["final_info"] = with_final_infos(final_info, info, mask, self.num_envs)
        info["_final_info"] = final_mask.copy()
        return obs, info

    @staticmethod
    def _index(obs, i):
        if isinstance(obs, dict):
            return {k: PFDMonitorVectorWrapper._index(v, i) for k, v in obs.items()}
        return obs[i]

    @staticmethod
    def _merge(old, new, mask):
        if isinstance(old, dict):
            return {k: PFDMonitorVectorWrapper._merge(old[k], new[k], mask) for k in old}
        out = np.array(old, copy=True)
        out[mask] = np.asarray(new)[mask]
        return out

    # Sub-env attribute access goes to the wrapped vector env (lerobot's rollout uses it).
    def call(self, name: str, *args, **kwargs):
        return self.env.call(name, *args, **kwargs)

    def get_attr(self, name: str):
        return self.env.get_attr(name)

    def set_attr(self, name: str, values):
        return self.env.set_attr(name, values)

    def close(self, **kwargs):
        """Give the policy back as it was, then close the env."""
        self._finalizer()
        return self.env.close(**kwargs)
