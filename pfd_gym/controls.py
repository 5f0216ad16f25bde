"""The `length` and `null` controls (docs/method.md, item 10), through the methods' own path.

A control is a raw-score trace per rollout, built from the rollouts' lengths
only, that goes through exactly the window, conformal threshold and metrics
of :func:`pfd_gym.evaluation.calibrate_and_evaluate`.  A method carries
information beyond episode length only where it beats both rows.

- ``length``: u_t = t (:func:`length_control`), a score that knows the clock
  and nothing else.
- ``null``: u_t i.i.d. Uniform(0, 1) (:func:`null_control`), a score that
  knows nothing; its rows are averaged over draws.

:func:`evaluate_with_controls` evaluates a method and both controls on the
same calibration and evaluation rollouts.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .evaluation import calibrate_and_evaluate

#: the keys of a metrics row that the null row averages over draws (the rest are the same in every draw)
NULL_AVERAGED = ("auroc", "matched_auroc", "balanced_accuracy", "tpr", "tnr", "detection_time", "threshold",
                 "matched_tpr", "matched_balanced_accuracy", "matched_detection_time")


def length_control(traces: Sequence) -> list[np.ndarray]:
    """The `length` control's raw traces: u_t = t, the 1-based inference index.

    Only the number of inferences of each trace in ``traces`` is used.  After
    the window, U_t = (sum of the indices in [max(1, t - T_w + 1), t]) / T_w
    depends on t only and strictly increases with it, so U_max = U_T is a
    strictly increasing function of the rollout's number of inferences T:
    the `length` row's AUROC is the AUROC of the episode lengths, ties
    included, for every window and aggregation (U_t grows with t under each
    of :data:`pfd_gym.scoring.AGGREGATES`).  Being causal (U_t knows only that t
    inferences have passed), two rollouts have the same U_t at every t they
    share: the matched AUROC of a pair is 1/2 when the failure lasts at least
    L_s inferences and 0 when it is shorter.  An alarm U_t > delta means "this
    rollout has lasted longer than the calibration quantile of lengths".

    Example:
        >>> from pfd_gym.evaluation import max_scores, windowed
        >>> u = length_control([np.zeros(2), np.zeros(6)])
        >>> u[1]
        array([1., 2., 3., 4., 5., 6.])
        >>> max_scores(windowed(u, window=5))  # (1 + 2) / 5 and (2 + ... + 6) / 5
        array([0.6, 4. ])
    """
    return [np.arange(1, len(np.asarray(t).ravel()) + 1, dtype=float) for t in traces]


def null_control(traces: Sequence, draws: int, seed: int = 0) -> list[list[np.ndarray]]:
    """The `null` control's raw traces: ``draws`` draws of u_t i.i.d. Uniform(0, 1).

    Each draw is a list with one trace per trace of ``traces``, of the same
    length, drawn from ``numpy.random.default_rng(seed)`` (draw after draw,
    trace after trace), independent of everything else.  Pass calibration and
    evaluation rollouts in one call (as :func:`evaluate_with_controls` does)
    so that no two of them share random numbers.

    Example:
        >>> d = null_control([np.zeros(3), np.zeros(1)], draws=2, seed=0)
        >>> len(d), [len(t) for t in d[0]]
        (2, [3, 1])
        >>> bool(all(((0 <= t) & (t < 1)).all() for draw in d for t in draw))
        True
    """
    if draws < 1:
        raise ValueError(f"draws must be >= 1, got {draws}")
    lengths = [len(np.asarray(t).ravel()) for t in traces]
    rng = np.random.default_rng(seed)
    return [[rng.random(n) for n in lengths] for _ in range(draws)]


def evaluate_with_controls(
    calibration_raw: Sequence,
    evaluation_raw: Sequence,
    failed: Sequence[bool],
    groups: Sequence | None = None,
    alpha: float = 0.05,
    window: int = 5,
    draws: int = 200,
    seed: int = 0,
    aggregate: str = "padded_mean",
) -> dict:
    """A method's metrics beside the `length` and `null` controls' on the same rollouts.

    Every row is :func:`pfd_gym.evaluation.calibrate_and_evaluate` with the
    same ``alpha``, ``window``, ``aggregate`` and ``groups`` (AUROC, matched AUROC when
    ``groups`` is given, balanced accuracy, TPR, TNR, detection time, the
    threshold): the method on its raw traces, each control on its own traces
    for the same calibration and evaluation rollouts (the calibration
    rollouts' lengths set the controls' thresholds).  Returns

    - ``"method"``, ``"length"``: a metrics row each;
    - ``"null"``: ``"mean"``, ``"low"`` and ``"high"`` rows, the mean and the
      2.5 and 97.5 percentiles across ``draws`` draws of each metric of
      :data:`NULL_AVERAGED` (the 95% range of an uninformative score); a
      metric undefined in some draws (a detection time with nothing flagged)
      is summarised over the draws where it is defined; ``"draws"``.

    Example: failures last 8 inferences, successes 2; the method is the clock:
        >>> cal = [np.ones(n) for n in [2, 3, 2, 2] * 5]
        >>> ev = [np.ones(2), np.ones(8), np.ones(2), np.ones(8)]
        >>> out = evaluate_with_controls(cal, ev, [0, 1, 0, 1], ["a", "a", "b", "b"], draws=50)
        >>> out["length"]["auroc"], out["length"]["matched_auroc"]
        (1.0, 0.5)
        >>> null = out["null"]["mean"]  # an i.i.d. score: the clock gives it AUROC, not matched AUROC
        >>> round(null["auroc"], 3), round(null["matched_auroc"], 3)
        (0.995, 0.55)
    """
    n_cal = len(calibration_raw)

    def row(cal, ev):
        return calibrate_and_evaluate(cal, ev, failed, alpha=alpha, window=window, groups=groups, aggregate=aggregate)

    both = [*calibration_raw, *evaluation_raw]
    length = length_control(both)
    rows = [row(d[:n_cal], d[n_cal:]) for d in null_control(both, draws, seed)]
    keys = [k for k in NULL_AVERAGED if k in rows[0]]
    values = {k: np.array([r[k] for r in rows], dtype=float) for k in keys}

    def across(fn):
        return {k: float(fn(v[~np.isnan(v)])) if (~np.isnan(v)).any() else float("nan") for k, v in values.items()}

    counts = {k: rows[0][k] for k in ("num_failures", "num_successes")}
    return {
        "method": row(calibration_raw, evaluation_raw),
        "length": row(length[:n_cal], length[n_cal:]),
        "null": {
            "mean": {**across(np.mean), **counts},
            "low": across(lambda v: np.percentile(v, 2.5)),
            "high": across(lambda v: np.percentile(v, 97.5)),
            "draws": draws,
        },
    }
