"""PFD: perturbation-based failure detection (DESIGN.md section 2)."""

from __future__ import annotations

from contextlib import nullcontext

import torch
from torch import nn

from ..perturb.adapters import adapter_for, batch_size, repeat_batch
from ..perturb.lowrank import LowRankFactors, episode_generator, perturbed
from ..perturb.targets import PRESETS, policy_type, resolve_targets
from ..scoring import chunk_variance
from .base import Monitor

MODES = ("batched", "sequential")


class PFD(Monitor):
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
            over ``nn.Linear`` module names.
        seed: factors of episode e come from (seed, e); reproducible.
        mode: ``"batched"`` (one pass, variants along the batch axis) or
            ``"sequential"`` (K passes).
        batch_dim: batch axis inside the target layers (``None``: the
            preset's, else 0; ACT's sequence-first layers use 1).

    Example:
        >>> pfd = PFD(policy, sigma=0.1, num_variants=5, seed=0)  # doctest: +SKIP
        >>> pfd.reset()                                             # doctest: +SKIP
        >>> chunk, u = pfd.predict(batch)                           # doctest: +SKIP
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
    ):
        super().__init__(policy)
        if num_variants < 2:
            raise ValueError(f"num_variants must be >= 2 (variant 0 plus at least one perturbed), got {num_variants}")
        if rank < 1:
            raise ValueError(f"rank must be >= 1, got {rank}")
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        preset = PRESETS.get(policy_type(policy))
        if sigma is None:
            if preset is None:
                raise ValueError("sigma is required for a policy without a preset")
            sigma = preset.sigma
        if sigma < 0:
            raise ValueError(f"sigma must be >= 0, got {sigma}")
        self.sigma = float(sigma)
        self.rank = int(rank)
        self.num_variants = int(num_variants)
        self.targets_spec = targets
        self.targets = resolve_targets(policy, targets)
        self.seed = int(seed)
        self.mode = mode
        if batch_dim is None:
            batch_dim = preset.batch_dim if (preset is not None and targets == "auto") else 0
        self.batch_dim = int(batch_dim)
        self.adapter = adapter_for(policy)
        self.factors_: dict[str, LowRankFactors] | None = None
        self.episode_: int | None = None
        self._next_episode = 0

    def _params(self):
        return {
            "sigma": self.sigma,
            "rank": self.rank,
            "num_variants": self.num_variants,
            "targets": list(self.targets),
            "seed": self.seed,
            "mode": self.mode,
        }

    def reset(self, seed: int | None = None) -> None:
        """Draw new factors for a new episode (episode ``seed`` if given, else the next one)."""
        if seed is not None:
            self._next_episode = int(seed)
        self.episode_ = self._next_episode
        self._next_episode += 1
        generator = episode_generator(self.seed, self.episode_)
        modules = dict(self.policy.named_modules())
        self.factors_ = {
            name: LowRankFactors.sample(modules[name], self.num_variants - 1, self.rank, self.sigma, generator)
            for name in self.targets
        }

    @property
    def extra_bytes(self) -> int:
        """Memory held for the perturbation: the factors only."""
        return sum(f.nbytes for f in (self.factors_ or {}).values())

    @torch.no_grad()
    def predict(self, batch: dict, noise: torch.Tensor | None = None):
        """Run all K variants; return (variant 0's chunk (B, H, d), u_t (B,))."""
        self.policy.eval()
        return self.predict_prepared(self.adapter.prepare(batch), noise)

    @torch.no_grad()
    def predict_prepared(self, batch: dict, noise: torch.Tensor | None = None):
        """As :meth:`predict`, for a batch the policy has already prepared (used by the wrapper)."""
        chunks = self.variant_chunks(batch, noise)
        return chunks[0], chunk_variance(chunks.float())

    @torch.no_grad()
    def variant_chunks(self, batch: dict, noise: torch.Tensor | None = None) -> torch.Tensor:
        """The K variants' chunks, shape (K, B, H, d), all on the same noise."""
        if self.factors_ is None:
            self.reset()
        B = batch_size(batch)
        K = self.num_variants
        if noise is None:
            device = next(self.policy.parameters()).device
            noise = self.adapter.sample_noise(B, device)
        elif noise.shape[0] != B:
            raise ValueError(f"noise has batch size {noise.shape[0]} but the batch has {B}; pass one z0 per entry")
        if self.mode == "sequential":
            chunks = []
            for k in range(K):
                with perturbed(self.policy, self.factors_, num_variants=K, variant=k):
                    chunks.append(self.adapter.chunk(dict(batch), noise))
            return torch.stack(chunks)
        share = self.adapter.can_share_prefix(self.targets)
        inputs = batch if share else repeat_batch(batch, K)
        noise_k = None if noise is None else noise.repeat(K, *([1] * (noise.ndim - 1)))
        fanout = self.adapter.shared_prefix(K) if share else nullcontext()
        with fanout, perturbed(self.policy, self.factors_, num_variants=K, batch_dim=self.batch_dim):
            chunk = self.adapter.chunk(dict(inputs), noise_k)
        if chunk.shape[0] != K * B:
            raise RuntimeError(f"policy returned {chunk.shape[0]} chunks for {K} variants x {B} entries")
        return chunk.reshape(K, B, *chunk.shape[1:])
