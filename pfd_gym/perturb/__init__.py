"""Low-rank perturbation of a torch module tree: targets, factors, hooks, policy adapters."""

from .adapters import PolicyAdapter
from .lowrank import LowRankFactors, episode_generator, perturbed, sample_factors
from .policy_types import POLICY_TYPES, PolicyType, adapter_for, known_type, policy_type
from .targets import linear_names, resolve_targets

__all__ = [
    "POLICY_TYPES",
    "LowRankFactors",
    "PolicyAdapter",
    "PolicyType",
    "adapter_for",
    "episode_generator",
    "linear_names",
    "perturbed",
    "policy_type",
    "known_type",
    "resolve_targets",
    "sample_factors",
]
