"""Gaussian noise on hidden activations: the second perturbation family (after arXiv 2606.20754).

For a target module with output h (one row of the batch: N tokens x d
features), variant k >= 1 computes ``h + sigma * rms(h) * eps`` instead of h,
where ``rms(h)`` is the root mean square of h over the feature axis, per token
(shape N x 1), and ``eps`` (N x d) has i.i.d. N(0, 1) entries.  The noise is
relative: per token its RMS is ``sigma`` times the activation's, whatever the
layer's scale, so one sigma means the same thing in every layer and every
policy.  rms(h) is that variant's own h, downstream of the noise the variant
got in earlier targets.  Variant 0 gets nothing; no weight is written.

When eps is drawn (docs/method.md, "Activation noise"): afresh at every
inference.  Each batch entry keeps a CPU generator seeded by (seed, episode)
(`pfd_gym.perturb.lowrank.episode_generator`); at each inference one
``row seed`` per batch row is drawn from it (`draw_row_seeds`).  The eps of
row b, variant k, at the c-th call (0-based, within the pass) of target l (its
index in the monitor's target list) comes from a generator of its own,
seeded by ``(row seed, l, c, k)`` (`eps_seed`), on the activation's device.
So eps depends on neither the mode (batched, sequential, exact_base) nor which
other variants share the pass, a seeded episode is reproducible, and the same
inputs at the same inference of an episode give the same u_t.  On a GPU the
draws come from the device's generator: reproducible there, but other numbers
than on the CPU.
"""

from __future__ import annotations

from contextlib import contextmanager

import numpy as np
import torch
from torch import nn

from .variant_hooks import base_only, forward_hooks, variants_hook

#: the default sigma: noise with 10% of each token's activation RMS (not tuned on data)
DEFAULT_SIGMA = 0.1
#: row seeds are drawn in [0, 2**62)
_ROW_SEED_HIGH = 2**62


def draw_row_seeds(generators: list[torch.Generator], batch: int) -> list[int]:
    """One seed per batch row for this inference: row b from entry b's generator, or all from entry 0's.

    With one generator per row (one episode per sub-env) each row draws one
    seed; with a single generator for the whole batch the rows draw in order
    from it, as `Sampling` draws its extra noise.
    """
    per_entry = len(generators) == batch
    return [
        int(torch.randint(0, _ROW_SEED_HIGH, (1,), generator=generators[b if per_entry else 0]))
        for b in range(batch)
    ]


def eps_seed(row_seed: int, target: int, call: int, variant: int) -> int:
    """The seed of eps for one (row, target, call, variant); independent streams for distinct tuples."""
    entropy = np.random.SeedSequence([int(row_seed), int(target), int(call), int(variant)])
    return int(entropy.generate_state(1, dtype=np.uint64)[0] >> 1)


def draw_eps(shape: tuple[int, ...], row_seed: int, target: int, call: int, variant: int, device) -> torch.Tensor:
    """eps (float32, N(0, 1) entries) of one (row, target, call, variant), drawn on ``device``."""
    generator = torch.Generator(device=device).manual_seed(eps_seed(row_seed, target, call, variant))
    return torch.randn(shape, generator=generator, device=device, dtype=torch.float32)


def token_rms(h: torch.Tensor) -> torch.Tensor:
    """The root mean square of ``h`` over its last (feature) axis, kept as a size-1 axis, in float32."""
    return h.float().pow(2).mean(dim=-1, keepdim=True).sqrt()


def noise_term(out: torch.Tensor, sigma: float, row_seeds: list[int], target: int, call: int,
               variants: range) -> torch.Tensor:
    """``sigma * rms(h) * eps`` for ``out`` (V, B, N, d): V variants (indices ``variants``) of B rows."""
    V, B, N, d = out.shape
    if len(row_seeds) != B:
        raise RuntimeError(f"{len(row_seeds)} row seeds for a layer batch of {B} rows")
    eps = torch.stack([
        torch.stack([draw_eps((N, d), row_seeds[b], target, call, k, out.device) for b in range(B)])
        for k in variants
    ])
    return sigma * token_rms(out) * eps


def _noise_hook(sigma: float, row_seeds: list[int], target: int, variants: range, batch_dim: int, name: str,
                rows: int | None):
    calls = [0]  # the c of eps_seed: a target may run several times in one pass (e.g. once per denoising step)

    def term(x, out, perturbed: range):
        call, calls[0] = calls[0], calls[0] + 1
        return noise_term(out, sigma, row_seeds, target, call, perturbed)

    # every row of a variant has its own eps, so the rows are the entries
    return variants_hook(term, variants, batch_dim, name, rows, lambda n: n, label="activation-noise target")


@contextmanager
def noised(
    model: nn.Module,
    targets: list[str],
    sigma: float,
    row_seeds: list[int],
    variants: range,
    *,
    batch_dim: int | dict[str, int] = 0,
    rows: int | None = None,
):
    """Add the activation noise to ``targets``' outputs for the duration of the block, then remove the hooks.

    As `pfd_gym.perturb.lowrank.perturbed`: the block's pass carries the
    variants ``variants`` variant-major along the batch axis (``batch_dim``
    inside the targets; ``rows`` its size, checked at every call); variant 0
    is untouched; hooks act only in this thread and are removed even when the
    block raises.  ``row_seeds`` (one per batch row, `draw_row_seeds`) fix
    this inference's eps; target l is ``targets[l]``.
    """
    hooks = {}
    if not base_only(variants):
        for index, name in enumerate(targets):
            dim = batch_dim[name] if isinstance(batch_dim, dict) else batch_dim
            hooks[name] = _noise_hook(sigma, row_seeds, index, variants, dim, name, rows)
    with forward_hooks(model, hooks):
        yield
