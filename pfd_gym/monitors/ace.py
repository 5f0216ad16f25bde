"""ACE (action conditional entropy, FIPER): entropy of sampled end-effector positions."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch import nn

from ..scoring import action_conditional_entropy
from .sampling import Sampling


def _unnormalize(x: torch.Tensor, stats: dict | None, dims) -> torch.Tensor:
    if stats is None:
        return x
    mean = torch.as_tensor(np.asarray(stats["mean"])[list(dims)], dtype=x.dtype, device=x.device)
    std = torch.as_tensor(np.asarray(stats["std"])[list(dims)], dtype=x.dtype, device=x.device)
    return x * std + mean


class AbsolutePositions:
    """Actions that are absolute Cartesian targets: position = action dims ``dims``."""

    def __init__(self, dims: Sequence[int] = (0, 1, 2), action_stats: dict | None = None):
        self.dims = tuple(dims)
        self.action_stats = action_stats

    def __call__(self, chunks: torch.Tensor, batch: dict) -> torch.Tensor:
        return _unnormalize(chunks[..., list(self.dims)], self.action_stats, self.dims)

    def describe(self) -> dict:
        return {"kind": "absolute", "dims": list(self.dims)}


class DeltaPositions:
    """Delta Cartesian actions: position = current position + scale * running sum of the deltas.

    The current position comes from the batch's state (``state_dims``);
    ``scale`` is the env's action scale (Meta-World moves the hand by
    action / 100 per step).  ``action_stats`` / ``state_stats`` (``mean``,
    ``std``) undo the policy's MEAN_STD normalisation.
    """

    def __init__(
        self,
        scale: float,
        dims: Sequence[int] = (0, 1, 2),
        state_key: str = "observation.state",
        state_dims: Sequence[int] = (0, 1, 2),
        action_stats: dict | None = None,
        state_stats: dict | None = None,
    ):
        self.scale = float(scale)
        self.dims = tuple(dims)
        self.state_key = state_key
        self.state_dims = tuple(state_dims)
        self.action_stats = action_stats
        self.state_stats = state_stats

    def __call__(self, chunks: torch.Tensor, batch: dict) -> torch.Tensor:
        state = batch[self.state_key]
        state = state[:, -1] if state.ndim == 3 else state
        start = _unnormalize(state[:, list(self.state_dims)], self.state_stats, self.state_dims)
        deltas = _unnormalize(chunks[..., list(self.dims)], self.action_stats, self.dims)
        return start[None, :, None, :] + self.scale * torch.cumsum(deltas, dim=2)

    def describe(self) -> dict:
        return {"kind": "delta", "scale": self.scale, "dims": list(self.dims), "state_dims": list(self.state_dims)}


class ACE(Sampling):
    """ACE over K sampled chunks turned into end-effector positions.

    ``positions`` is ``"absolute"``, ``"delta"`` (needs ``scale``) or a
    callable ``(chunks (K, B, H, d), batch) -> (K, B, H, 3)`` (e.g. forward
    kinematics for joint actions).  ``fit(reference)`` sets the cell size per
    axis to ``cell_fraction`` x the range of every reference-set prediction.

    Example:
        >>> ace = ACE(policy, num_samples=5, positions="delta", scale=0.01).fit(reference)  # doctest: +SKIP
        >>> chunk, u = ace.predict(batch)  # doctest: +SKIP
    """

    name = "ace"
    requires_reference = True

    def __init__(
        self,
        policy: nn.Module,
        num_samples: int = 5,
        positions: str | Callable = "absolute",
        seed: int = 0,
        mode: str = "batched",
        cell_fraction: float = 0.03,
        **position_kwargs,
    ):
        super().__init__(policy, num_samples=num_samples, seed=seed, mode=mode)
        if positions == "absolute":
            positions = AbsolutePositions(**position_kwargs)
        elif positions == "delta":
            if "scale" not in position_kwargs:
                raise ValueError("positions='delta' needs scale=<the env's action scale>, e.g. scale=0.01 for Meta-World")
            positions = DeltaPositions(**position_kwargs)
        elif not callable(positions):
            raise ValueError(f"positions must be 'absolute', 'delta' or a callable, got {positions!r}")
        self.positions = positions
        self.cell_fraction = float(cell_fraction)
        self.cell_size_: np.ndarray | None = None

    def _params(self):
        describe = getattr(self.positions, "describe", None)
        positions = describe() if describe else getattr(self.positions, "__name__", type(self.positions).__name__)
        return {**super()._params(), "positions": positions, "cell_fraction": self.cell_fraction,
                "cell_size": None if self.cell_size_ is None else [float(c) for c in self.cell_size_]}

    @torch.no_grad()
    def fit(self, reference) -> "ACE":
        """Cell size from the positions of every sampled prediction on the reference set."""
        lo, hi = None, None
        for batch, noise in reference.batches():
            self.reset(num_entries=1)
            chunks = self.sample_chunks(batch, noise)
            pts = self.positions(chunks, batch).reshape(-1, 3).double()
            lo = pts.min(0).values if lo is None else torch.minimum(lo, pts.min(0).values)
            hi = pts.max(0).values if hi is None else torch.maximum(hi, pts.max(0).values)
        if lo is None:
            raise ValueError("the reference set holds no inference")
        size = self.cell_fraction * (hi - lo).numpy()
        if not (size > 0).all():
            raise ValueError(f"reference predictions do not vary along every axis (range {hi - lo}); cannot size the grid")
        self.cell_size_ = size
        return self

    def score(self, chunks: torch.Tensor, batch: dict) -> torch.Tensor:
        if self.cell_size_ is None:
            raise RuntimeError("ACE is not fitted: call fit(reference) with successful reference rollouts first")
        ace = action_conditional_entropy(self.positions(chunks, batch), self.cell_size_)
        return torch.as_tensor(ace, dtype=torch.float32)
