"""The Meta-World shift suites as a lerobot env type: ``--env.type=metaworld_shift``."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial

import gymnasium as gym
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_STATE


def _tasks(spec: str) -> dict[str, list[str]]:
    """A suite name, a task name, or a comma-separated list of either -> {group: [tasks]}."""
    from pfd_gym.envs import SUITES, TASKS

    groups: dict[str, list[str]] = {}
    for item in (t.strip() for t in spec.split(",")):
        if not item:
            continue
        if item in SUITES:
            groups[item] = list(SUITES[item])
        elif item in TASKS:
            groups.setdefault("metaworld_shift", []).append(item)
        else:
            raise ValueError(f"unknown suite or task {item!r}; suites: {sorted(SUITES)}; tasks: {sorted(TASKS)}")
    if not groups:
        raise ValueError("--env.task is empty: give a suite (e.g. mw4) or task names")
    return groups


def make_shift_env(task: str, **kwargs) -> gym.Env:
    """One sub-env; imports pfd_gym.envs itself so that it also works in async worker processes."""
    import pfd_gym.envs  # noqa: F401  (registers pfd_gym/MetaWorld-v0)

    return gym.make("pfd_gym/MetaWorld-v0", task=task, **kwargs)


@EnvConfig.register_subclass("metaworld_shift")
@dataclass
class MetaWorldShiftEnvConfig(EnvConfig):
    """pfd-gym's Meta-World tasks under a shift (none, pos, env, obj), rendered at ``image_size``.

    ``task`` is a suite (``mw4``, ``mw10``), a task (``drawer-open-v3``) or a
    comma-separated list; each task becomes one lerobot task id of its group.
    """

    task: str = "mw4"
    shift: str = "none"
    strength: float | None = None
    image_size: int = 64
    episode_length: int = 200
    fps: int = 80
    features: dict[str, PolicyFeature] = field(
        default_factory=lambda: {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(4,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(4,)),
            "pixels": PolicyFeature(type=FeatureType.VISUAL, shape=(64, 64, 3)),
        }
    )
    features_map: dict[str, str] = field(
        default_factory=lambda: {ACTION: ACTION, "agent_pos": OBS_STATE, "pixels": OBS_IMAGE}
    )

    def __post_init__(self):
        from pfd_gym.envs import SHIFTS

        if self.shift not in SHIFTS:
            raise ValueError(f"unknown shift {self.shift!r}; valid: {', '.join(SHIFTS)}")
        self.features["pixels"] = PolicyFeature(type=FeatureType.VISUAL, shape=(self.image_size, self.image_size, 3))

    @property
    def gym_kwargs(self) -> dict:
        return {"shift": self.shift, "strength": self.strength, "image_size": self.image_size}

    def create_envs(self, n_envs: int, use_async_envs: bool = False):
        out: dict[str, dict[int, gym.vector.VectorEnv]] = {}
        for group, tasks in _tasks(self.task).items():
            out[group] = {}
            for task_id, task in enumerate(tasks):
                kwargs = dict(
                    max_episode_steps=self.episode_length,
                    disable_env_checker=self.disable_env_checker,
                    **self.gym_kwargs,
                )
                fns = [partial(make_shift_env, task, **kwargs) for _ in range(n_envs)]
                if use_async_envs and n_envs > 1:
                    vec = gym.vector.AsyncVectorEnv(fns, context="forkserver", autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
                else:
                    vec = gym.vector.SyncVectorEnv(fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
                out[group][task_id] = vec
        return out
