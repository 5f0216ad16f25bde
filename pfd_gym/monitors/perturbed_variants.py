"""What PFD and activation noise share: K variants of one policy, variant 0 the base, all on one z0."""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager

import torch

from ..perturb.policy_types import known_type
from ..perturb.targets import resolve_targets
from .base import VarianceMonitor
from .passes import Pass, repeat_noise, split_passes, variant_groups

MODES = ("batched", "sequential")


class PerturbedVariants(VarianceMonitor):
    """A monitor of K variants: variant 0 the base policy, 1..K-1 perturbed at target layers.

    A subclass says how a variant is perturbed (:meth:`_variant_context`) and
    what an entry keeps for an episode (``_resize_entries``, ``_start_entry``);
    the rest is shared: the checks of K, ``mode`` and sigma, the targets
    (``target_names``) and their batch axes, one generation noise z0 shared by
    every variant, the passes of ``mode`` / ``exact_base``, the executed chunk
    (variant 0's) and u_t, the variance of the K chunks under ``reduce``.
    """

    calibration_exempt = ("seed", "mode", "exact_base", "batch_dim")

    def _set_variants(self, sigma: float, num_variants: int, targets, seed: int, mode: str, batch_dim: int | None,
                      exact_base: bool) -> None:
        """Check and set the shared parameters; resolve the targets and their batch axes."""
        if num_variants < 2:
            raise ValueError(f"num_variants must be >= 2 (variant 0 plus at least one perturbed), got {num_variants}")
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if sigma < 0:
            raise ValueError(f"sigma must be >= 0, got {sigma}")
        self.sigma = float(sigma)
        self.num_variants = int(num_variants)
        self.targets = targets
        self.seed = int(seed)
        self.mode = mode
        self.batch_dim = batch_dim
        self.exact_base = bool(exact_base)
        #: the nn.Linear modules perturbed, resolved from ``targets``
        self.target_names = resolve_targets(self.policy, targets)
        # The batch axis is a property of each layer, not of how it was selected: the policy type's
        # layouts hold for explicit names too; the hooks check the size at every call.
        preset = known_type(self.policy)
        self.batch_dims = {
            name: int(batch_dim) if batch_dim is not None else (preset.batch_dim(name) if preset else 0)
            for name in self.target_names
        }

    def settings(self):
        # The resolved names, so that "auto" and the same names given explicitly calibrate alike.
        return {**super().settings(), "targets": list(self.target_names)}

    @property
    def defers_score(self) -> bool:
        """Whether :meth:`predict_split` returns the chunk before the perturbed variants run."""
        return self.mode == "sequential" or self.exact_base

    @torch.no_grad()
    def variant_chunks(self, batch: dict, noise: torch.Tensor | None = None) -> torch.Tensor:
        """The K variants' chunks, shape (K, B, H, d), all on the same generation noise (one inference)."""
        first, rest = self._split(batch, noise)
        return torch.cat([first, rest()])

    def _variant_context(self, batch_size: int) -> Callable[[range], AbstractContextManager]:
        """For one inference at batch ``batch_size``: variants -> the context that perturbs them in a pass."""
        raise NotImplementedError

    def _split(self, batch: dict, noise: torch.Tensor | None):
        B, noise = self._entry_noise(batch, noise)
        context = self._variant_context(B)
        passes = [
            Pass(copies=len(v), noise=repeat_noise(noise, len(v)), context=lambda v=v: context(v))
            for v in variant_groups(self.num_variants, self.mode, self.exact_base)
        ]
        return split_passes(self.adapter, batch, passes, self.adapter.can_share_prefix(self.target_names))
