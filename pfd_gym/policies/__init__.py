"""Policies pfd-gym builds, trains and ships."""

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
    "IMAGE_KEY",
    "STATE_KEY",
    "TINY_VLM_DIR",
    "make_policy_from_config",
    "make_processors",
    "tiny_act_config",
    "tiny_smolvla_config",
    "to_policy_batch",
]
