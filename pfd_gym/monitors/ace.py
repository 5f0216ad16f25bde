"""ACE (action conditional entropy, FIPER): entropy of the K sampled chunks' binned points.

The discretisation follows the two implementations the method comes from,
read in their released code:

- FIPER (Römer et al., NeurIPS 2025; github.com/utiasDSL/fiper,
  ``evaluation/method_eval_classes/entropy_eval.py``, class ``ENTROPYEval``,
  with ``configs/eval/entropy.yaml``: ``cellsize_factor: 0.03``,
  ``single_cellsize: False``);
- UQ-VLA (Römer et al., 2026; github.com/learnsyslab/uq_vla), whose ACE the
  PFD paper uses: the same ``ENTROPYEval`` in
  ``failure_detection/evaluation/method_eval_classes/entropy_eval.py`` and
  ``failure_detection/configs/eval/entropy.yaml``, fed by
  ``active_learning/src/lerobot/fiper_data_generator/fiper_rollout_scorer.py``.

Both size the cell once, from the calibration (here: reference) set: per
axis, ``cellsize_factor`` x (max - min) of the position components of every
predicted action of every calibration rollout (all inferences, samples and
horizon steps pooled; an axis that does not vary takes the largest range).
At scoring time, per horizon step, the grid runs from that step's minimum
over the sampled points minus 1% of their spread; the entropy (bits) of the
cell counts is averaged over the horizon steps.  Neither integrates delta
actions: UQ-VLA bins ``action_pred = ode_states[-1][..., :env_action_dim]``
at ``action_mapping.position = [0, 1, 2]`` -- on LIBERO the predicted delta
end-effector commands themselves, in the policy's normalised action space
(which changes nothing: the rule is invariant to a per-axis affine map).

pfd-gym first turned delta actions into end-effector positions by a running
sum from the current hand position.  Those positions span the whole working
area over a reference set while the K samples of one inference end within a
few millimetres of each other, so one cell held all K of them and ACE was
mostly exactly 0 (docs/method.md, "Baselines").  ``integrate=True`` keeps
that reading for comparison.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch import nn

from ..scoring import ace_cell_size, action_conditional_entropy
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
    ``std``) undo the policy's MEAN_STD normalisation.  :meth:`commands`
    gives the delta commands themselves, which is what FIPER's and UQ-VLA's
    ACE bins.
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

    def commands(self, chunks: torch.Tensor) -> torch.Tensor:
        """The delta commands of dims ``dims``, unnormalised: (K, B, H, 3)."""
        return _unnormalize(chunks[..., list(self.dims)], self.action_stats, self.dims)

    def __call__(self, chunks: torch.Tensor, batch: dict) -> torch.Tensor:
        state = batch[self.state_key]
        state = state[:, -1] if state.ndim == 3 else state
        start = _unnormalize(state[:, list(self.state_dims)], self.state_stats, self.state_dims)
        return start[None, :, None, :] + self.scale * torch.cumsum(self.commands(chunks), dim=2)

    def describe(self) -> dict:
        return {"kind": "delta", "scale": self.scale, "dims": list(self.dims), "state_dims": list(self.state_dims)}


class ACE(Sampling):
    """ACE over K sampled chunks, binned as FIPER and UQ-VLA bin them.

    ``positions`` names the action space: ``"absolute"`` (Cartesian
    targets), ``"delta"`` (delta commands; needs ``scale``) or a callable
    ``(chunks (K, B, H, d), batch) -> (K, B, H, 3)`` (e.g. forward kinematics
    for joint actions).  The binned points are the absolute targets, the
    delta commands themselves (as UQ-VLA does; ``integrate=True``: the hand
    positions their running sum reaches, pfd-gym's first reading, nearly
    always 0 bits at K = 5) or the callable's output.

    ``fit(reference)`` sets ``cell_size_`` per axis: ``cell_fraction`` x the
    range of those points over every sampled prediction of the reference set
    (an axis without range takes the largest one), and ``reference_range_``,
    that range.  Neither exists before ``fit``; scoring before it raises
    scikit-learn's ``NotFittedError``.

    Example (``policy`` and ``batch`` as for :class:`~pfd_gym.PFD`;
    ``reference``: a :class:`~pfd_gym.monitors.ReferenceSet` of successful
    in-distribution rollouts):
        >>> ace = ACE(policy, num_samples=5, positions="delta", scale=0.01).fit(reference)
        >>> chunk, u = ace.predict(batch)
        >>> 0 <= float(u[0]) <= 2.33  # bits; at most log2(5) when the 5 samples fall in 5 cells
        True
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
        integrate: bool = False,
        scale: float | None = None,
        dims: Sequence[int] = (0, 1, 2),
        state_key: str = "observation.state",
        state_dims: Sequence[int] = (0, 1, 2),
        action_stats: dict | None = None,
        state_stats: dict | None = None,
    ):
        super().__init__(policy, num_samples=num_samples, seed=seed, mode=mode)
        if positions == "absolute":
            self._positions = AbsolutePositions(dims, action_stats)
        elif positions == "delta":
            if scale is None:
                raise ValueError("positions='delta' needs scale=<the env's action scale>, e.g. scale=0.01 for Meta-World")
            self._positions = DeltaPositions(scale, dims, state_key, state_dims, action_stats, state_stats)
        elif callable(positions):
            self._positions = positions
        else:
            raise ValueError(f"positions must be 'absolute', 'delta' or a callable, got {positions!r}")
        if integrate and positions != "delta":
            raise ValueError("integrate=True applies to positions='delta' only (it bins the running sum of the deltas)")
        if not cell_fraction > 0:
            raise ValueError(f"cell_fraction must be > 0, got {cell_fraction}")
        self.positions = positions
        self.cell_fraction = float(cell_fraction)
        self.integrate = bool(integrate)
        self.scale = None if scale is None else float(scale)
        self.dims = tuple(dims)
        self.state_key = state_key
        self.state_dims = tuple(state_dims)
        self.action_stats = action_stats
        self.state_stats = state_stats

    def points(self, chunks: torch.Tensor, batch: dict) -> torch.Tensor:
        """The points ACE bins for K chunks (K, B, H, d): (K, B, H, 3)."""
        if isinstance(self._positions, DeltaPositions) and not self.integrate:
            return self._positions.commands(chunks)
        return self._positions(chunks, batch)

    @torch.no_grad()
    def fit(self, reference) -> "ACE":
        """Cell size from the points of every sampled prediction on the reference set.

        Each rollout is one episode, seeded as :func:`score_rollouts` seeds it,
        so the samples are those that scoring the reference set would draw.
        """
        parts = []
        for j, rollout in enumerate(reference.rollouts):
            self.reset(seed=rollout.seed if rollout.seed is not None else j, num_entries=1)
            for batch, noise in rollout.batches():  # recorded batches are prepared already
                pts = self.points(self.sample_chunks(batch, noise), batch)
                parts.append(pts.reshape(-1, pts.shape[-1]).double().cpu())
        if not parts:
            raise ValueError("the reference set holds no inference")
        pts = torch.cat(parts).numpy()
        self.reference_range_ = pts.max(axis=0) - pts.min(axis=0)
        self.cell_size_ = ace_cell_size(pts, self.cell_fraction)
        self._fitted_on_policy(reference)
        return self

    @torch.no_grad()
    def predict_prepared(self, batch: dict, noise: torch.Tensor | None = None):
        self.check_is_fitted()  # before drawing K chunks for nothing
        return super().predict_prepared(batch, noise)

    @torch.no_grad()
    def predict_split(self, batch: dict, noise: torch.Tensor | None = None):
        self.check_is_fitted()  # in the caller, not later in an asynchronous worker
        return super().predict_split(batch, noise)

    def score(self, chunks: torch.Tensor, batch: dict) -> torch.Tensor:
        self.check_is_fitted()
        ace = action_conditional_entropy(self.points(chunks, batch), self.cell_size_)
        return torch.as_tensor(ace, dtype=torch.float32)
