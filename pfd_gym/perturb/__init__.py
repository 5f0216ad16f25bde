"""Low-rank perturbation of a torch module tree: targets, factors, hooks, policy adapters."""

from .adapters import PolicyAdapter, adapter_for
from .lowrank import LowRankFactors, episode_generator, perturbed, sample_factors
from .targets import PRESETS, TargetPreset, linear_names, policy_type, preset_for, resolve_targets

__all__ = [
    "PRESETS",
    "LowRankFactors",
    "PolicyAdapter",
    "TargetPreset",
    "adapter_for",
    "episode_generator",
    "linear_names",
    "perturbed",
    "policy_type",
    "preset_for",
    "resolve_targets",
    "sample_factors",
]
