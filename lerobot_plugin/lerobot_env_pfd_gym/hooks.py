"""Hooks into lerobot-eval's own loop: its ``rollout``, ``run_one`` and ``eval_main`` are wrapped, not copied.

``eval_policy`` looks ``rollout`` up at call time, ``eval_policy_all`` looks
``run_one`` up at call time and ``main`` looks ``eval_main`` up at call time, so
replacing the module attributes is enough; lerobot's vector envs, processors,
videos and seeds stay as they are.
"""

# No `from __future__ import annotations`: lerobot's parser.wrap reads the real config class.

import sys

from .options import MonitorConfig
from .session import MonitorSession


def config_tasks(env_cfg) -> list[str]:
    """The task names an env config evaluates, where it names them (``--env.type=metaworld_shift``); else []."""
    from .env_config import MetaWorldShiftEnvConfig, _tasks

    if isinstance(env_cfg, MetaWorldShiftEnvConfig):
        return [task for tasks in _tasks(env_cfg.task).values() for task in tasks]
    return []


def _eval_modules():
    import lerobot.scripts.lerobot_eval as module

    mods = [module]
    main = sys.modules.get("__main__")
    if getattr(getattr(main, "__spec__", None), "name", "") == "lerobot.scripts.lerobot_eval":
        mods.append(main)  # python -m lerobot.scripts.lerobot_eval
    return mods


def install_hooks(cfg: MonitorConfig) -> MonitorSession:
    from lerobot.configs import parser
    from lerobot.configs.eval import EvalPipelineConfig

    session = MonitorSession(cfg)
    for module in _eval_modules():
        original_rollout = module.rollout
        original_run_one = module.run_one
        original_eval_main = module.eval_main

        def rollout(env, policy, *args, _original=original_rollout, **kwargs):
            if args:
                raise TypeError("pfd-gym's monitored rollout takes keyword arguments after env and policy")
            return session.run_rollout(_original, env, policy, **kwargs)

        def run_one(task_group, task_id, env, *args, _original=original_run_one, **kwargs):
            session.task = (task_group, int(task_id))
            return _original(task_group, task_id, env, *args, **kwargs)

        def monitored_eval_main(eval_cfg: EvalPipelineConfig, _original=original_eval_main):
            if eval_cfg.env is not None and eval_cfg.env.max_parallel_tasks > 1:
                raise ValueError(
                    "--monitor needs --env.max_parallel_tasks=1 (tasks run one after another; "
                    "eval.batch_size > 1 still runs each task's episodes in parallel)"
                )
            session.evaluated_tasks = config_tasks(eval_cfg.env)
            _original(eval_cfg)
            from .report import write

            write(session, eval_cfg.output_dir)

        module.rollout = rollout
        module.run_one = run_one
        module.eval_main = parser.wrap()(monitored_eval_main)
    return session
