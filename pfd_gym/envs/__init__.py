"""Meta-World shift suites as Gymnasium envs.

Importing this package registers ``pfd_gym/MetaWorld-v0``::

    import gymnasium as gym
    import pfd_gym.envs

    env = gym.make("pfd_gym/MetaWorld-v0", task="drawer-open-v3", shift="pos",
                   strength=1.0, image_size=64, max_episode_steps=200)

See docs/envs.md for the tasks, suites, shifts and their strengths.
"""

from ..mujoco_gl import choose_mujoco_gl

# Must run before anything below imports mujoco (it reads MUJOCO_GL once).
MUJOCO_GL = choose_mujoco_gl()

import gymnasium as gym  # noqa: E402

from .metaworld_env import ACTION_SCALE as METAWORLD_ACTION_SCALE  # noqa: E402
from .metaworld_env import DEFAULT_MAX_EPISODE_STEPS, MetaWorldShiftEnv  # noqa: E402
from .render import CAMERAS, CameraPose  # noqa: E402
from .shifts import DEFAULT_STRENGTH, ENV_FACTORS, SHIFTS  # noqa: E402
from .suites import SUITES, suite_tasks  # noqa: E402
from .tasks import TASK_DESCRIPTIONS, TASKS, make_expert  # noqa: E402

ENV_ID = "pfd_gym/MetaWorld-v0"

if ENV_ID not in gym.registry:
    gym.register(
        id=ENV_ID,
        entry_point="pfd_gym.envs.metaworld_env:MetaWorldShiftEnv",
        # gym.make consumes `max_episode_steps` for its TimeLimit wrapper, so the
        # env itself must not truncate as well (None), or a longer limit given to
        # gym.make would be cut short by the env's default.
        max_episode_steps=DEFAULT_MAX_EPISODE_STEPS,
        kwargs={"max_episode_steps": None},
    )

__all__ = [
    "CAMERAS",
    "DEFAULT_MAX_EPISODE_STEPS",
    "DEFAULT_STRENGTH",
    "ENV_FACTORS",
    "ENV_ID",
    "METAWORLD_ACTION_SCALE",
    "MUJOCO_GL",
    "SHIFTS",
    "SUITES",
    "TASKS",
    "TASK_DESCRIPTIONS",
    "CameraPose",
    "MetaWorldShiftEnv",
    "make_expert",
    "suite_tasks",
]
