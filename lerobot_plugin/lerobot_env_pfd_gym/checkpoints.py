"""Let ``lerobot-eval`` and ``lerobot-rollout --policy.path=...`` load pfd-gym's checkpoints from any directory.

A SmolVLA trained by pfd-gym stores its VLM backbone as a repository-relative
``pfd_gym/assets/<dir>`` (``tiny_smolvlm`` for ``smolvla_mw4``,
``smolvlm_256x8`` for the broad ``smolvla_mw10``; no absolute path of the
machine that trained it).  For such a checkpoint only, the plugin points the
policy config and the tokenizer step at the installed package's copy of that
backbone (`pfd_gym.policies.tiny_vlm.resolve_vlm_dir`); ``--policy.path=<name>``
also accepts a shipped checkpoint's name (e.g. ``smolvla_mw4``).  Any other
policy path is left alone.

`fix_robot_camera_args`: pfd-gym's checkpoints read their camera as
``observation.image`` (what lerobot's own Meta-World env calls it), and a
lerobot ``Robot``'s cameras arrive as ``observation.images.<name>``. Under
``lerobot-rollout --robot.type=metaworld`` with no ``--rename_map``, a policy
whose one camera input is ``observation.image`` gets the map from the robot's
camera to it; a ``--rename_map`` the user gives, another robot, or a policy with
other camera names are left to lerobot.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def _policy_path_arg(argv: list[str]) -> tuple[int, str] | None:
    for i, arg in enumerate(argv):
        if arg.startswith("--policy.path="):
            return i, arg.split("=", 1)[1]
    return None


#: where each lerobot command builds the policy's processors (the name its module looks up at call time)
PROCESSOR_MODULES = {
    "lerobot-eval": ("lerobot.scripts.lerobot_eval",),
    "lerobot-rollout": ("lerobot.rollout.context",),
}


def fix_checkpoint_args(argv: list[str], prog: str = "lerobot-eval") -> bool:
    """Rewrite ``argv`` of ``prog`` in place for a pfd-gym checkpoint; True if it was one."""
    found = _policy_path_arg(argv)
    if found is None:
        return False
    from pfd_gym.policies.checkpoints import list_reference_policies, reference_policy_dir
    from pfd_gym.policies.tiny_vlm import ASSETS_PREFIX, resolve_vlm_dir

    index, value = found
    path = Path(value)
    if not (path / "config.json").is_file() and value in list_reference_policies():
        path = reference_policy_dir(value)
        argv[index] = f"--policy.path={path}"
    config = path / "config.json"
    if not config.is_file():
        return False
    stored = str(json.loads(config.read_text()).get("vlm_model_name") or "")
    if not stored.startswith(ASSETS_PREFIX):
        return False
    vlm_dir = resolve_vlm_dir(stored)  # FileNotFoundError names the shipped backbones
    if not any(a.startswith("--policy.vlm_model_name") for a in argv):
        argv.append(f"--policy.vlm_model_name={vlm_dir}")
    _point_tokenizer_at(str(vlm_dir), PROCESSOR_MODULES[prog])
    return True


def _point_tokenizer_at(vlm_dir: str, module_names: tuple[str, ...]) -> None:
    import importlib

    modules = [importlib.import_module(name) for name in module_names]
    main = sys.modules.get("__main__")
    if getattr(getattr(main, "__spec__", None), "name", "") in module_names:
        modules.append(main)  # python -m lerobot.scripts.lerobot_eval
    for mod in modules:
        original = mod.make_pre_post_processors

        def make_pre_post_processors(*args, _original=original, preprocessor_overrides=None, **kwargs):
            overrides = dict(preprocessor_overrides or {})
            overrides.setdefault("tokenizer_processor", {"tokenizer_name": vlm_dir})
            return _original(*args, preprocessor_overrides=overrides, **kwargs)

        mod.make_pre_post_processors = make_pre_post_processors


#: lerobot's name of the one camera of its Meta-World env, which pfd-gym's checkpoints read
POLICY_CAMERA = "observation.image"


def _arg_value(argv: list[str], name: str) -> str | None:
    for arg in argv:
        if arg.startswith(f"--{name}="):
            return arg.split("=", 1)[1]
    return None


def fix_robot_camera_args(argv: list[str]) -> bool:
    """Add the camera's ``--rename_map`` for ``--robot.type=metaworld`` and a policy reading ``observation.image``."""
    if _arg_value(argv, "robot.type") != "metaworld" or any(a.startswith("--rename_map") for a in argv):
        return False
    policy = _arg_value(argv, "policy.path")
    config = Path(policy) / "config.json" if policy else None
    if config is None or not config.is_file():
        return False
    features = json.loads(config.read_text()).get("input_features") or {}
    visual = [k for k, ft in features.items() if ft.get("type") == "VISUAL"]
    if visual != [POLICY_CAMERA]:
        return False
    camera = _arg_value(argv, "robot.camera_name") or "image"
    argv.append("--rename_map=" + json.dumps({f"observation.images.{camera}": POLICY_CAMERA}))
    return True
