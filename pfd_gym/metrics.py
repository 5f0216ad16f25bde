"""Failure-detection metrics over evaluation rollouts (docs/method.md, item 9).

Failures are the positive class.  ``rollout_scores`` are U_max per rollout,
``score_traces`` the per-inference U_t of each rollout.
"""

from __future__ import annotations

import math

import numpy as np
from sklearn.metrics import roc_auc_score

# Detection times are only meaningful when the detector works at all.
MIN_RATE_FOR_DETECTION_TIME = 0.4


def _as_arrays(rollout_scores, failed):
    scores = np.asarray(rollout_scores, dtype=float).ravel()
    failed = np.asarray(failed, dtype=bool).ravel()
    if scores.shape != failed.shape:
        raise ValueError(f"{len(scores)} rollout scores but {len(failed)} failure labels")
    return scores, failed


def auroc(rollout_scores, failed) -> float:
    """AUROC of U_max for separating failures from successes; NaN if one class is missing."""
    scores, failed = _as_arrays(rollout_scores, failed)
    if failed.all() or not failed.any():
        return float("nan")
    return float(roc_auc_score(failed, scores))


def balanced_accuracy(rollout_scores, failed, threshold: float) -> tuple[float, float, float]:
    """(balanced accuracy, TPR, TNR) of flagging rollouts with U_max > threshold.

    TPR = flagged failures / failures, TNR = unflagged successes / successes;
    a rate without any rollout of its class is NaN, and so is the balance.
    """
    scores, failed = _as_arrays(rollout_scores, failed)
    flagged = scores > threshold
    tpr = float(flagged[failed].mean()) if failed.any() else float("nan")
    tnr = float((~flagged[~failed]).mean()) if (~failed).any() else float("nan")
    return (tpr + tnr) / 2, tpr, tnr


def first_alarm(trace, threshold: float) -> int | None:
    """1-based index of the first inference with U_t > threshold, or None."""
    hits = np.flatnonzero(np.asarray(trace, dtype=float) > threshold)
    return int(hits[0]) + 1 if len(hits) else None


def detection_time(score_traces, failed, threshold: float) -> float:
    """Mean of 100 * t_det / T over flagged failures (NaN when none is flagged)."""
    failed = np.asarray(failed, dtype=bool).ravel()
    if len(score_traces) != len(failed):
        raise ValueError(f"{len(score_traces)} score traces but {len(failed)} failure labels")
    times = []
    for trace, is_failure in zip(score_traces, failed):
        t_det = first_alarm(trace, threshold) if is_failure else None
        if t_det is not None:
            times.append(100.0 * t_det / len(trace))
    return float(np.mean(times)) if times else float("nan")


def detection_time_is_reportable(tpr: float, tnr: float) -> bool:
    """Whether a detection time enters averages (TPR and TNR both at least 0.4)."""
    return (
        not math.isnan(tpr)
        and not math.isnan(tnr)
        and tpr >= MIN_RATE_FOR_DETECTION_TIME
        and tnr >= MIN_RATE_FOR_DETECTION_TIME
    )


def format_detection_time(value: float, tpr: float, tnr: float, digits: int = 2) -> str:
    """A detection time as the tables show it: in parentheses when not reportable."""
    if math.isnan(value):
        return "-"
    text = f"{value:.{digits}f}"
    return text if detection_time_is_reportable(tpr, tnr) else f"({text})"


def summarize(score_traces, failed, threshold: float) -> dict[str, float | int]:
    """Every metric of section 2 item 9 for one set of evaluation rollouts."""
    failed = np.asarray(failed, dtype=bool).ravel()
    u_max = [float(np.max(t)) if len(t) else float("nan") for t in score_traces]
    bal, tpr, tnr = balanced_accuracy(u_max, failed, threshold)
    return {
        "auroc": auroc(u_max, failed),
        "balanced_accuracy": bal,
        "tpr": tpr,
        "tnr": tnr,
        "detection_time": detection_time(score_traces, failed, threshold),
        "threshold": float(threshold),
        "num_failures": int(failed.sum()),
        "num_successes": int((~failed).sum()),
    }
