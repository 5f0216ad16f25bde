"""Raw and windowed uncertainty scores (DESIGN.md section 2, items 5-7).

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


def action_conditional_entropy(points: ArrayLike, cell_size) -> np.ndarray:
    """ACE (FIPER): mean over horizon steps of the base-2 entropy of K points on a grid.

    ``points`` is (K, B, H, 3): the K sampled chunks as end-effector
    positions.  For each entry and horizon step the grid starts at that step's
    minimum (and reaches past its maximum), with cells of ``cell_size`` per
    axis; the K points are binned and the Shannon entropy of the counts is
    taken.  Returns (B,) in bits: 0 when all points share a cell, log2(m) when
    they fall evenly into m cells.
    """
    pts = points.detach().cpu().double().numpy() if isinstance(points, torch.Tensor) else np.asarray(points, float)
    if pts.ndim != 4:
        raise ValueError(f"points must have shape (K, B, H, axes), got {pts.shape}")
    cell = np.asarray(cell_size, dtype=float)
    if cell.shape != (pts.shape[-1],) or not (cell > 0).all():
        raise ValueError(f"cell_size must be {pts.shape[-1]} positive numbers, got {cell_size}")
    K, B, H, _ = pts.shape
    out = np.zeros(B)
    for b in range(B):
        total = 0.0
        for h in range(H):
            p = pts[:, b, h]
            cells = np.floor((p - p.min(axis=0)) / cell).astype(np.int64)
            _, counts = np.unique(cells, axis=0, return_counts=True)
            prob = counts / K
            total += float(-(prob * np.log2(prob)).sum())
        out[b] = total / H
    return out
