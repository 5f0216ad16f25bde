"""Forward hooks that perturb the variants riding along a layer's batch axis, one perturbation family each.

Both perturbation families of pfd-gym -- the low-rank weight path
(`pfd_gym.perturb.lowrank`) and Gaussian noise on activations
(`pfd_gym.perturb.activation`) -- run K variants of one batch in a pass by
repeating the batch along its batch axis, variant-major, and add a term to the
output of each target layer for the perturbed variants only.  What the term is
differs; how the batch axis is found, checked, split into variants and put back
together, and how the hooks are attached and removed, is the same and lives
here.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Callable

import torch
from torch import nn

from .threads import in_thread

#: term(x, out, perturbed) -> the additive term for the perturbed variants; x (V, E, N, d_in) is the layer's
#: input and out (V, E, N, d_out) its output, split into those V variants and E entries, and ``perturbed`` the
#: range of their variant indices (all >= 1)
Term = Callable[[torch.Tensor, torch.Tensor, range], torch.Tensor]


def split_rows(t: torch.Tensor, batch_dim: int, groups: tuple[int, ...]) -> tuple[torch.Tensor, torch.Size]:
    """Move the batch axis first and split it (variant-major) into ``groups``; flatten the rest.

    Returns the split tensor (*groups, N, d) and the shape with the batch axis
    first, to undo the split with ``.reshape(shape).movedim(0, batch_dim)``.
    """
    moved = t.movedim(batch_dim, 0)
    return moved.reshape(*groups, -1, moved.shape[-1]), moved.shape


def variants_hook(
    term: Term,
    variants: range,
    batch_dim: int,
    name: str,
    rows: int | None,
    entries: Callable[[int], int],
    label: str = "PFD target",
):
    """A forward hook adding ``term`` to the output of the perturbed variants of ``variants``.

    Group g of the batch axis is variant ``variants[g]``; variant 0 rides along
    unperturbed.  ``rows`` is the number of rows the pass puts on the batch
    axis (variants x batch entries); a layer whose input has another size there
    lays out its batch elsewhere, and splitting it into variants would perturb
    the wrong rows, so it is refused.  ``entries(rows_per_variant)`` says into
    how many entries E each variant's rows are split (and may refuse a size).
    """
    groups = len(variants)
    skip = 1 if variants.start == 0 else 0
    perturbed = range(variants.start + skip, variants.stop)

    def hook(module, args, output):
        shape = tuple(args[0].shape)
        size = shape[batch_dim] if -len(shape) <= batch_dim < len(shape) else None
        expected = rows if rows is not None else size
        if size is None or size != expected or size % groups:
            fits = [d for d, n in enumerate(shape[:-1]) if n == expected]
            hint = f"; axis {fits[0]} has that size: pass batch_dim={fits[0]}" if len(fits) == 1 else ""
            raise RuntimeError(
                f"{label} {name!r}: its input has shape {shape}, but this pass carries {expected} rows "
                f"({groups} variant(s) x the batch) and axis {batch_dim}, taken as the batch axis, does not hold "
                f"them{hint}. The layer lays out its batch on another axis (ACT's transformer is sequence-first) "
                f"or runs before the point where variants split; pass batch_dim=... or other targets"
            )
        E = entries(size // groups)
        x, _ = split_rows(args[0], batch_dim, (groups, E))
        out, moved_shape = split_rows(output, batch_dim, (groups, E))
        delta = term(x[skip:], out[skip:], perturbed).to(out.dtype)
        out = torch.cat([out[:skip], out[skip:] + delta], dim=0) if skip else out + delta
        return out.reshape(moved_shape).movedim(0, batch_dim)

    return hook


def base_only(variants: range) -> bool:
    """Whether a pass carries variant 0 alone, which no hook may touch (the unmonitored computation)."""
    return len(variants) == 1 and variants.start == 0


@contextmanager
def forward_hooks(model: nn.Module, hooks: dict[str, Callable]):
    """Attach ``hooks`` (module name -> forward hook) for the block, acting in this thread only; then remove them.

    Hooks are removed even when the block raises.  Another thread's concurrent
    forward pass through the same modules (the asynchronous monitor's next
    unperturbed pass) is not touched.
    """
    modules = dict(model.named_modules())
    handles = []
    try:
        for name, hook in hooks.items():
            handles.append(modules[name].register_forward_hook(in_thread(hook)))
        yield
    finally:
        for handle in handles:
            handle.remove()
