"""Policies pfd-gym builds, trains and ships."""

from .checkpoints import (
    CHECKPOINTS_DIR,
    list_reference_policies,
    load_reference_policy,
    reference_policy_dir,
)
from .factory import (
    IMAGE_KEY,
    STATE_KEY,
    TINY_VLM_DIR,
    make_policy_from_config,
    make_processors,
    tiny_act_config,
    tiny_smolvla_config,
    to_policy_batch,
)

__all__ = [
    "CHECKPOINTS_DIR",
    "IMAGE_KEY",
    "STATE_KEY",
    "TINY_VLM_DIR",
    "make_policy_from_config",
    "make_processors",
    "tiny_act_config",
    "tiny_smolvla_config",
    "list_reference_policies",
    "load_reference_policy",
    "reference_policy_dir",
    "to_policy_batch",
]
