"""PFD: perturbation-based failure detection (docs/method.md)."""

from __future__ import annotations

from torch import nn

from ..perturb.lowrank import LowRankFactors, episode_generator, perturbed
from ..perturb.policy_types import known_type
from ..scoring import POSITION_DIMS
from .perturbed_variants import MODES, PerturbedVariants

__all__ = ["MODES", "PFD"]


class PFD(PerturbedVariants):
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
        if rank < 1:
            raise ValueError(f"rank must be >= 1, got {rank}")
        if sigma is None:
            preset = known_type(policy)
            if preset is None:
                raise ValueError("sigma is required for a policy without a preset")
            sigma = preset.sigma
        self.rank = int(rank)
        self._set_variants(sigma, num_variants, targets, seed, mode, batch_dim, exact_base)
        self._factors: dict[str, LowRankFactors] | None = None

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

    def _variant_context(self, batch_size: int):
        factors = self._factors  # this inference's: a later reset does not change a pending score

        def context(variants: range):
            return perturbed(self.policy, factors, variants, batch_dim=self.batch_dims, rows=len(variants) * batch_size)

        return context
