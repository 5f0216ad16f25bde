"""Random low-rank perturbations applied as an additive path on layer outputs.

For a target ``nn.Linear`` with weight W0 (d_out x d_in), variant k >= 1 uses
``W0 + dW_k`` with ``dW_k = sigma / sqrt(d_in) * A_k @ B_k.T`` (A_k: d_out x r,
B_k: d_in x r, entries N(0, 1)).  dW_k is never formed and W0 is never written:
a forward hook adds ``sigma / sqrt(d_in) * (x @ B_k) @ A_k.T`` to the output, the
way peft's LoRA layers add their path beside a frozen base weight.  Variant 0 is
the unperturbed base policy and gets no path.
"""

from __future__ import annotations

import math
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn


def episode_generator(seed: int, episode: int) -> torch.Generator:
    """A CPU generator for one episode's factors; independent streams per (seed, episode)."""
    entropy = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(episode) & 0xFFFFFFFF])
    return torch.Generator().manual_seed(int(entropy.generate_state(1, dtype=np.uint64)[0] >> 1))


@dataclass
class LowRankFactors:
    """Factors of the K-1 perturbed variants for one target layer.

    ``A`` (K-1, d_out, r) already carries the scale sigma / sqrt(d_in);
    ``B`` is (K-1, d_in, r).
    """

    A: torch.Tensor
    B: torch.Tensor

    @classmethod
    def sample(
        cls,
        layer: nn.Linear,
        num_perturbed: int,
        rank: int,
        sigma: float,
        generator: torch.Generator,
    ) -> "LowRankFactors":
        d_out, d_in = layer.weight.shape
        r = min(rank, d_out, d_in)
        # Drawn on the CPU in float32 so that factors do not depend on the device.
        A = torch.randn(num_perturbed, d_out, r, generator=generator)
        B = torch.randn(num_perturbed, d_in, r, generator=generator)
        A = A * (sigma / math.sqrt(d_in))
        w = layer.weight
        return cls(A=A.to(device=w.device, dtype=w.dtype), B=B.to(device=w.device, dtype=w.dtype))

    @property
    def nbytes(self) -> int:
        return self.A.numel() * self.A.element_size() + self.B.numel() * self.B.element_size()

    def delta(self, x: torch.Tensor, variants: slice | int) -> torch.Tensor:
        """Low-rank path (x @ B_k) @ A_k.T; x is (V, N, d_in) for a slice, (..., d_in) for one k."""
        if isinstance(variants, int):
            return (x @ self.B[variants].to(x.dtype)) @ self.A[variants].to(x.dtype).T
        B, A = self.B[variants].to(x.dtype), self.A[variants].to(x.dtype)
        return torch.bmm(torch.bmm(x, B), A.transpose(1, 2))


def _batched_hook(factors: LowRankFactors, num_variants: int, batch_dim: int, name: str):
    """Hook for K variants riding along the batch axis, variant-major (k * B + b)."""

    def hook(module, args, output):
        x = args[0]
        size = x.shape[batch_dim]
        if size % num_variants:
            raise RuntimeError(
                f"PFD target {name!r} saw {size} entries along its batch axis (dim {batch_dim}), which is not "
                f"a multiple of num_variants={num_variants}; the layer probably lays out its batch on another "
                f"axis (pass batch_dim=...) or runs before the point where variants split"
            )
        xs = x.movedim(batch_dim, 0)
        out = output.movedim(batch_dim, 0)
        shape = out.shape
        xs = xs.reshape(num_variants, -1, xs.shape[-1])
        out = out.reshape(num_variants, -1, out.shape[-1])
        delta = factors.delta(xs[1:], slice(None))
        out = torch.cat([out[:1], out[1:] + delta.to(out.dtype)], dim=0)
        return out.reshape(shape).movedim(0, batch_dim)

    return hook


def _single_variant_hook(factors: LowRankFactors, variant: int):
    def hook(module, args, output):
        return output + factors.delta(args[0], variant - 1).to(output.dtype)

    return hook


@contextmanager
def perturbed(
    model: nn.Module,
    factors: dict[str, LowRankFactors],
    *,
    num_variants: int,
    batch_dim: int = 0,
    variant: int | None = None,
):
    """Attach the low-rank paths for the duration of the block, then remove them.

    ``variant=None``: all K variants ride along the batch axis (variant-major),
    variant 0 unperturbed.  ``variant=k``: the whole batch is variant k (the
    sequential fallback).  Hooks are removed even when the block raises.
    """
    modules = dict(model.named_modules())
    handles = []
    try:
        if variant != 0:
            for name, f in factors.items():
                if variant is None:
                    hook = _batched_hook(f, num_variants, batch_dim, name)
                else:
                    hook = _single_variant_hook(f, variant)
                handles.append(modules[name].register_forward_hook(hook))
        yield
    finally:
        for handle in handles:
            handle.remove()
