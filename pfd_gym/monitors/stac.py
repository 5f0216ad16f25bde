"""STAC (Sentinel's temporal action consistency, Agia et al. 2024) for stochastic policies.

u_t is the squared MMD between the K sampled chunks of inference t and those of inference t-1 over
the steps both predict (`pfd_gym.scoring.temporal_mmd`): a policy that keeps changing its mind
about the same future actions is inconsistent, which Sentinel found to precede erratic failures.
The K samples are the Sampling monitor's (sample 0 is the executed chunk, unchanged; samples
1..K-1 use noise from a private per-episode generator), so STAC costs what Sampling costs: K - 1
extra chunk computations per inference (batched in one pass by default), plus an MMD over 2K
points. The first inference of an episode has nothing to compare with and scores 0.

As in Sentinel's evaluation, the comparison uses the position dims (``action_dims="position"``,
the end-effector deltas, not the gripper) and the median-heuristic bandwidth; both can be changed.
"""

from __future__ import annotations

import torch
from torch import nn

from ..scoring import POSITION_DIMS, check_position_dims, temporal_mmd
from .sampling import Sampling


class STAC(Sampling):
    """u_t = MMD^2 between inference t's and inference t-1's K samples of the overlapping steps.

    ``shift`` is the number of actions executed between two inferences (default: the policy's
    ``n_action_steps``); it must be below the chunk length so that the chunks overlap.
    ``gamma`` is the RBF kernel's parameter or ``"median"`` (Sentinel's heuristic);
    ``action_dims`` is ``"position"`` (``position_dims``) or ``"all"``.

    A batch whose monitor holds one episode (``reset(num_entries=1)``, as when a recorded
    rollout is replayed in batches) is one episode's consecutive inferences, row after row;
    with one episode per entry (a vector env) each row follows that entry's previous inference.

    Example (``policy`` and ``batch`` as for :class:`~pfd_gym.PFD`; this tiny policy executes its
    whole chunk, so ``shift`` says how many actions a controller would run between inferences):
        >>> stac = STAC(policy, num_samples=4, seed=0, shift=5)
        >>> stac.reset(seed=0)
        >>> float(stac.predict(batch)[1][0])  # the episode's first inference: nothing to compare with
        0.0
        >>> bool(stac.predict(batch)[1][0] > 0)
        True
    """

    name = "stac"

    def __init__(self, policy: nn.Module, num_samples: int = 5, seed: int = 0, mode: str = "batched",
                 shift: int | None = None, gamma: float | str = "median", action_dims: str = "position",
                 position_dims=POSITION_DIMS):
        super().__init__(policy, num_samples=num_samples, seed=seed, mode=mode)
        config = getattr(policy, "config", None)
        horizon = getattr(config, "chunk_size", None)
        steps = shift if shift is not None else getattr(config, "n_action_steps", None)
        if steps is None:
            raise ValueError(f"{type(policy).__name__} has no config.n_action_steps; pass shift=<actions executed "
                             f"between two inferences>")
        if horizon is not None and not 1 <= int(steps) < int(horizon):
            raise ValueError(
                f"STAC compares the steps two consecutive chunks both predict, which needs 1 <= shift < chunk_size; "
                f"got shift {steps} with chunk_size {horizon} (the policy executes its whole chunk before the next "
                f"inference: lower n_action_steps, or pass shift=)"
            )
        if isinstance(gamma, str) and gamma != "median":
            raise ValueError(f"gamma must be a positive number or 'median', got {gamma!r}")
        if not isinstance(gamma, str) and not float(gamma) > 0:
            raise ValueError(f"gamma must be a positive number or 'median', got {gamma!r}")
        if action_dims not in ("position", "all"):
            raise ValueError(f"action_dims must be 'position' or 'all', got {action_dims!r}")
        self.shift = int(steps)
        self.gamma = gamma
        self.action_dims = action_dims
        self.position_dims = check_position_dims(position_dims)
        self._previous: list[torch.Tensor | None] = []

    def _resize_entries(self, num_entries: int) -> None:
        super()._resize_entries(num_entries)
        self._previous = [None] * num_entries

    def _start_entry(self, index: int, episode: int) -> None:
        super()._start_entry(index, episode)
        self._previous[index] = None

    def score(self, chunks: torch.Tensor, batch: dict) -> torch.Tensor:
        """u_t (B,) of the K samples (K, B, H, d); updates each entry's previous samples."""
        K, B, H, d = chunks.shape
        dims = None if self.action_dims == "all" else self.position_dims
        samples = chunks.detach().to("cpu", torch.float64)
        u = torch.zeros(B, dtype=torch.float64)
        for b, entry in enumerate(self._row_entries(B)):
            previous = self._previous[entry]
            if previous is not None:
                u[b] = temporal_mmd(previous, samples[:, b], self.shift, self.gamma, dims)
            self._previous[entry] = samples[:, b]
        return u.to(torch.float32)
