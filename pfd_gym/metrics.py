"""Failure-detection metrics over evaluation rollouts (docs/method.md, items 9-10).

Failures are the positive class.  ``rollout_scores`` are U_max per rollout,
``score_traces`` the per-inference U_t of each rollout; :func:`matched_auroc`
and :func:`matched_alarm_rates` (the length-controlled metrics) take raw u_t
traces, a window and its aggregation, as :mod:`pfd_gym.evaluation` does.
:func:`bootstrap_ci` and :func:`paired_bootstrap_pvalue` resample rollouts
for intervals and paired comparisons of any of these metrics.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
from scipy import stats
from sklearn.metrics import roc_auc_score

from .scoring import nanmax, sliding_window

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


def _missing(value: float | None) -> bool:
    # None is how a results.json read back from disk spells NaN (strict JSON has no NaN).
    return value is None or math.isnan(value)


def detection_time_is_reportable(tpr: float | None, tnr: float | None) -> bool:
    """Whether a detection time enters averages (TPR and TNR both at least 0.4; None counts as NaN)."""
    return (
        not _missing(tpr)
        and not _missing(tnr)
        and tpr >= MIN_RATE_FOR_DETECTION_TIME
        and tnr >= MIN_RATE_FOR_DETECTION_TIME
    )


def format_detection_time(value: float | None, tpr: float | None, tnr: float | None, digits: int = 2) -> str:
    """A detection time as the tables show it: in parentheses when not reportable, ``-`` when missing."""
    if _missing(value):
        return "-"
    text = f"{value:.{digits}f}"
    return text if detection_time_is_reportable(tpr, tnr) else f"({text})"


def summarize(score_traces, failed, threshold: float) -> dict[str, float | int]:
    """Every metric of section 2 item 9 for one set of evaluation rollouts."""
    failed = np.asarray(failed, dtype=bool).ravel()
    u_max = [nanmax(t) for t in score_traces]  # over the scored inferences (an unscored one is NaN)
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


# ---------------------------------------------------------------- length-controlled AUROC (item 10)


def matched_auroc(traces, failed, groups, window: int | None = 5, aggregate: str = "padded_mean",
                  weights=None) -> float:
    """Length-matched AUROC (docs/method.md, item 10): failures are the positive class.

    ``traces`` are the **raw** u_t traces of the evaluation rollouts, as
    :func:`pfd_gym.evaluation.calibrate_and_evaluate` takes them; they are
    windowed here with :func:`pfd_gym.scoring.sliding_window` (``window``
    T_w, ``aggregate`` as there: the paper's zero-padded mean by default).
    Pass ``window=None`` for traces that are already windowed U_t (from
    :func:`pfd_gym.evaluation.windowed`).  ``groups`` (one
    label per rollout, e.g. the task) restricts the pairs to one group.

    Over every (failure f, success s) pair of the same group, with L_s the
    success's number of inferences, the pair scores 1 when
    ``max_{t <= L_s} U^f_t > max_{t <= L_s} U^s_t``, 1/2 when they are equal
    and 0 otherwise; a failure shorter than L_s enters with all of its
    inferences.  The result is the mean over all pairs (every pair weighs the
    same, so a group weighs by its number of pairs); NaN when no group has
    both a failure and a success.  The pairs are compared by broadcasting the
    failures' running maxima against the successes' maxima: one comparison
    per pair, with no ranking that sklearn's AUROC would provide (each pair
    sees its own prefix of the failure).

    For a score independent of the outcome the expectation is 1/2 over the
    pairs in which the failure lasts at least L_s inferences (both sides are
    then the maximum of L_s exchangeable windowed scores); a failure shorter
    than its success has fewer inferences to peak on, so such pairs pull an
    uninformative score below 1/2.  In pfd-bench every failure runs to the
    time limit, so there are no such pairs.

    ``weights`` (one per rollout, >= 0) weigh the pair (f, s) by w_f * w_s:
    the mean over a population in which a rollout of weight w is w times as
    common as one of weight 1 (e.g. the deployment mix at another share of
    shifted rollouts, `pfd_gym.bench.relative.share_weights`).

    Example: two failures and two successes of one task, given as U_t traces:
        >>> f1, f2 = [0.1, 0.3, 0.2, 0.9], [0.3, 0.4]
        >>> s1, s2 = [0.2, 0.4, 0.1], [0.4, 0.2, 0.6, 0.1, 0.1]
        >>> # (f1,s1): 0.3 < 0.4 -> 0; (f1,s2): 0.9 > 0.6 -> 1; (f2,s1): 0.4 = 0.4 -> 1/2; (f2,s2): 0
        >>> matched_auroc([f1, f2, s1, s2], [1, 1, 0, 0], ["a"] * 4, window=None)
        0.375
        >>> auroc([0.9, 0.4, 0.4, 0.6], [1, 1, 0, 0])  # the ordinary AUROC of the same U_max
        0.625
        >>> # s2 three times as common as s1: (1 * 0 + 3 * 1 + 1 * 1/2 + 3 * 0) / (1 + 3 + 1 + 3)
        >>> matched_auroc([f1, f2, s1, s2], [1, 1, 0, 0], ["a"] * 4, window=None, weights=[1, 1, 1, 3])
        0.4375
    """
    running, lengths, failed, groups = _running_maxima(traces, failed, groups, window, aggregate)
    if not len(lengths):
        return float("nan")
    w = np.ones(len(lengths)) if weights is None else np.asarray(weights, dtype=float).ravel()
    if len(w) != len(lengths) or (w < 0).any():
        raise ValueError(f"weights must be {len(lengths)} non-negative numbers, one per rollout")
    peak = running[np.arange(len(lengths)), lengths - 1]
    total, pairs = 0.0, 0.0
    for fails, succs in _pairs(failed, groups):
        fail_max = running[fails[:, None], lengths[succs][None, :] - 1]  # (failures, successes): max_{t <= L_s} U^f
        succ_max = peak[succs][None, :]
        pair_w = w[fails][:, None] * w[succs][None, :]
        total += float((pair_w * ((fail_max > succ_max) + 0.5 * (fail_max == succ_max))).sum())
        pairs += float(pair_w.sum())
    return total / pairs if pairs else float("nan")


def _running_maxima(traces, failed, groups, window, aggregate="padded_mean"):
    """(running maxima padded with their last value, lengths, failed, groups) of U_t traces."""
    failed = np.asarray(failed, dtype=bool).ravel()
    groups = np.asarray(groups).ravel()
    if not len(traces) == len(failed) == len(groups):
        raise ValueError(f"{len(traces)} traces, {len(failed)} failure labels and {len(groups)} groups")
    scores = [np.asarray(t, dtype=float).ravel() for t in traces]
    if window is not None:
        scores = [sliding_window(u, window, aggregate) for u in scores]
    lengths = np.array([len(u) for u in scores], dtype=int)
    if len(lengths) and lengths.min() == 0:
        raise ValueError(f"rollout {int(np.argmin(lengths))} has no inferences: it has no windowed maximum to compare")
    if not len(lengths):
        return np.zeros((0, 0)), lengths, failed, groups
    flat = np.concatenate(scores)
    if np.isnan(flat).any():
        raise ValueError(f"rollout {int(np.flatnonzero([np.isnan(u).any() for u in scores])[0])}'s scores contain NaN")
    running = np.full((len(scores), int(lengths.max())), -np.inf)
    running[np.arange(running.shape[1]) < lengths[:, None]] = flat
    np.maximum.accumulate(running, axis=1, out=running)
    return running, lengths, failed, groups


def _pairs(failed, groups):
    """(failure indices, success indices) of every group that has both."""
    for group in np.unique(groups):
        fails = np.flatnonzero((groups == group) & failed)
        succs = np.flatnonzero((groups == group) & ~failed)
        if len(fails) and len(succs):
            yield fails, succs


def matched_alarm_rates(traces, failed, groups, threshold: float, window: int | None = 5,
                        aggregate: str = "padded_mean") -> dict[str, float]:
    """Alarm metrics at a threshold, length-controlled as :func:`matched_auroc` is (same ``window``, ``aggregate``).

    Over the same (failure f, success s) pairs of one group, the failure
    counts as detected in the pair when it raised an alarm (U_t > threshold)
    within its first L_s inferences, L_s the success's length: by the time the
    successful episode was over.  ``matched_tpr`` is the mean over pairs;
    ``tnr`` the share of successes with no alarm at all (a success is always
    seen whole); ``matched_balanced_accuracy`` their mean, 1/2 in expectation
    for a score that carries no information about the outcome (when every
    failure lasts at least as long as the successes it is paired with);
    ``matched_detection_time`` the mean of 100 * t_det / L_s over detected
    pairs.  NaN where a rate has nothing to count.

    Example (the traces of :func:`matched_auroc`'s example, threshold 0.35):
        >>> f1, f2 = [0.1, 0.3, 0.2, 0.9], [0.3, 0.4]
        >>> s1, s2 = [0.2, 0.4, 0.1], [0.4, 0.2, 0.6, 0.1, 0.1]
        >>> # f1 alarms at t = 4: within L = 5 (s2), not L = 3 (s1); f2 alarms at t = 2: within both
        >>> out = matched_alarm_rates([f1, f2, s1, s2], [1, 1, 0, 0], ["a"] * 4, 0.35, window=None)
        >>> out["matched_tpr"], out["tnr"], out["matched_balanced_accuracy"]  # 3 of 4 pairs; both successes alarm
        (0.75, 0.0, 0.375)
        >>> round(out["matched_detection_time"], 2)  # (100 * 4/5 + 100 * 2/3 + 100 * 2/5) / 3
        62.22
    """
    running, lengths, failed, groups = _running_maxima(traces, failed, groups, window, aggregate)
    succ = ~failed
    tnr = float((running[succ, lengths[succ] - 1] <= threshold).mean()) if succ.any() else float("nan")
    hits, pairs, times = 0, 0, []
    for fails, succs in _pairs(failed, groups):
        detected = running[fails[:, None], lengths[succs][None, :] - 1] > threshold  # (failures, successes)
        hits += int(detected.sum())
        pairs += detected.size
        first = np.argmax(running[fails] > threshold, axis=1) + 1  # 1-based first alarm (0 hits: masked below)
        t = 100.0 * first[:, None] / lengths[succs][None, :]
        times.extend(t[detected].tolist())
    tpr = hits / pairs if pairs else float("nan")
    return {
        "matched_tpr": tpr,
        "tnr": tnr,
        "matched_balanced_accuracy": (tpr + tnr) / 2,
        "matched_detection_time": float(np.mean(times)) if times else float("nan"),
    }


# ---------------------------------------------------------------- bootstrap intervals and paired tests


def _take(data, index):
    if isinstance(data, np.ndarray):
        return data[index]
    return [data[i] for i in index]


def _strata(failed, groups) -> list[np.ndarray]:
    """Indices of each stratum: the class, or the (group, class) cell when groups are given."""
    key = failed.astype(int)
    if groups is not None:
        _, codes = np.unique(groups, return_inverse=True)
        key = 2 * codes.ravel() + key
    return [np.flatnonzero(key == k) for k in np.unique(key)]


def _stratified_bootstrap(statistic, failed, groups, n_boot: int, seed: int) -> np.ndarray:
    """scipy's bootstrap of ``statistic(index)`` over the strata, resampled independently.

    Each stratum is one of ``scipy.stats.bootstrap``'s samples (resampled with
    replacement at its own size, independently of the others); a stratum of
    one rollout is always itself.  Returns the bootstrap distribution, last
    axis the resamples.
    """
    strata = _strata(failed, groups)
    movable = [s for s in strata if len(s) >= 2]
    fixed = np.concatenate([s for s in strata if len(s) < 2] + [np.empty(0, dtype=int)])

    def vectorized(*samples, axis=-1):
        samples = [np.atleast_2d(s) for s in samples]
        out = [statistic(np.concatenate([fixed, *(s[b] for s in samples)]).astype(int))
               for b in range(samples[0].shape[0])]
        return np.moveaxis(np.asarray(out, dtype=float), 0, -1)

    if not movable:  # nothing to resample: every resample is the data itself
        value = np.asarray(statistic(fixed.astype(int)), dtype=float)
        return np.repeat(value[..., None], n_boot, axis=-1)
    with warnings.catch_warnings():  # scipy's message on NaN speaks of BCa; the NaN interval says it
        warnings.simplefilter("ignore", stats.DegenerateDataWarning)
        result = stats.bootstrap(tuple(movable), vectorized, n_resamples=n_boot, vectorized=True,
                                 method="percentile", rng=np.random.default_rng(seed))
    return result.bootstrap_distribution


def _call(metric_fn, data, failed, groups, index):
    if groups is None:
        return metric_fn(_take(data, index), failed[index])
    return metric_fn(_take(data, index), failed[index], groups[index])


def _labels(data, failed, groups):
    failed = np.asarray(failed, dtype=bool).ravel()
    if len(data) != len(failed):
        raise ValueError(f"{len(data)} rollouts but {len(failed)} failure labels")
    if groups is not None:
        groups = np.asarray(groups).ravel()
        if len(groups) != len(failed):
            raise ValueError(f"{len(failed)} rollouts but {len(groups)} groups")
    return failed, groups


def bootstrap_ci(metric_fn, data, failed, groups=None, n_boot: int = 1000, seed: int = 0,
                 confidence: float = 0.95) -> tuple[float, float, float]:
    """(estimate, low, high): a metric and its percentile bootstrap interval over rollouts.

    ``metric_fn(data, failed)`` (or ``metric_fn(data, failed, groups)`` when
    ``groups`` is given) computes the metric from per-rollout ``data`` (U_max
    values, or traces: anything indexable per rollout) and the failure
    labels.  The estimate is the metric on all rollouts.  Rollouts are
    resampled with replacement within strata, each stratum keeping its size:
    the class (failures, successes), or the (group, class) cell when
    ``groups`` is given, as the matched AUROC needs (its pairs live within a
    group).  So both classes, and every group's pairs, are present in every
    resample.  The interval is the ``(1 - confidence) / 2`` and
    ``(1 + confidence) / 2`` percentiles (``numpy.quantile``) of the metric
    over ``n_boot`` resamples drawn by ``scipy.stats.bootstrap`` (one sample
    per stratum, resampled independently; a stratum of one rollout stays as
    it is), seeded by ``seed``.  A threshold inside ``metric_fn`` stays fixed: the interval is
    conditional on the calibration set.  NaN estimate: NaN interval; a metric
    that is NaN in some resample (a detection time with no flagged failure)
    gives a NaN interval too.

    Matched AUROC of pre-windowed traces (faster: no window per resample)::

        bootstrap_ci(lambda U, f, g: matched_auroc(U, f, g, window=None), windowed(raw), failed, tasks)

    Example:
        >>> scores, failed = [0.9, 0.8, 0.7, 0.3, 0.2, 0.1], [1, 1, 1, 0, 0, 0]
        >>> bootstrap_ci(auroc, scores, failed, n_boot=200)  # separated in every resample
        (1.0, 1.0, 1.0)
        >>> est, low, high = bootstrap_ci(auroc, [0.9, 0.2, 0.7, 0.3, 0.8, 0.1], failed, n_boot=200)
        >>> bool(low <= est <= high), est
        (True, 0.6666666666666667)
    """
    failed, groups = _labels(data, failed, groups)
    estimate = float(_call(metric_fn, data, failed, groups, np.arange(len(failed))))
    if math.isnan(estimate):
        return estimate, float("nan"), float("nan")
    dist = _stratified_bootstrap(lambda i: _call(metric_fn, data, failed, groups, i), failed, groups, n_boot, seed)
    if np.isnan(dist).any():
        return estimate, float("nan"), float("nan")
    low, high = np.quantile(dist, [(1 - confidence) / 2, (1 + confidence) / 2])
    return estimate, float(low), float(high)


def paired_bootstrap_pvalue(metric_fn, data_a, data_b, failed, groups=None, n_boot: int = 1000,
                            seed: int = 0) -> float:
    """One-sided paired bootstrap p-value for "method A's metric > method B's" on the same rollouts.

    ``data_a`` and ``data_b`` are the two methods' per-rollout data (U_max or
    traces) on the same rollouts, in the same order; ``metric_fn`` as in
    :func:`bootstrap_ci` (e.g. :func:`auroc`, or :func:`matched_auroc` with
    ``groups``).  Each resample draws one set of rollout indices (stratified
    as in :func:`bootstrap_ci`) and computes D* = metric(A) - metric(B) on
    those same indices, so what the two methods share (the rollouts) cancels.
    The p-value of H0 "A <= B" against "A > B" is
    ``(1 + #{D* <= 0}) / (n_boot + 1)``: the share of resamples in which A does
    not beat B, i.e. the smallest one-sided level at which the percentile
    bootstrap's lower bound of A - B is above 0, with the +1 that keeps it at
    or above 1 / (n_boot + 1) (the resolution of ``n_boot`` resamples).  Two
    identical methods give 1.0 (every D* is 0); NaN when the metric is.

    Example:
        >>> failed = [1, 1, 1, 0, 0, 0]
        >>> good, bad = [0.9, 0.8, 0.7, 0.3, 0.2, 0.1], [0.1, 0.2, 0.3, 0.7, 0.8, 0.9]
        >>> paired_bootstrap_pvalue(auroc, good, bad, failed, n_boot=199)  # A wins every resample: 1 / 200
        0.005
        >>> paired_bootstrap_pvalue(auroc, good, good, failed, n_boot=199)  # A = B
        1.0
    """
    failed, groups = _labels(data_a, failed, groups)
    if len(data_b) != len(failed):
        raise ValueError(f"{len(data_a)} rollouts for method A but {len(data_b)} for method B")

    def both(index):
        return [_call(metric_fn, data_a, failed, groups, index), _call(metric_fn, data_b, failed, groups, index)]

    if np.isnan(both(np.arange(len(failed)))).any():
        return float("nan")
    dist = _stratified_bootstrap(both, failed, groups, n_boot, seed)
    diff = dist[0] - dist[1]
    if np.isnan(diff).any():
        return float("nan")
    return float((1 + np.count_nonzero(diff <= 0)) / (n_boot + 1))
