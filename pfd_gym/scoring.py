"""Raw and windowed uncertainty scores (docs/method.md, items 5-7).

Every function takes numpy arrays or torch tensors and returns the same kind.
"""

from __future__ import annotations

import numpy as np
import torch

ArrayLike = np.ndarray | torch.Tensor


def chunk_variance(chunks: ArrayLike) -> ArrayLike:
    """Raw score u_t of K action chunks.

    ``chunks`` has shape (K, B, H, d): K variants (or samples), B batch
    entries, horizon H, action dimension d.  Returns u of shape (B,): the
    population variance over K (divide by K), averaged over H and d.

    Example: two variants that disagree by 2 on one of two action dims:
        >>> import numpy as np
        >>> chunks = np.zeros((2, 1, 1, 2)); chunks[1, 0, 0, 0] = 2.0
        >>> chunk_variance(chunks)  # Var_k = 1 on that dim, 0 on the other
        array([0.5])
    """
    if chunks.ndim != 4:
        raise ValueError(
            f"chunk_variance expects chunks of shape (K, B, H, d), got shape {tuple(chunks.shape)}"
        )
    if isinstance(chunks, torch.Tensor):
        return chunks.var(dim=0, correction=0).mean(dim=(-2, -1))
    return np.asarray(chunks).var(axis=0, ddof=0).mean(axis=(-2, -1))


def sliding_window(u: ArrayLike, window: int = 5) -> ArrayLike:
    """Windowed score U_t = (1/T_w) * sum of u over the last T_w inferences.

    The start is zero-padded: U_t divides by ``window`` even when fewer than
    ``window`` raw scores exist yet.

    Example:
        >>> sliding_window(np.array([1.0, 1.0, 1.0, 4.0]), window=2)
        array([0.5, 1. , 1. , 2.5])
    """
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    if u.ndim != 1:
        raise ValueError(f"sliding_window expects a 1-D sequence of raw scores, got shape {tuple(u.shape)}")
    if isinstance(u, torch.Tensor):
        c = torch.cumsum(u, dim=0)
        lagged = torch.cat([torch.zeros(window, dtype=c.dtype, device=c.device), c])[: len(c)]
        return (c - lagged) / window
    u = np.asarray(u, dtype=float)
    c = np.cumsum(u)
    lagged = np.concatenate([np.zeros(window), c])[: len(c)]
    return (c - lagged) / window


class RunningWindow:
    """Online form of :func:`sliding_window` for one stream of raw scores.

    ``push(u_t)`` returns U_t; ``trace`` holds every U_t since the last
    ``reset()``.  It agrees with ``sliding_window`` on the whole sequence.
    """

    def __init__(self, window: int = 5):
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self.window = window
        self.reset()

    def reset(self) -> None:
        self.raw: list[float] = []
        self.trace: list[float] = []

    def push(self, u: float) -> float:
        self.raw.append(float(u))
        value = sum(self.raw[-self.window :]) / self.window
        self.trace.append(value)
        return value

    @property
    def max(self) -> float:
        """U_max of the stream so far (NaN before the first push)."""
        return max(self.trace) if self.trace else float("nan")


#: ACE's grid for one horizon step starts this fraction of the K points' spread below their
#: minimum (FIPER's ``_entropy_endpoints``, repeated in UQ-VLA: a 1% buffer on either side)
ACE_GRID_BUFFER = 0.01


def ace_cell_size(points: ArrayLike, cell_fraction: float = 0.03) -> np.ndarray:
    """ACE's cell size per axis from every reference-set prediction (FIPER, UQ-VLA).

    ``points`` (..., axes) are the binned points of every prediction of the
    reference set (all rollouts, inferences, samples and horizon steps); the
    cell along an axis is ``cell_fraction`` x their range (max - min) on it.
    An axis on which they do not vary takes the largest range of the others,
    as FIPER does.  Raises ``ValueError`` when no axis varies.
    """
    pts = points.detach().cpu().double().numpy() if isinstance(points, torch.Tensor) else np.asarray(points, float)
    if pts.ndim < 1 or pts.shape[-1] < 1 or pts.size == 0:
        raise ValueError(f"points must have shape (..., axes) with at least one point, got {pts.shape}")
    if not cell_fraction > 0:
        raise ValueError(f"cell_fraction must be > 0, got {cell_fraction}")
    flat = pts.reshape(-1, pts.shape[-1])
    ranges = flat.max(axis=0) - flat.min(axis=0)
    if not np.isfinite(ranges).all():
        raise ValueError(f"the reference points are not all finite (ranges {ranges})")
    if not (ranges > 0).any():
        raise ValueError("the reference predictions do not vary along any axis; cannot size ACE's grid")
    ranges = np.where(ranges > 0, ranges, ranges.max())
    return float(cell_fraction) * ranges


def action_conditional_entropy(points: ArrayLike, cell_size) -> np.ndarray:
    """ACE (FIPER): mean over horizon steps of the base-2 entropy of K points on a grid.

    ``points`` is (K, B, H, axes): the K sampled chunks' binned points.  For
    each entry and horizon step the grid along each axis starts 1% of that
    step's spread (max - min over the K points) below the step's minimum
    (FIPER's buffer) and has cells of ``cell_size``; the K points are binned
    and the Shannon entropy of the counts is taken.  Returns (B,) in bits: 0
    when all points share a cell, log2(m) when they fall evenly into m cells.
    """
    pts = points.detach().cpu().double().numpy() if isinstance(points, torch.Tensor) else np.asarray(points, float)
    if pts.ndim != 4:
        raise ValueError(f"points must have shape (K, B, H, axes), got {pts.shape}")
    cell = np.asarray(cell_size, dtype=float)
    if cell.shape != (pts.shape[-1],) or not (cell > 0).all():
        raise ValueError(f"cell_size must be {pts.shape[-1]} positive numbers, got {cell_size}")
    K, B, H, _ = pts.shape
    lo, hi = pts.min(axis=0), pts.max(axis=0)  # (B, H, axes)
    start = lo - ACE_GRID_BUFFER * (hi - lo)
    cells = np.floor((pts - start) / cell).astype(np.int64)  # (K, B, H, axes)
    out = np.zeros(B)
    for b in range(B):
        total = 0.0
        for h in range(H):
            _, counts = np.unique(cells[:, b, h], axis=0, return_counts=True)
            prob = counts / K
            total += float(-(prob * np.log2(prob)).sum())
        out[b] = total / H
    return out
