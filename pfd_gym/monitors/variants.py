"""Deprecated: renamed `pfd_gym.monitors.perturbed_variants` (this name is removed in 0.3.0)."""

import warnings

from .perturbed_variants import MODES, PerturbedVariants

warnings.warn(
    "pfd_gym.monitors.variants is renamed pfd_gym.monitors.perturbed_variants; the old name is removed in 0.3.0",
    DeprecationWarning,
    stacklevel=2,
)

__all__ = ["MODES", "PerturbedVariants"]
