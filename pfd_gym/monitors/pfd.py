"""PFD: perturbation-based failure detection (docs/method.md)."""

from __future__ import annotations

import torch
from torch import nn

from ..perturb.lowrank import LowRankFactors, episode_generator, perturbed
from ..perturb.policy_types import known_type
from ..perturb.targets import resolve_targets
from ..scoring import POSITION_DIMS
from .base import VarianceMonitor
from .passes import Pass, repeat_noise, split_passes, variant_groups

MODES = ("batched", "sequential")


class PFD(VarianceMonitor):
    """K local variants of a policy by random low-rank weight perturbations.

    Variant 0 is the base policy; variants 1..K-1 add
    ``sigma / sqrt(d_in) * A_k @ B_k.T`` to each target weight, as a path on
    the layer's output (the weights are never written).  All variants see the
    same generation noise; the population variance of their chunks is u_t.

    Args:
        policy: a lerobot policy (SmolVLA, pi0, pi0.5, ACT, ...) or any module
            with ``predict_action_chunk(batch) -> (B, H, d)``.
        sigma: perturbation scale; ``None`` takes the preset's default.
        rank: r = min(rank, d_out, d_in) per target.
        num_variants: K, including the unperturbed variant 0.
        targets: ``"auto"`` (preset of the policy type) or glob pattern(s)
            over ``nn.Linear`` module names; ``target_names`` holds what they
            resolve to.
        seed: factors of episode e come from (seed, e); reproducible.
        mode: ``"batched"`` (variants along the batch axis) or
            ``"sequential"`` (K passes).
        exact_base: in batched mode, run variant 0 as its own pass at batch B
            -- the very computation of the unmonitored policy, so the executed
            chunk is bit for bit the unmonitored one -- and the K-1 perturbed
            variants in one pass.  ``False`` puts all K in one pass; the
            executed chunk then equals the unmonitored one up to float
            rounding (batch size changes the order of BLAS reductions).
        batch_dim: batch axis inside the target layers (``None``: per layer,
            from the policy type's layouts, e.g. 1 in ACT's sequence-first
            transformers, else 0).  Every call checks that the axis holds the
            pass's rows and raises otherwise.
        reduce: what u_t averages (`pfd_gym.scoring.chunk_variance`):
            ``"mean"`` (the paper), ``"normalized"`` (per action dim, by the
            reference set's action variance; needs ``fit(reference)``) or
            ``"position"`` (the dims ``position_dims`` only).
        position_dims: the action dims ``reduce="position"`` keeps.

    Example (``policy``: a lerobot SmolVLA; ``batch``: its pre-processed
    observation of one env):
        >>> import torch
        >>> pfd = PFD(policy, sigma=0.1, num_variants=5, seed=0)
        >>> pfd.reset(seed=0)
        >>> noise = torch.randn(1, policy.config.chunk_size, policy.config.max_action_dim)
        >>> chunk, u = pfd.predict(batch, noise=noise)
        >>> torch.equal(chunk, policy.predict_action_chunk(batch, noise=noise))  # what the robot executes
        True
        >>> u.shape, bool(u[0] > 0)
        (torch.Size([1]), True)
    """

    name = "pfd"
    calibration_exempt = ("seed", "mode", "exact_base", "batch_dim")

    def __init__(
        self,
        policy: nn.Module,
        sigma: float | None = None,
        rank: int = 64,
        num_variants: int = 5,
        targets="auto",
        seed: int = 0,
        mode: str = "batched",
        batch_dim: int | None = None,
        exact_base: bool = True,
        reduce: str = "mean",
        position_dims=POSITION_DIMS,
    ):
        super().__init__(policy)
        self._set_reduce(reduce, position_dims)
        if num_variants < 2:
            raise ValueError(f"num_variants must be >= 2 (variant 0 plus at least one perturbed), got {num_variants}")
        if rank < 1:
            raise ValueError(f"rank must be >= 1, got {rank}")
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        preset = known_type(policy)
        if sigma is None:
            if preset is None:
                raise ValueError("sigma is required for a policy without a preset")
            sigma = preset.sigma
        if sigma < 0:
            raise ValueError(f"sigma must be >= 0, got {sigma}")
        self.sigma = float(sigma)
        self.rank = int(rank)
        self.num_variants = int(num_variants)
        self.targets = targets
        self.seed = int(seed)
        self.mode = mode
        self.batch_dim = batch_dim
        self.exact_base = bool(exact_base)
        #: the nn.Linear modules perturbed, resolved from ``targets``
        self.target_names = resolve_targets(policy, targets)
        # The batch axis is a property of each layer, not of how it was selected: the policy type's
        # layouts hold for explicit names too; the hooks check the size at every call.
        self.batch_dims = {
            name: int(batch_dim) if batch_dim is not None else (preset.batch_dim(name) if preset else 0)
            for name in self.target_names
        }
        self._factors: dict[str, LowRankFactors] | None = None

    def settings(self):
        # The resolved names, so that "auto" and the same names given explicitly calibrate alike.
        return {**super().settings(), "targets": list(self.target_names)}

    def _resize_entries(self, num_entries: int) -> None:
        modules = dict(self.policy.named_modules())
        self._factors = {
            name: LowRankFactors.empty(modules[name], self.num_variants - 1, num_entries, self.rank)
            for name in self.target_names
        }

    def _start_entry(self, index: int, episode: int) -> None:
        generator = episode_generator(self.seed, episode)
        modules = dict(self.policy.named_modules())
        for name in self.target_names:
            self._factors[name].fill(index, modules[name], self.sigma, generator)

    @property
    def factors(self) -> dict[str, LowRankFactors] | None:
        """Per target, the factors of every entry ((K-1, E, ...) tensors); ``None`` before the first reset."""
        return self._factors

    @property
    def extra_bytes(self) -> int:
        """Bytes of the factors, the only memory the perturbation holds (one copy)."""
        return sum(f.nbytes for f in (self._factors or {}).values())

    @property
    def defers_score(self) -> bool:
        """Whether :meth:`predict_split` returns the chunk before the perturbed variants run."""
        return self.mode == "sequential" or self.exact_base

    @torch.no_grad()
    def predict_prepared(self, batch: dict, noise: torch.Tensor | None = None):
        """Run all K variants; return (variant 0's chunk (B, H, d), u_t (B,))."""
        chunk, score = self.predict_split(batch, noise)
        return chunk, score()

    @torch.no_grad()
    def predict_split(self, batch: dict, noise: torch.Tensor | None = None):
        """(variant 0's chunk (B, H, d), a callable that runs the perturbed variants and returns u_t (B,)).

        The chunk is computed here, as the unmonitored policy computes it; the
        callable may run in another thread while the chunk executes (that is
        what `AsyncMonitor` does).  The synchronous :meth:`predict` calls the
        same two pieces one after the other, so both give the same u_t.
        """
        self._check_ready()
        first, rest = self._split_variants(batch, noise)

        def score() -> torch.Tensor:
            return self.variance_score(torch.cat([first, rest()]))

        return first[0], score

    @torch.no_grad()
    def variant_chunks(self, batch: dict, noise: torch.Tensor | None = None) -> torch.Tensor:
        """The K variants' chunks, shape (K, B, H, d), all on the same noise."""
        first, rest = self._split_variants(batch, noise)
        return torch.cat([first, rest()])

    def _split_variants(self, batch: dict, noise: torch.Tensor | None):
        B = self._check_entries(batch)
        if noise is None:
            device = next(self.policy.parameters()).device
            noise = self.adapter.sample_noise(B, device)
        elif noise.shape[0] != B:
            raise ValueError(f"noise has batch size {noise.shape[0]} but the batch has {B}; pass one z0 per entry")
        factors = self._factors
        passes = [
            Pass(
                copies=len(v),
                noise=repeat_noise(noise, len(v)),
                context=lambda v=v: perturbed(
                    self.policy, factors, v, batch_dim=self.batch_dims, rows=len(v) * B
                ),
            )
            for v in variant_groups(self.num_variants, self.mode, self.exact_base)
        ]
        return split_passes(self.adapter, batch, passes, self.adapter.can_share_prefix(self.target_names))
