"""pfd-gym's lerobot plugin, imported by lerobot's ``register_third_party_plugins()``.

It registers the Meta-World shift suites as ``--env.type=metaworld_shift`` and,
only when ``lerobot-eval`` is given a ``--monitor`` option, runs the requested
failure monitors on the evaluation episodes: ``--monitor pfd`` (also
``--monitor=pfd``, ``--monitor.type=pfd``, ``--monitor pfd,sampling,ace``) with
settings ``--monitor.<name>=<value>`` (see :class:`options.MonitorConfig`).
Without ``--monitor`` nothing but the env type (and the ``metaworld`` robot and
``metaworld_expert`` teleoperator) is registered, pfd-gym's own checkpoints are
made loadable by ``lerobot-eval`` and ``lerobot-rollout`` (see :mod:`.checkpoints`),
an unset ``MUJOCO_GL`` gets a headless default (`pfd_gym.mujoco_gl`), and both
commands behave and write exactly as without the plugin.
"""

from __future__ import annotations

import sys

import pfd_gym.data.video  # noqa: F401  (lerobot's torchcodec fallback warning in one line, see there)
from pfd_gym.mujoco_gl import choose_mujoco_gl

if "mujoco" not in sys.modules:
    # a headless default for every MuJoCo env lerobot makes (its own metaworld too): egl or osmesa, as
    # pfd_gym.envs chooses; a MUJOCO_GL the user set is kept
    choose_mujoco_gl()

from . import env_config  # noqa: F401  (registers --env.type=metaworld_shift)
from .options import MonitorConfig, parse_monitor_args, split_monitor_args

# lerobot-rollout without hardware: --robot.type=metaworld and --teleop.type=metaworld_expert.
# lerobot finds a device class next to its config or in this package, hence the re-export.
from .robot import MetaWorldRobot, MetaWorldRobotConfig  # noqa: F401,E402
from .teleoperator import MetaWorldExpert, MetaWorldExpertConfig  # noqa: F401,E402

__all__ = ["MonitorConfig", "install"]


def _running_lerobot_eval() -> bool:
    main = sys.modules.get("__main__")
    spec = getattr(main, "__spec__", None)
    script = sys.argv[0].rsplit("/", 1)[-1] if sys.argv else ""
    return script in ("lerobot-eval", "lerobot_eval.py") or getattr(spec, "name", "") == "lerobot.scripts.lerobot_eval"


def install(argv: list[str] | None = None) -> MonitorConfig | None:
    """Take the --monitor options out of ``argv`` (default sys.argv) and hook them into lerobot-eval."""
    args = sys.argv if argv is None else argv
    monitor_args, rest = split_monitor_args(args[1:])
    if monitor_args is None:
        return None
    cfg = parse_monitor_args(monitor_args)
    args[1:] = rest
    from .hooks import install_hooks

    install_hooks(cfg)
    return cfg


def _running_lerobot_rollout() -> bool:
    main = sys.modules.get("__main__")
    spec = getattr(main, "__spec__", None)
    script = sys.argv[0].rsplit("/", 1)[-1] if sys.argv else ""
    return script in ("lerobot-rollout", "lerobot_rollout.py") or getattr(spec, "name", "") == "lerobot.scripts.lerobot_rollout"


def install_rollout(argv: list[str] | None = None):
    """Take the --monitor options out of ``argv`` (default sys.argv) and hook them into lerobot-rollout."""
    args = sys.argv if argv is None else argv
    monitor_args, rest = split_monitor_args(args[1:])
    if monitor_args is None:
        return None  # lerobot-rollout exactly as without the plugin (only the robot types are registered)
    cfg = parse_monitor_args(monitor_args, prog="lerobot-rollout")
    args[1:] = rest
    from .rollout_hooks import install_rollout_hooks

    return install_rollout_hooks(cfg)


if _running_lerobot_rollout():
    from .checkpoints import fix_checkpoint_args, fix_robot_camera_args

    fix_checkpoint_args(sys.argv, prog="lerobot-rollout")
    fix_robot_camera_args(sys.argv)  # the shipped robot and policies agree on the camera without --rename_map
    install_rollout()

if _running_lerobot_eval():
    from .checkpoints import fix_checkpoint_args

    fix_checkpoint_args(sys.argv)
    install()
