"""Any monitor's score relative to the reference set's successes at the same point of the task.

`BaselineRelative` wraps a monitor: ``fit(reference)`` fits the wrapped
monitor where it needs a reference set, scores the reference rollouts with it
and fits a `pfd_gym.baseline.InferenceBaseline` on those raw scores; every
``predict`` then returns the wrapped monitor's executed chunk, unchanged, and
its u_t relative to that baseline at the same inference index of the episode
(or at the nearest reference inferences in the policy's embedding).  The
task of an inference is the batch's ``task`` string (lerobot's language
instruction); a task the reference set does not hold gets the baseline
pooled over every reference task.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

import numpy as np
import torch

from ..baseline import InferenceBaseline
from .base import Monitor
from .reference import score_rollouts


def _task(batch: dict, i: int):
    task = batch.get("task")
    if isinstance(task, list | tuple):
        return task[i] if len(task) > 1 else (task[0] if task else None)
    return task


def _rollout_task(rollout):
    if rollout.inferences:
        task = _task(rollout.inferences[0].batch, 0)
        if task is not None:
            return task
    return rollout.meta.get("task")


class BaselineRelative(Monitor):
    """``monitor``'s u_t relative to the reference set's u_t at the same point of the task.

    Parameters are `pfd_gym.baseline.InferenceBaseline`'s: ``by`` (``"index"``
    or ``"embedding"``), ``form`` (``"ratio"``, ``"log_ratio"``, ``"z"``),
    ``per_task``, ``n_neighbors``, ``min_rollouts``.  ``by="embedding"`` runs
    one more unperturbed pass per inference for e_t (under the same noise).
    The name, and so the wrapper's ``info`` prefix, stays the wrapped
    monitor's; its settings say which baseline the score is relative to, so
    that a calibration record made without it (or with another fit) is refused.

    Example (``policy``, ``batch`` and ``reference`` as for :class:`~pfd_gym.monitors.ACE`):
        >>> from pfd_gym.monitors import PFD
        >>> monitor = BaselineRelative(PFD(policy, sigma=0.2), form="ratio").fit(reference)
        >>> chunk, u = monitor.predict(batch)  # u_t / the reference's median u at inference 1
        >>> monitor.settings()["baseline"]["form"], bool(u[0] > 0)
        ('ratio', True)
    """

    requires_reference = True

    def __init__(self, monitor: Monitor, by: str = "index", form: str = "log_ratio", per_task: bool = True,
                 n_neighbors: int = 10, min_rollouts: int = 3):
        if not isinstance(monitor, Monitor) or isinstance(monitor, BaselineRelative):
            raise TypeError(f"BaselineRelative wraps a pfd-gym monitor (not itself), got {type(monitor).__name__}")
        super().__init__(monitor.policy)
        self.monitor = monitor
        self.by = by
        self.form = form
        self.per_task = per_task
        self.n_neighbors = n_neighbors
        self.min_rollouts = min_rollouts
        self._baseline_params()._check_params()
        self.name = monitor.name
        self.calibration_exempt = monitor.calibration_exempt
        self.defers_score = monitor.defers_score
        self._index: list[int] = []
        self._embedder = None

    def _baseline_params(self) -> InferenceBaseline:
        return InferenceBaseline(by=self.by, form=self.form, per_task=self.per_task, n_neighbors=self.n_neighbors,
                                 min_rollouts=self.min_rollouts)

    # ---- fit
    def embedder(self):
        if self._embedder is None:
            from .embedding import EmbeddingMonitor

            self._embedder = EmbeddingMonitor(self.policy)
        return self._embedder

    def _embed(self, batch: dict, noise):
        return self.embedder().embed(dict(batch), noise)[1].cpu().numpy()

    def fit(self, reference) -> "BaselineRelative":
        """Fit the wrapped monitor (if it needs a reference set), then the baseline on its reference scores."""
        if self.monitor.requires_reference:
            self.monitor.fit(reference)
        rollouts = list(reference.rollouts)
        traces = score_rollouts(self.monitor, rollouts)
        embeddings = None
        if self.by == "embedding":
            embeddings = []
            for rollout in rollouts:
                rows = [self._embed(b, z) for b, z in rollout.batches()]
                embeddings.append(np.concatenate(rows) if rows else np.zeros((0, 1)))
        self.baseline_ = self._baseline_params().fit(traces, [_rollout_task(r) for r in rollouts], embeddings)
        self._fitted_on_policy()
        return self

    # ---- episodes
    def reset(self, seed=None, *, entries=None, num_entries: int | None = None) -> None:
        self.monitor.reset(seed, entries=entries, num_entries=num_entries)
        super().reset(seed, entries=entries, num_entries=num_entries)

    def _resize_entries(self, num_entries: int) -> None:
        self._index = [0] * num_entries

    def _start_entry(self, index: int, episode: int) -> None:
        self._index[index] = 0

    # ---- scores
    def _relative(self, u: torch.Tensor, batch: dict, indices: list[int], embedding) -> torch.Tensor:
        raw = u.detach().double().cpu().numpy()
        out = np.empty(len(raw))
        for i in range(len(raw)):
            e = None if embedding is None else embedding[i : i + 1]
            out[i] = self.baseline_.score(raw[i], _task(batch, i), indices[i], e)[0]
        return torch.as_tensor(out, dtype=u.dtype)

    def _advance(self, B: int) -> list[int]:
        """The 0-based inference index of each row: one per entry, or B consecutive ones of a single episode.

        One entry and B rows are B consecutive inferences of that episode, as
        `score_rollouts` batches a recorded rollout.
        """
        if len(self._index) == B:
            indices = list(self._index)
            self._index = [j + 1 for j in self._index]
        else:
            indices = list(range(self._index[0], self._index[0] + B))
            self._index[0] += B
        return indices

    def _noise(self, batch: dict, noise):
        # drawn once here, as the unmonitored policy draws it, so that the embedding pass sees the same z0
        if noise is None and self.by == "embedding":
            from ..perturb.adapters import batch_size

            noise = self.adapter.sample_noise(batch_size(batch), next(self.policy.parameters()).device)
        return noise

    def _ready(self) -> None:
        self.check_is_fitted()
        if self._episodes is None or self.monitor._episodes is None:  # the wrapped monitor follows these episodes
            self.reset()

    @torch.no_grad()
    def predict_prepared(self, batch: dict, noise: torch.Tensor | None = None):
        chunk, score = self.predict_split(batch, noise)
        return chunk, score()

    @torch.no_grad()
    def predict_split(self, batch: dict, noise: torch.Tensor | None = None):
        self._ready()
        noise = self._noise(batch, noise)
        chunk, score = self.monitor.predict_split(batch, noise)
        indices = self._advance(chunk.shape[0])

        def relative() -> torch.Tensor:
            embedding = self._embed(batch, noise) if self.by == "embedding" else None
            return self._relative(score(), batch, indices, embedding)

        return chunk, relative

    def scoring_modules(self) -> list:
        return self.monitor.scoring_modules()

    def fitted_state(self) -> dict[str, Any]:
        """The baseline, and the wrapped monitor's own fitted state where it has one."""
        state = super().fitted_state()
        if self.monitor.requires_reference:
            state["monitor_state_"] = self.monitor.fitted_state()
        return state

    def load_fitted_state(self, state: dict[str, Any]) -> "BaselineRelative":
        state = dict(state)
        inner = state.pop("monitor_state_", None)
        if inner is not None:
            self.monitor.load_fitted_state(inner)
        return super().load_fitted_state(state)

    # ---- settings
    def baseline_fingerprint(self) -> str:
        """A short hash of the fitted baseline: a threshold belongs to one reference set's baseline."""
        self.check_is_fitted()

        def plain(value):
            if isinstance(value, dict):
                return {str(k): plain(v) for k, v in value.items()}
            if isinstance(value, tuple | list):
                return [plain(v) for v in value]
            if isinstance(value, np.ndarray | np.generic | float | int | str | type(None)):
                return np.asarray(value).tolist()
            return type(value).__name__  # a fitted scaler / neighbour index: the log-u it indexes is hashed beside it

        state = {k: plain(v) for k, v in vars(self.baseline_).items() if k.endswith("_")}
        return hashlib.blake2b(json.dumps(state, sort_keys=True).encode(), digest_size=8).hexdigest()

    def settings(self) -> dict[str, Any]:
        baseline = self._baseline_params().describe()
        if hasattr(self, "baseline_"):
            baseline["fitted"] = self.baseline_fingerprint()
        return {**self.monitor.settings(), "baseline": baseline}

    def get_params(self, deep: bool = False) -> dict[str, Any]:
        return {"monitor": self.monitor, "by": self.by, "form": self.form, "per_task": self.per_task,
                "n_neighbors": self.n_neighbors, "min_rollouts": self.min_rollouts}

    def __repr__(self, N_CHAR_MAX: int = 700) -> str:
        return (f"BaselineRelative({self.monitor!r}, by={self.by!r}, form={self.form!r}, per_task={self.per_task!r})")


__all__ = ["BaselineRelative"]
