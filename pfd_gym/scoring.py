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
