"""Deprecated: renamed `pfd_gym.perturb.variant_hooks` (this name is removed in 0.3.0)."""

import warnings

from .variant_hooks import Term, base_only, forward_hooks, split_rows, variants_hook

warnings.warn(
    "pfd_gym.perturb.variants is renamed pfd_gym.perturb.variant_hooks; the old name is removed in 0.3.0",
    DeprecationWarning,
    stacklevel=2,
)

__all__ = ["Term", "base_only", "forward_hooks", "split_rows", "variants_hook"]
