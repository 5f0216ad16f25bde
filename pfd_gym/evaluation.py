"""One path from raw scores to metrics, shared by every monitor (docs/method.md, items 6-10).

Every function here takes **raw** u_t traces (one array per rollout) and
applies the window (item 6) itself, with ``aggregate`` choosing how
(:data:`pfd_gym.scoring.AGGREGATES`; the paper's zero-padded mean by
default); the controls of :mod:`pfd_gym.controls` go through the same
functions.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy import stats

from .calibration import conformal_threshold
from .metrics import matched_alarm_rates, matched_auroc, summarize
from .scoring import sliding_window


def windowed(raw_traces: Sequence, window: int = 5, aggregate: str = "padded_mean") -> list[np.ndarray]:
    """U_t traces from raw u_t traces (:func:`pfd_gym.scoring.sliding_window`)."""
    return [sliding_window(np.asarray(u, dtype=float), window, aggregate) for u in raw_traces]


def max_scores(traces: Sequence) -> np.ndarray:
    """U_max per rollout."""
    return np.array([float(np.max(t)) if len(t) else np.nan for t in traces])


def calibrate_and_evaluate(
    calibration_raw: Sequence,
    evaluation_raw: Sequence,
    failed: Sequence[bool],
    alpha: float = 0.05,
    window: int = 5,
    groups: Sequence | None = None,
    aggregate: str = "padded_mean",
) -> dict:
    """Threshold from successful calibration rollouts, then every metric on the evaluation rollouts.

    The metrics are :func:`pfd_gym.metrics.summarize`'s; with ``groups`` (the
    task of each evaluation rollout) also the length-controlled metrics on the
    same windowed traces: ``matched_auroc`` (:func:`pfd_gym.metrics.matched_auroc`)
    and, at the same threshold, ``matched_tpr``, ``matched_balanced_accuracy``
    and ``matched_detection_time`` (:func:`pfd_gym.metrics.matched_alarm_rates`).
    ``window`` and ``aggregate`` make U_t for the threshold and every metric
    alike (:func:`windowed`).

    Example: u = 1 for 2 inferences on successes and for 8 on failures:
        >>> cal = [np.ones(n) for n in [2, 3, 2, 2] * 5]  # 20 successes of 2-3 inferences
        >>> ev = [np.ones(2), np.ones(8), np.ones(2), np.ones(8)]
        >>> out = calibrate_and_evaluate(cal, ev, [0, 1, 0, 1], groups=["a", "a", "b", "b"])
        >>> out["threshold"], out["auroc"], out["matched_auroc"]  # length alone, nothing in the first 2 steps
        (0.6, 1.0, 0.5)
        >>> out = calibrate_and_evaluate(cal, ev, [0, 1, 0, 1], groups=["a", "a", "b", "b"], aggregate="mean")
        >>> out["threshold"], out["auroc"], out["matched_auroc"]  # U_t = 1 from the first step on
        (1.0, 0.5, 0.5)
    """
    threshold = conformal_threshold(max_scores(windowed(calibration_raw, window, aggregate)), alpha)
    traces = windowed(evaluation_raw, window, aggregate)
    out = summarize(traces, failed, threshold)
    if groups is not None:
        out["matched_auroc"] = matched_auroc(traces, failed, groups, window=None)
        rates = matched_alarm_rates(traces, failed, groups, threshold, window=None)
        out.update({k: v for k, v in rates.items() if k.startswith("matched_")})
    return out


def heldout_false_alarm_rate(
    calibration_raw: Sequence,
    heldout_raw: Sequence,
    alpha: float = 0.05,
    window: int = 5,
    confidence: float = 0.95,
    aggregate: str = "padded_mean",
) -> dict:
    """The conformal false-alarm rate on held-out successes, with its binomial interval.

    The threshold is calibrated on ``calibration_raw`` (successful
    in-distribution rollouts, item 8); ``heldout_raw`` are other successful
    in-distribution rollouts, not used for the threshold.  A held-out rollout
    is a false alarm when its U_max exceeds the threshold (U_t from ``window``
    and ``aggregate``, as in :func:`calibrate_and_evaluate`).  Returns ``rate``
    (= flagged / rollouts), ``flagged``, ``num_rollouts``, the Clopper-Pearson
    interval ``low`` / ``high`` at ``confidence`` (``scipy.stats.binomtest``,
    ``method="exact"``), ``pvalue_above_alpha`` (one-sided exact binomial test
    of "the rate is above alpha"), ``threshold`` and ``alpha``.

    Split conformal promises a false-alarm rate of at most alpha on average
    over calibration sets, for rollouts exchangeable with the calibration
    set.  For one calibration set the rate is random (Beta(N + 1 - k, k) for
    continuous scores, k the conformal rank), so one held-out set may sit a
    little above alpha; the interval says whether it is above alpha beyond
    sampling error.

    Example: calibration U_max 0.05, 0.10, ..., 1.00 (N = 20, k = 20: delta = 1.0):
        >>> cal = [[5.0 * s] for s in np.linspace(0.05, 1.0, 20)]  # one inference: U = u / 5
        >>> held = [[0.5], [2.5], [5.5], [4.0]]  # one above the threshold
        >>> out = heldout_false_alarm_rate(cal, held)
        >>> out["threshold"], out["rate"], out["flagged"], round(out["low"], 4), round(out["high"], 4)
        (1.0, 0.25, 1, 0.0063, 0.8059)
    """
    if not len(heldout_raw):
        raise ValueError("no held-out rollouts: a false-alarm rate needs at least one")
    threshold = conformal_threshold(max_scores(windowed(calibration_raw, window, aggregate)), alpha)
    peaks = max_scores(windowed(heldout_raw, window, aggregate))
    if np.isnan(peaks).any():
        raise ValueError("a held-out rollout has no inferences")
    flagged, n = int((peaks > threshold).sum()), len(peaks)
    interval = stats.binomtest(flagged, n).proportion_ci(confidence_level=confidence, method="exact")
    return {
        "rate": flagged / n,
        "flagged": flagged,
        "num_rollouts": n,
        "low": float(interval.low),
        "high": float(interval.high),
        "pvalue_above_alpha": float(stats.binomtest(flagged, n, alpha, alternative="greater").pvalue),
        "threshold": threshold,
        "alpha": alpha,
    }
