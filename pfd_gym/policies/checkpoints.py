"""The reference policies shipped with pfd-gym: export and offline loading.

    from pfd_gym.policies import load_reference_policy
    policy, preprocessor, postprocessor = load_reference_policy("smolvla_mw4")

A checkpoint directory (``pfd_gym/assets/checkpoints/<name>/``) is a lerobot
pretrained-model directory (``config.json``, ``model.safetensors``, the
pre/post-processor JSON files with the dataset statistics in their
``.safetensors`` state files) plus ``training.json`` (how it was made).
It holds no absolute path: SmolVLA's ``vlm_model_name`` and its tokenizer name
are stored as the repository-relative name of the shipped backbone directory it
was trained on (``pfd_gym/assets/tiny_smolvlm``, ``pfd_gym/assets/smolvlm_256x8``,
...; `pfd_gym.policies.tiny_vlm.vlm_reference`) and re-pointed at that directory
of the installed package on load (`resolve_vlm_dir`), so the directory works
from any checkout and working directory, and with plain lerobot too when run
from the repository root.

Weights may be stored in float16 or bfloat16 to keep a checkpoint small (ACT's
resnet18 is 45 MB in float32); they are cast back to float32 on load, so the
policy computes in float32 with the rounded weights. The success rates in
docs/policies.md are measured with the loaded (rounded) weights.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from .factory import TINY_VLM_DIR
from .tiny_vlm import resolve_vlm_dir, vlm_reference

#: Where the shipped checkpoints live.
CHECKPOINTS_DIR = Path(__file__).resolve().parents[1] / "assets" / "checkpoints"
#: What a checkpoint stores instead of the absolute path of the tiny SmolVLM
#: (other shipped backbones: ``pfd_gym/assets/<dir>``, see `vlm_reference`).
VLM_PLACEHOLDER = vlm_reference(TINY_VLM_DIR)
#: Where the deep-ensemble members live: ``<policy>/seed_<S>/`` (experiments/ensemble)
ENSEMBLE_DIR = Path(__file__).resolve().parents[1] / "assets" / "ensemble"
TRAINING_RECORD = "training.json"
_MODEL_FILE = "model.safetensors"
_DTYPE_KEY = "pfd_gym_weights_dtype"


def list_reference_policies() -> list[str]:
    """Names of the checkpoints shipped under `CHECKPOINTS_DIR`."""
    if not CHECKPOINTS_DIR.is_dir():
        return []
    return sorted(p.name for p in CHECKPOINTS_DIR.iterdir() if (p / "config.json").is_file())


def ensemble_members(name: str) -> list[str]:
    """The shipped deep-ensemble members of reference policy ``name`` (``"<name>/seed_<S>"``, by seed); [] if none."""
    root = ENSEMBLE_DIR / str(name)
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if p.name.startswith("seed_") and (p / "config.json").is_file()]
    return [f"{name}/{p.name}" for p in sorted(found, key=lambda p: int(p.name.split("_", 1)[1]))]


def _checkpoint_dir(name: str | Path, root: Path) -> Path | None:
    """``name`` itself if it is a checkpoint directory, else ``root / name`` if that is one, else None."""
    for path in (Path(name), root / str(name)):
        if (path / "config.json").is_file():
            return path
    return None


def ensemble_member_dir(member: str | Path) -> Path:
    """The directory of a member named by `ensemble_members` (or ``member`` itself if it is a checkpoint directory)."""
    path = _checkpoint_dir(member, ENSEMBLE_DIR)
    if path is None:
        shipped = [m for d in sorted(ENSEMBLE_DIR.iterdir()) if d.is_dir() for m in ensemble_members(d.name)] \
            if ENSEMBLE_DIR.is_dir() else []
        raise ValueError(f"unknown ensemble member {str(member)!r}; shipped: {', '.join(shipped) or '(none)'}, "
                         f"or a checkpoint directory")
    return path


def checkpoint_digest(path: str | Path) -> str:
    """A digest of a checkpoint directory's files (names and bytes), not of where it lies."""
    import hashlib

    h = hashlib.sha1()
    for f in sorted(Path(path).iterdir()):
        if f.is_file():
            h.update(f.name.encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:12]


