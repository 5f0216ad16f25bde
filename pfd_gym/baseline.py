"""Baseline-relative scores (docs/method.md, item 12): u_t against what successes score at the same point.

A raw score u_t varies with the task and with the phase of the task as much as
with a shift, so one constant threshold over ``max_t U_t`` picks the phase
peaks of in-distribution successes as readily as anything in a failure.  An
:class:`InferenceBaseline` is fitted on the raw u_t traces of the reference
set (successful in-distribution rollouts, never the calibration set: the
split-conformal threshold keeps its guarantee) and turns a raw u_t into a
score relative to the reference's u at the same point of the task:

- ``by="index"``: the reference rollouts of the same task at the same inference
  index t (pooled over tasks for a task the reference does not hold, or for
  every task with ``per_task=False``); past the last index that at least
  ``min_rollouts`` reference rollouts reach, the last such index;
- ``by="embedding"``: the ``n_neighbors`` reference inferences of the same task
  nearest in the policy's own embedding e_t (standardised), robust to a shift
  that slows the robot down.

The comparison, on log scale (u is positive and skewed): with ``c`` the median
of ``log u`` of those reference inferences and ``s`` the task's robust spread
of ``log u - c`` over the reference (1.4826 x MAD),

- ``form="ratio"``: ``u / exp(c)``;
- ``form="log_ratio"``: ``log u - c``;
- ``form="z"``: ``(log u - c) / s``.

u and the baseline are floored at ``floor_`` (1e-3 of the reference's median
positive u) so that a score of exactly 0 (ACE) stays finite.  The result then
goes through the window, threshold and metrics of every other score
(`pfd_gym.evaluation`); ``aggregate="running_mean"`` averages it over the
episode, ``aggregate="cusum"`` sums it (restarting from zero when the sum falls below).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from sklearn.base import BaseEstimator
from sklearn.neighbors import NearestNeighbors
from sklearn.preprocessing import StandardScaler
from sklearn.utils.validation import check_is_fitted

from .scoring import check_option

#: what the reference is matched on (``by``)
BASELINE_BY = ("index", "embedding")
#: how u_t is compared with the baseline (``form``)
BASELINE_FORMS = ("ratio", "log_ratio", "z")
#: 1.4826 x MAD estimates a normal standard deviation
_MAD_SCALE = 1.4826
#: the key of the pooled baseline, used for a task the reference set does not hold (and for no task)
POOLED = None


def _log(u, floor: float) -> np.ndarray:
    return np.log(np.maximum(np.asarray(u, dtype=float), floor))


def _spread(residuals: np.ndarray) -> float:
    """1.4826 x the median absolute deviation, or the standard deviation where that is 0; 1.0 if both are."""
    if not len(residuals):
        return 1.0
    mad = _MAD_SCALE * float(np.median(np.abs(residuals - np.median(residuals))))
    return mad if mad > 0 else (float(np.std(residuals)) or 1.0)


class InferenceBaseline(BaseEstimator):
    """The reference set's u_t at the same point of the task, and scores relative to it.

    ``fit(traces, tasks, embeddings)`` on the reference set's raw u_t traces
    (one array per rollout), their tasks (any hashable label; None for one
    task) and, for ``by="embedding"``, their e_t (one (T, D) array per
    rollout); then ``transform`` the traces of other rollouts, or ``score`` one
    inference at a time.

    Example: a task whose successes score 1, 4, 2 at inferences 1, 2, 3:
        >>> reference = [np.array([1.0, 4.0, 2.0])] * 3
        >>> baseline = InferenceBaseline(form="ratio").fit(reference, ["drawer"] * 3)
        >>> baseline.transform([np.array([2.0, 4.0, 2.0, 6.0])], ["drawer"])[0]  # past index 3: index 3's baseline
        array([2., 1., 1., 3.])
        >>> baseline.score(8.0, "drawer", index=1).round(6)  # 0-based: the second inference
        array([2.])
    """

    def __init__(self, by: str = "index", form: str = "log_ratio", per_task: bool = True, n_neighbors: int = 10,
                 min_rollouts: int = 3):
        self.by = by
        self.form = form
        self.per_task = per_task
        self.n_neighbors = n_neighbors
        self.min_rollouts = min_rollouts

    def _check_params(self) -> None:
        check_option("by", self.by, BASELINE_BY)
        check_option("form", self.form, BASELINE_FORMS)
        if self.n_neighbors < 1 or self.min_rollouts < 1:
            raise ValueError(f"n_neighbors and min_rollouts must be >= 1, got {self.n_neighbors}, {self.min_rollouts}")

    # ------------------------------------------------------------------ fit
    def fit(self, traces: Sequence, tasks: Sequence | None = None, embeddings: Sequence | None = None):
        """Learn the baseline from the reference set's raw u_t traces (and e_t for ``by="embedding"``)."""
        self._check_params()
        traces = [np.asarray(t, dtype=float).ravel() for t in traces]
        if not traces or not any(len(t) for t in traces):
            raise ValueError("the reference set holds no inference: a baseline needs successful reference rollouts")
        tasks = [None] * len(traces) if tasks is None else list(tasks)
        if len(tasks) != len(traces):
            raise ValueError(f"{len(traces)} reference traces but {len(tasks)} tasks")
        if self.by == "embedding":
            if embeddings is None or len(embeddings) != len(traces):
                raise ValueError("by='embedding' needs the reference rollouts' embeddings, one (T, D) array per trace")
            embeddings = [np.asarray(e, dtype=float).reshape(len(t), -1) for e, t in zip(embeddings, traces)]
        flat = np.concatenate(traces)
        if not np.isfinite(flat).all():
            raise ValueError("the reference scores are not all finite")
        positive = flat[flat > 0]
        self.floor_ = float(1e-3 * np.median(positive)) if len(positive) else 1e-12
        groups: dict = {POOLED: list(range(len(traces)))}
        if self.per_task:
            for i, task in enumerate(tasks):
                if task is not POOLED:
                    groups.setdefault(task, []).append(i)
        if self.by == "index":
            self.center_ = {key: self._index_center([traces[i] for i in idx]) for key, idx in groups.items()}
            residuals = {key: np.concatenate([_log(traces[i], self.floor_) - self._lookup(self.center_[key], len(traces[i]))
                                              for i in idx]) for key, idx in groups.items()}
        else:
            self.neighbors_ = {}
            residuals = {}
            for key, idx in groups.items():
                e = np.concatenate([embeddings[i] for i in idx])
                logu = np.concatenate([_log(traces[i], self.floor_) for i in idx])
                scaler = StandardScaler().fit(e)
                k = min(self.n_neighbors, len(logu))
                nn = NearestNeighbors(n_neighbors=k).fit(scaler.transform(e))
                self.neighbors_[key] = (scaler, nn, logu)
                # each reference inference against its neighbours without itself
                kk = min(k + 1, len(logu))
                _, near = nn.kneighbors(scaler.transform(e), n_neighbors=kk)
                loo = [row[row != j][: max(kk - 1, 1)] if kk > 1 else row for j, row in enumerate(near)]
                residuals[key] = logu - np.array([np.median(logu[r]) for r in loo])
        self.spread_ = {key: _spread(r) for key, r in residuals.items()}
        self.tasks_ = sorted((t for t in groups if t is not POOLED), key=str)
        return self

    def _index_center(self, traces: list[np.ndarray]) -> np.ndarray:
        """Median log u at each index that ``min(min_rollouts, len(traces))`` rollouts reach."""
        need = min(self.min_rollouts, len(traces))
        horizon = max(1, sorted((len(t) for t in traces), reverse=True)[need - 1])
        out = np.empty(horizon)
        for t in range(horizon):
            out[t] = np.median([_log(tr[t], self.floor_) for tr in traces if len(tr) > t])
        return out

    @staticmethod
    def _lookup(center: np.ndarray, length: int, start: int = 0) -> np.ndarray:
        index = np.minimum(np.arange(start, start + length), len(center) - 1)
        return center[index]

    def _key(self, task):
        return task if self.per_task and task in self.spread_ else POOLED

    # ------------------------------------------------------------------ score
    def _relative(self, logu: np.ndarray, center: np.ndarray, key) -> np.ndarray:
        diff = logu - center
        if self.form == "ratio":
            return np.exp(diff)
        if self.form == "z":
            return diff / self.spread_[key]
        return diff

    def _centers(self, key, start: int, length: int, embeddings) -> np.ndarray:
        if self.by == "index":
            return self._lookup(self.center_[key], length, start)
        if embeddings is None:
            raise ValueError("by='embedding' scores need each inference's embedding e_t")
        scaler, nn, logu = self.neighbors_[key]
        e = np.asarray(embeddings, dtype=float).reshape(length, -1)
        _, near = nn.kneighbors(scaler.transform(e))
        return np.median(logu[near], axis=1)

    def transform(self, traces: Sequence, tasks: Sequence | None = None,
                  embeddings: Sequence | None = None) -> list[np.ndarray]:
        """The relative score of every inference of each raw u_t trace (a list, as the traces)."""
        check_is_fitted(self, "spread_")
        tasks = [None] * len(traces) if tasks is None else list(tasks)
        if len(tasks) != len(traces):
            raise ValueError(f"{len(traces)} traces but {len(tasks)} tasks")
        if embeddings is not None and len(embeddings) != len(traces):
            raise ValueError(f"{len(traces)} traces but {len(embeddings)} embedding arrays")
        out = []
        for i, (trace, task) in enumerate(zip(traces, tasks)):
            trace = np.asarray(trace, dtype=float).ravel()
            key = self._key(task)
            e = None if embeddings is None else embeddings[i]
            center = self._centers(key, 0, len(trace), e) if len(trace) else np.zeros(0)
            out.append(self._relative(_log(trace, self.floor_), center, key))
        return out

    def score(self, u, task=None, index: int = 0, embedding=None) -> np.ndarray:
        """The relative score of one inference (or a batch of entries at the same ``index``), 0-based ``index``."""
        check_is_fitted(self, "spread_")
        u = np.atleast_1d(np.asarray(u, dtype=float))
        key = self._key(task)
        if self.by == "index":
            center = np.full(len(u), self._lookup(self.center_[key], 1, int(index))[0])
        else:
            center = self._centers(key, 0, len(u), embedding)
        return self._relative(_log(u, self.floor_), center, key)

    def describe(self) -> dict:
        """What a calibration record stores about this baseline: its parameters and the tasks it knows."""
        out = {k: v for k, v in self.get_params().items()}
        if hasattr(self, "spread_"):
            out["tasks"] = [str(t) for t in self.tasks_]
        return out


#: the names a baseline is given by in ``make_monitor(..., baseline=...)`` and ``--monitor.baseline``
BASELINE_NAMES = ("index", "index_pooled", "embedding")


def parse_baseline(spec) -> dict:
    """`InferenceBaseline` keywords from ``"BY[:FORM]"`` (``"index"``, ``"index_pooled:z"``, ``"embedding:ratio"``).

    ``index_pooled`` is ``by="index"`` with one baseline for every task; the
    form defaults to ``log_ratio``.  A dict of keywords passes through.

    Example:
        >>> parse_baseline("index_pooled:z")
        {'by': 'index', 'form': 'z', 'per_task': False}
    """
    if isinstance(spec, dict):
        return dict(spec)
    by, _, form = str(spec).partition(":")
    check_option("baseline", by, BASELINE_NAMES)
    form = check_option("baseline form", form or "log_ratio", BASELINE_FORMS)
    return {"by": "embedding" if by == "embedding" else "index", "form": form, "per_task": by != "index_pooled"}


__all__ = ["BASELINE_BY", "BASELINE_FORMS", "BASELINE_NAMES", "InferenceBaseline", "parse_baseline"]
