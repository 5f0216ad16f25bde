"""Random low-rank perturbations applied as an additive path on layer outputs.

For a target ``nn.Linear`` with weight W0 (d_out x d_in), variant k >= 1 uses
``W0 + dW_k`` with ``dW_k = sigma / sqrt(d_in) * A_k @ B_k.T`` (A_k: d_out x r,
B_k: d_in x r, entries N(0, 1)).  dW_k is never formed and W0 is never written:
a forward hook adds ``sigma / sqrt(d_in) * (x @ B_k) @ A_k.T`` to the output, the
way peft's LoRA layers add their path beside a frozen base weight.  Variant 0 is
the unperturbed base policy and gets no path.

Factors carry an *entry* axis E: each entry of a batch (one sub-env of a
vector env) has the factors of its own episode.  E = 1 shares one set of
factors across the whole batch.
"""

from __future__ import annotations

import math
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from .variant_hooks import base_only, forward_hooks, variants_hook


def episode_generator(seed: int, episode: int) -> torch.Generator:
    """A CPU generator for one episode's factors; independent streams per (seed, episode)."""
    entropy = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(episode) & 0xFFFFFFFF])
    return torch.Generator(device="cpu").manual_seed(int(entropy.generate_state(1, dtype=np.uint64)[0] >> 1))


def sample_factors(
    layer: nn.Linear, num_perturbed: int, rank: int, sigma: float, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """One episode's (A, B) for one layer: A (K-1, d_out, r) scaled by sigma/sqrt(d_in), B (K-1, d_in, r)."""
    d_out, d_in = layer.weight.shape
    r = min(rank, d_out, d_in)
    # Drawn on the CPU in float32 so that factors do not depend on the device (nor on a default device
    # set by torch.set_default_device), then moved to the layer's.
    A = torch.randn(num_perturbed, d_out, r, generator=generator, device="cpu") * (sigma / math.sqrt(d_in))
    B = torch.randn(num_perturbed, d_in, r, generator=generator, device="cpu")
    w = layer.weight
    return A.to(device=w.device, dtype=w.dtype), B.to(device=w.device, dtype=w.dtype)


@dataclass
class LowRankFactors:
    """Factors of the K-1 perturbed variants of one target layer for E entries.

    ``A`` is (K-1, E, d_out, r) and already carries sigma / sqrt(d_in);
    ``B`` is (K-1, E, d_in, r).  This is the only copy the monitor holds:
    entries are written into it in place (:meth:`fill`), so the hooks read
    the same storage and nothing is stacked per call.
    """

    A: torch.Tensor
    B: torch.Tensor

    @classmethod
    def empty(cls, layer: nn.Linear, num_perturbed: int, num_entries: int, rank: int) -> "LowRankFactors":
        """Storage for ``num_entries`` entries of ``layer``'s factors, on the layer's device and dtype."""
        d_out, d_in = layer.weight.shape
        r = min(rank, d_out, d_in)
        w = layer.weight
        return cls(
            A=torch.empty(num_perturbed, num_entries, d_out, r, device=w.device, dtype=w.dtype),
            B=torch.empty(num_perturbed, num_entries, d_in, r, device=w.device, dtype=w.dtype),
        )

    def fill(self, entry: int, layer: nn.Linear, sigma: float, generator: torch.Generator) -> None:
        """Draw entry ``entry``'s factors (as :func:`sample_factors`) into the storage."""
        A, B = sample_factors(layer, self.A.shape[0], self.A.shape[-1], sigma, generator)
        self.A[:, entry].copy_(A)
        self.B[:, entry].copy_(B)

    @property
    def num_entries(self) -> int:
        return self.A.shape[1]

    @property
    def nbytes(self) -> int:
        return self.A.numel() * self.A.element_size() + self.B.numel() * self.B.element_size()

    def delta(self, x: torch.Tensor, variants: slice) -> torch.Tensor:
        """Low-rank path for x of shape (V, E, N, d_in) -> (V, E, N, d_out)."""
        A, B = self.A[variants].to(x.dtype), self.B[variants].to(x.dtype)
        V, E, N, d_in = x.shape
        flat = x.reshape(V * E, N, d_in)
        B = B.reshape(V * E, d_in, B.shape[-1])
        A = A.reshape(V * E, A.shape[-2], A.shape[-1])
        out = torch.bmm(torch.bmm(flat, B), A.transpose(1, 2))
        return out.reshape(V, E, N, -1)


def _entries(factors: LowRankFactors, rows: int, name: str) -> int:
    E = factors.num_entries
    if E != 1 and rows % E:
        raise RuntimeError(
            f"PFD target {name!r}: the monitor holds factors for {E} entries but the layer sees a batch of "
            f"{rows}; reset the monitor with num_entries equal to the batch size"
        )
    return E


def _variants_hook(factors: LowRankFactors, variants: range, batch_dim: int, name: str, rows: int | None):
    """Hook for the variants in ``variants`` riding along the batch axis, variant-major.

    Variant 0 gets no path, variant k >= 1 gets factors k-1; the batch axis
    is checked and split by `pfd_gym.perturb.variant_hooks.variants_hook`.
    """

    def term(x, out, perturbed: range):
        return factors.delta(x, slice(perturbed.start - 1, perturbed.stop - 1))

    return variants_hook(term, variants, batch_dim, name, rows, lambda n: _entries(factors, n, name))


@contextmanager
def perturbed(
    model: nn.Module,
    factors: dict[str, LowRankFactors],
    variants: range,
    *,
    batch_dim: int | dict[str, int] = 0,
    rows: int | None = None,
):
    """Attach the low-rank paths for the duration of the block, then remove them.

    The batch axis of the block's forward pass holds the variants
    ``variants`` (a range of variant indices), variant-major: ``range(K)`` is
    all K in one pass, ``range(1, K)`` the perturbed ones, ``range(k, k + 1)``
    one variant (the sequential fallback).  ``batch_dim`` is that axis inside
    the targets (one int, or one per target name); ``rows``, when given, is
    the size it must have (variants x batch), checked at every call.  Hooks
    are removed even when the block raises, and act only in the thread that
    entered the block: another thread's concurrent forward pass through the
    same modules (the asynchronous monitor's next unperturbed pass) is not
    perturbed.
    """
    hooks = {}
    if not base_only(variants):
        for name, f in factors.items():
            dim = batch_dim[name] if isinstance(batch_dim, dict) else batch_dim
            hooks[name] = _variants_hook(f, variants, dim, name, rows)
    with forward_hooks(model, hooks):
        yield
