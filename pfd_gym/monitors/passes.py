"""Forward passes that carry several variants (or samples) of one batch at once."""

from __future__ import annotations

from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from typing import Callable, ContextManager

import torch
from torch import nn

from ..perturb.adapters import PolicyAdapter, batch_size, repeat_batch


@dataclass
class Pass:
    """``copies`` copies of the batch in one forward pass, variant-major.

    ``noise`` is the pass's generation noise, (copies * B, H, D), or None for a
    deterministic policy; ``context`` (e.g. perturbation hooks) is entered
    around the call.
    """

    copies: int
    noise: torch.Tensor | None = None
    context: Callable[[], ContextManager] | None = None


def repeat_noise(noise: torch.Tensor | None, copies: int) -> torch.Tensor | None:
    if noise is None or copies == 1:
        return noise
    return noise.repeat(copies, *([1] * (noise.ndim - 1)))


def variant_groups(num_variants: int, mode: str, exact_base: bool) -> list[range]:
    """The variants of each forward pass of a perturbation monitor, in order.

    ``"sequential"``: one pass per variant; batched with ``exact_base``:
    variant 0 alone (the unmonitored computation, bit for bit), then variants
    1..K-1 in one pass; batched without it: all K in one pass.
    """
    if mode == "sequential":
        return [range(k, k + 1) for k in range(num_variants)]
    if exact_base:
        return [range(0, 1), range(1, num_variants)]
    return [range(0, num_variants)]


@torch.no_grad()
def run_passes(adapter: PolicyAdapter, batch: dict, passes: list[Pass], share_prefix: bool) -> torch.Tensor:
    """The chunks of every pass, stacked: (sum of copies, B, H, d).

    With ``share_prefix`` the work before the first perturbed layer (SmolVLA's
    prefix embedding) runs once for all passes.  The first pass with one copy
    and no context is exactly the unmonitored computation.
    """
    first, rest = split_passes(adapter, batch, passes, share_prefix)
    return torch.cat([first, rest()])


@torch.no_grad()
def split_passes(
    adapter: PolicyAdapter, batch: dict, passes: list[Pass], share_prefix: bool
) -> tuple[torch.Tensor, Callable[[], torch.Tensor]]:
    """Run the first pass now; return its chunks (copies, B, H, d) and a callable that runs the others.

    The callable returns the other passes' chunks, stacked, and may run in
    another thread (the asynchronous monitor): it enters ``torch.no_grad``
    itself, since grad mode is per thread, and what it patches or hooks acts
    in its own thread only.  It reuses the first pass's prefix when
    ``share_prefix``.
    """
    B = batch_size(batch)
    cache: dict = {}

    def run(p: Pass) -> torch.Tensor:
        inputs = batch if (share_prefix or p.copies == 1) else repeat_batch(batch, p.copies)
        prefix = adapter.shared_prefix(p.copies, cache) if share_prefix else nullcontext()
        extra = p.context() if p.context is not None else nullcontext()
        with prefix, extra:
            chunk = adapter.chunk(dict(inputs), p.noise)
        if chunk.shape[0] != p.copies * B:
            raise RuntimeError(f"policy returned {chunk.shape[0]} chunks for {p.copies} copies x {B} entries")
        return chunk.reshape(p.copies, B, *chunk.shape[1:])

    first = run(passes[0])

    @torch.no_grad()
    def rest() -> torch.Tensor:
        if len(passes) == 1:
            return first[:0]
        return torch.cat([run(p) for p in passes[1:]])

    return first, rest


@contextmanager
def capture_input(module: nn.Module, store: dict, key: str = "input"):
    """Keep the input of the module's last call in ``store[key]`` while the block runs."""

    def hook(mod, args):
        store[key] = args[0].detach()

    handle = module.register_forward_pre_hook(hook)
    try:
        yield store
    finally:
        handle.remove()