def reference_policy_dir(name: str | Path) -> Path:
    """The directory of shipped checkpoint `name` (or `name` itself if it is a checkpoint directory)."""
    path = _checkpoint_dir(name, CHECKPOINTS_DIR)
    if path is None:
        valid = ", ".join(list_reference_policies()) or "(none shipped)"
        raise ValueError(f"unknown reference policy {name!r}; valid names: {valid}")
    return path


def training_record(name: str | Path) -> dict[str, Any]:
    """The ``training.json`` of a checkpoint (command, timings, loss curve)."""
    path = reference_policy_dir(name) / TRAINING_RECORD
    return json.loads(path.read_text()) if path.is_file() else {}


def _rewrite_json(path: Path, fn) -> None:
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data, indent=4))


def point_tokenizer(data: dict, name: str) -> None:
    """Point every tokenizer step of a processor config (``policy_*processor.json``'s dict) at backbone ``name``."""
    for step in data.get("steps", []):
        cfg = step.get("config") or {}
        if "tokenizer_name" in cfg:
            cfg["tokenizer_name"] = name


def export_checkpoint(
    src: str | Path,
    dst: str | Path,
    *,
    weights_dtype: str = "float32",
    training: dict | None = None,
    overwrite: bool = True,
) -> Path:
    """Copy lerobot pretrained-model directory `src` to `dst` in pfd-gym's layout.

    `weights_dtype` ("float32", "float16" or "bfloat16") is the dtype the floating
    point weights are stored in. `training` is written to ``training.json``
    without machine-specific paths.
    """
    import torch
    from safetensors.torch import load_file, save_file

    src, dst = Path(src), Path(dst)
    dtype = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}[weights_dtype]
    if dst.exists():
        if not overwrite:
            raise FileExistsError(dst)
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    for f in sorted(src.iterdir()):
        if f.name.startswith("policy_") or f.name == "config.json":
            shutil.copy2(f, dst / f.name)

    state = load_file(src / _MODEL_FILE)
    state = {k: (v.to(dtype) if v.is_floating_point() else v).contiguous() for k, v in state.items()}
    save_file(state, dst / _MODEL_FILE, metadata={"format": "pt", _DTYPE_KEY: weights_dtype})

    config = json.loads((dst / "config.json").read_text())
    # a resumed lerobot run stores the checkpoint it resumed from: a path of the training machine
    config["pretrained_path"] = None
    if "vlm_model_name" in config:
        vlm = vlm_reference(config["vlm_model_name"])
        config["vlm_model_name"] = vlm
        for f in dst.glob("policy_*processor.json"):
            _rewrite_json(f, lambda d: point_tokenizer(d, vlm))
    (dst / "config.json").write_text(json.dumps(config, indent=4))

    record = dict(training or {})
    record.pop("pretrained_dir", None)
    record["weights_dtype"] = weights_dtype
    record["parameters"] = int(sum(v.numel() for v in state.values()))
    (dst / TRAINING_RECORD).write_text(json.dumps(record, indent=1))
    for f in dst.iterdir():
        f.chmod(0o644)
    return dst


def load_reference_policy(name: str | Path, device: str = "cpu") -> tuple[Any, Any, Any]:
    """Load a shipped reference policy offline: ``(policy, preprocessor, postprocessor)``.

    `name` is a checkpoint under `CHECKPOINTS_DIR` (see `list_reference_policies`)
    or a checkpoint directory. The policy is in eval mode, float32, on `device`.
    The preprocessor turns a lerobot observation batch (plus ``task``) into the
    policy's input; the postprocessor un-normalises its actions.
    """
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    path = reference_policy_dir(name)
    config = PreTrainedConfig.from_pretrained(path)
    config.device = device
    vlm = None
    if hasattr(config, "vlm_model_name"):
        vlm = str(resolve_vlm_dir(config.vlm_model_name))
        config.vlm_model_name = vlm
    policy = get_policy_class(config.type).from_pretrained(path, config=config, strict=True)
    policy.float()  # weights stored in float16 / bfloat16 come back as float32
    policy.eval()
    pre_overrides: dict[str, Any] = {"device_processor": {"device": device}}
    if vlm is not None:
        pre_overrides["tokenizer_processor"] = {"tokenizer_name": vlm}
    preprocessor, postprocessor = make_pre_post_processors(
        config,
        pretrained_path=str(path),
        preprocessor_overrides=pre_overrides,
        postprocessor_overrides={"device_processor": {"device": device}},
    )
    return policy, preprocessor, postprocessor
