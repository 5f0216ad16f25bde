import math

import numpy as np
import pytest
from sklearn.metrics import roc_auc_score

from pfd_gym import metrics


def test_auroc_perfect_and_reversed_and_one_class():
    assert metrics.auroc([0.1, 0.2, 0.8, 0.9], [0, 0, 1, 1]) == 1.0
    assert metrics.auroc([0.9, 0.8, 0.2, 0.1], [0, 0, 1, 1]) == 0.0
    # one tie between a failure and a success counts half: (3 + 0.5) / 4
    assert metrics.auroc([0.1, 0.5, 0.5, 0.9], [0, 0, 1, 1]) == pytest.approx(0.875)
    assert math.isnan(metrics.auroc([0.1, 0.2], [0, 0]))


def test_balanced_accuracy_hand_computed():
    scores = [0.1, 0.6, 0.2, 0.7, 0.9, 0.3]
    failed = [0, 0, 0, 1, 1, 1]
    # threshold 0.5: failures flagged 2/3, successes unflagged 2/3
    bal, tpr, tnr = metrics.balanced_accuracy(scores, failed, 0.5)
    assert (tpr, tnr) == pytest.approx((2 / 3, 2 / 3)) and bal == pytest.approx(2 / 3)
    # strictly greater: a score equal to the threshold is not flagged
    assert metrics.balanced_accuracy([0.5], [1], 0.5)[1] == 0.0


def test_detection_time_hand_computed():
    traces = [
        [0.1, 0.2, 0.9, 0.9],  # failure, first alarm at t=3 of T=4 -> 75
        [0.1, 0.6],  # failure, t=2 of 2 -> 100
        [0.1, 0.1, 0.1],  # failure, never flagged: left out
        [0.9, 0.9],  # success: left out
    ]
    assert metrics.detection_time(traces, [1, 1, 1, 0], 0.5) == pytest.approx(87.5)
    assert math.isnan(metrics.detection_time([[0.1]], [1], 0.5))
    assert metrics.first_alarm([0.1, 0.6], 0.5) == 2 and metrics.first_alarm([0.1], 0.5) is None


def test_parenthesis_rule():
    assert metrics.format_detection_time(55.651, 0.5, 0.9) == "55.65"
    assert metrics.format_detection_time(55.651, 0.3, 0.9) == "(55.65)"
    assert metrics.format_detection_time(55.651, 0.9, 0.39) == "(55.65)"
    assert metrics.format_detection_time(float("nan"), 0.9, 0.9) == "-"


def test_summarize_uses_max_of_traces():
    traces = [[0.1, 0.9], [0.2, 0.3]]
    out = metrics.summarize(traces, [1, 0], threshold=0.5)
    assert out["auroc"] == 1.0 and out["tpr"] == 1.0 and out["tnr"] == 1.0
    assert out["detection_time"] == 100.0 and out["num_failures"] == 1 and out["num_successes"] == 1


def test_length_mismatch():
    with pytest.raises(ValueError, match="2 rollout scores but 1"):
        metrics.auroc([0.1, 0.2], [1])


# ---------------------------------------------------------------- matched AUROC (docs/method.md, item 10)


def test_matched_auroc_hand_computed_on_windowed_traces():
    # U_t traces (window=None): 2 failures, 2 successes of one task
    f1, f2 = [0.1, 0.3, 0.2, 0.9], [0.3, 0.4]
    s1, s2 = [0.2, 0.4, 0.1], [0.4, 0.2, 0.6, 0.1, 0.1]
    # (f1, s1): L=3, max(0.1, 0.3, 0.2) = 0.3 < 0.4 -> 0
    # (f1, s2): L=5 > 4, all of f1: 0.9 > 0.6 -> 1
    # (f2, s1): L=3 > 2, all of f2: 0.4 = 0.4 -> 1/2
    # (f2, s2): 0.4 < 0.6 -> 0
    assert metrics.matched_auroc([f1, f2, s1, s2], [1, 1, 0, 0], ["t"] * 4, window=None) == 0.375
    # order of the rollouts does not matter
    assert metrics.matched_auroc([s2, f2, s1, f1], [0, 1, 0, 1], ["t"] * 4, window=None) == 0.375


def test_matched_auroc_hand_computed_on_raw_traces_with_window():
    # raw u, window 2 (zero-padded): U_t = (u_{t-1} + u_t) / 2 with u_0 = 0
    f = [0.0, 2.0, 0.0, 0.0, 8.0]  # U = [0, 1, 1, 0, 4]
    s_short = [1.0, 1.0]  # U = [0.5, 1]: L=2, failure's max over t<=2 is 1 -> tie, 1/2
    s_long = [0.0, 0.0, 0.0, 3.0]  # U = [0, 0, 0, 1.5]: L=4, failure's max over t<=4 is 1 < 1.5 -> 0
    s_zero = [0.0] * 6  # U = 0: L=6 > 5, all of f: 4 > 0 -> 1
    value = metrics.matched_auroc([f, s_short, s_long, s_zero], [1, 0, 0, 0], [0, 0, 0, 0], window=2)
    assert value == pytest.approx((0.5 + 0 + 1) / 3)


def test_matched_auroc_pairs_stay_within_their_group():
    # group a: failure 0.9 vs success 0.1 -> 1; group b: failure 0.2 vs successes 0.5, 0.1 -> 0, 1
    traces = [[0.9], [0.1], [0.2], [0.5], [0.1]]
    failed = [1, 0, 1, 0, 0]
    groups = ["a", "a", "b", "b", "b"]
    assert metrics.matched_auroc(traces, failed, groups, window=None) == pytest.approx(2 / 3)
    # pooled into one group there are 6 pairs: 0.9 beats all three, 0.2 beats the two 0.1s
    assert metrics.matched_auroc(traces, failed, ["x"] * 5, window=None) == pytest.approx(5 / 6)
    # no group holds both classes: no pair
    assert math.isnan(metrics.matched_auroc([[0.9], [0.1]], [1, 0], ["a", "b"], window=None))


def test_matched_auroc_agrees_with_roc_auc_per_success_length():
    """Independent construction: for successes of one length L in one group, the pairs form an
    ordinary two-sample problem (failures' max over t<=L against those successes' max), so the
    matched AUROC is the pair-weighted mean of sklearn's AUROC over (group, L) cells."""
    rng = np.random.default_rng(3)
    traces, failed, groups = [], [], []
    for g in range(3):
        for _ in range(12):
            is_fail = rng.random() < 0.5
            n = int(rng.integers(2, 30)) if not is_fail else int(rng.integers(10, 40))
            # coarse values so that ties occur
            traces.append(np.round(rng.random(n) * 4) / 4 + 0.25 * is_fail)
            failed.append(is_fail)
            groups.append(g)
    failed, groups = np.array(failed), np.array(groups)
    U = [np.array([np.sum(u[max(0, t - 4): t + 1]) / 5 for t in range(len(u))]) for u in traces]  # window 5 by hand
    weighted, pairs = 0.0, 0
    for g in range(3):
        fails = [i for i in range(len(U)) if groups[i] == g and failed[i]]
        succs = [i for i in range(len(U)) if groups[i] == g and not failed[i]]
        for L in sorted({len(U[i]) for i in succs}):
            s_max = [U[i].max() for i in succs if len(U[i]) == L]
            f_max = [U[i][:L].max() for i in fails]
            auc = roc_auc_score([1] * len(f_max) + [0] * len(s_max), f_max + s_max)
            weighted += auc * len(f_max) * len(s_max)
            pairs += len(f_max) * len(s_max)
    # the two windows round differently (running sums vs direct sums): compare on the hand windows
    assert metrics.matched_auroc(U, failed, groups, window=None) == pytest.approx(weighted / pairs)
    assert metrics.matched_auroc(traces, failed, groups, window=5) == pytest.approx(weighted / pairs, abs=0.02)


def test_weighted_matched_auroc_is_the_matched_auroc_of_the_rollouts_repeated_weight_times():
    rng = np.random.default_rng(5)
    traces = [rng.random(int(n)) for n in rng.integers(2, 12, size=14)]
    failed, groups = np.arange(14) % 3 == 0, np.arange(14) % 2
    weights = rng.integers(0, 4, size=14)
    repeated = [i for i, w in enumerate(weights) for _ in range(w)]
    expect = metrics.matched_auroc([traces[i] for i in repeated], failed[repeated], groups[repeated], window=3)
    assert metrics.matched_auroc(traces, failed, groups, window=3, weights=weights) == pytest.approx(expect)
    assert metrics.matched_auroc(traces, failed, groups, window=3, weights=np.ones(14)) == pytest.approx(
        metrics.matched_auroc(traces, failed, groups, window=3))
    for bad in (np.ones(13), -np.ones(14)):
        with pytest.raises(ValueError, match="weights must be 14 non-negative numbers"):
            metrics.matched_auroc(traces, failed, groups, weights=bad)


def test_matched_auroc_refuses_bad_input():
    with pytest.raises(ValueError, match="2 traces, 1 failure labels and 2 groups"):
        metrics.matched_auroc([[0.1], [0.2]], [1], [0, 0])
    with pytest.raises(ValueError, match="no inferences"):
        metrics.matched_auroc([[], [0.2]], [1, 0], [0, 0])
    with pytest.raises(ValueError, match="NaN"):
        metrics.matched_auroc([[float("nan")], [0.2]], [1, 0], [0, 0])


# ---------------------------------------------------------------- bootstrap intervals and paired p-values


def _scored(n, shift, seed):
    """n rollouts, half failures, U_max = N(0, 1) + shift for failures."""
    rng = np.random.default_rng(seed)
    failed = np.arange(n) % 2 == 1
    return rng.normal(size=n) + shift * failed, failed


def test_bootstrap_interval_contains_the_estimate_and_shrinks_with_more_rollouts():
    widths = []
    for n in (40, 400):
        scores, failed = _scored(n, 1.0, seed=n)
        est, low, high = metrics.bootstrap_ci(metrics.auroc, scores, failed, n_boot=500, seed=1)
        assert est == pytest.approx(roc_auc_score(failed, scores))  # the estimate is the full-data AUROC
        assert low <= est <= high and 0 <= low < high <= 1
        widths.append(high - low)
    # the standard error goes as 1/sqrt(n): 10x the rollouts, about a third of the width
    assert widths[1] < 0.6 * widths[0]


def test_bootstrap_resamples_within_class_and_group():
    failed = np.array([1, 1, 1, 0, 0, 1, 0, 0, 0, 0], dtype=bool)
    groups = np.array(["a", "a", "a", "a", "a", "b", "b", "b", "b", "b"])
    data = np.arange(10)
    # every resample keeps 4 failures; with groups, 3 failures in a and 2 successes in a
    assert metrics.bootstrap_ci(lambda d, f: f.sum(), data, failed, n_boot=200) == (4.0, 4.0, 4.0)
    in_a = lambda d, f, g: float(((g == "a") & f).sum() * 10 + ((g == "a") & ~f).sum())
    assert metrics.bootstrap_ci(in_a, data, failed, groups, n_boot=200) == (32.0, 32.0, 32.0)
    # ... and does resample: the number of distinct rollouts drops below 10 (the lone failure of b stays)
    est, low, high = metrics.bootstrap_ci(lambda d, f, g: len(set(d)), data, failed, groups, n_boot=200)
    assert est == 10 and low < 10 and high <= 10
    # a stratified resample of one failure of b is always itself
    only_b = lambda d, f, g: float(d[(g == "b") & f].sum())
    assert metrics.bootstrap_ci(only_b, data, failed, groups, n_boot=50) == (5.0, 5.0, 5.0)


def test_bootstrap_of_the_matched_auroc_with_groups():
    f1, f2 = [0.1, 0.3, 0.2, 0.9], [0.3, 0.4]
    s1, s2 = [0.2, 0.4, 0.1], [0.4, 0.2, 0.6, 0.1, 0.1]
    traces = [f1, f2, s1, s2] * 3
    failed = [1, 1, 0, 0] * 3
    groups = ["a"] * 4 + ["b"] * 4 + ["c"] * 4
    fn = lambda U, f, g: metrics.matched_auroc(U, f, g, window=None)
    est, low, high = metrics.bootstrap_ci(fn, traces, failed, groups, n_boot=300)
    assert est == 0.375 and low <= est <= high and low >= 0 and high <= 1 and low < high


def test_bootstrap_of_a_one_class_set_is_nan():
    est, low, high = metrics.bootstrap_ci(metrics.auroc, [0.1, 0.2, 0.3], [0, 0, 0])
    assert math.isnan(est) and math.isnan(low) and math.isnan(high)


def test_paired_pvalue_small_when_a_is_better_and_large_when_equal():
    scores, failed = _scored(200, 1.5, seed=0)
    noise = np.random.default_rng(9).normal(size=200)
    assert metrics.paired_bootstrap_pvalue(metrics.auroc, scores, noise, failed, n_boot=100) < 0.02
    assert metrics.paired_bootstrap_pvalue(metrics.auroc, noise, scores, failed, n_boot=100) > 0.98
    assert metrics.paired_bootstrap_pvalue(metrics.auroc, scores, scores, failed, n_boot=100) == 1.0
    # two equally informative scores on the same rollouts: p is about uniform, 1/2 on average
    pvalues = []
    for seed in range(12):
        rng = np.random.default_rng(100 + seed)
        failed = np.arange(60) % 2 == 1
        a, b = rng.normal(size=60) + 0.5 * failed, rng.normal(size=60) + 0.5 * failed
        pvalues.append(metrics.paired_bootstrap_pvalue(metrics.auroc, a, b, failed, n_boot=100, seed=seed))
    assert 0.25 < np.mean(pvalues) < 0.75, pvalues


def test_paired_pvalue_uses_the_same_resamples_for_both_methods():
    # B = A + a constant on every rollout: the same ranking, so D* = 0 in every resample when the
    # indices are shared (independent resamples would give D* of either sign)
    scores, failed = _scored(50, 0.5, seed=4)
    assert metrics.paired_bootstrap_pvalue(metrics.auroc, scores, scores + 3.0, failed, n_boot=200) == 1.0


def test_paired_pvalue_for_the_matched_auroc():
    rng = np.random.default_rng(5)
    failed = np.tile([1, 0], 40).astype(bool)
    groups = np.repeat(np.arange(4), 20)
    lengths = np.where(failed, 40, rng.integers(3, 15, size=80))
    informative = [rng.random(n) + f for n, f in zip(lengths, failed)]
    null = [rng.random(n) for n in lengths]
    fn = metrics.matched_auroc
    assert metrics.paired_bootstrap_pvalue(fn, informative, null, failed, groups, n_boot=300) < 0.01


# ---------------------------------------------------------------- the aggregation option (how U_t is taken over the window)
def _same(a: dict, b: dict) -> None:
    # metrics rows hold NaN where a rate has nothing to count; NaN == NaN here
    assert a.keys() == b.keys()
    for k in a:
        assert a[k] == b[k] or (math.isnan(a[k]) and math.isnan(b[k])), k


@pytest.mark.parametrize("aggregate", ["padded_mean", "mean", "max"])
def test_matched_metrics_window_raw_traces_with_the_given_aggregation(aggregate):
    from pfd_gym.evaluation import windowed

    rng = np.random.default_rng(5)
    raw = [rng.random(n) for n in (3, 7, 4, 6, 2, 8)]
    failed, groups = [1, 1, 0, 0, 0, 1], ["a", "a", "a", "b", "b", "b"]
    U = windowed(raw, 3, aggregate)
    assert metrics.matched_auroc(raw, failed, groups, window=3, aggregate=aggregate) == \
        metrics.matched_auroc(U, failed, groups, window=None)
    assert metrics.matched_alarm_rates(raw, failed, groups, 0.5, window=3, aggregate=aggregate) == \
        metrics.matched_alarm_rates(U, failed, groups, 0.5, window=None)


def test_calibrate_and_evaluate_uses_one_aggregation_for_threshold_and_metrics():
    from pfd_gym.evaluation import calibrate_and_evaluate, heldout_false_alarm_rate
    from pfd_gym.scoring import sliding_window

    # 20 calibration successes peaking at u = 1 on their first step, then 0
    cal = [np.array([1.0, 0.0, 0.0]) for _ in range(20)]
    ev = [np.array([1.0, 0.0]), np.array([0.0, 3.0, 0.0]), np.array([0.0, 0.0])]
    failed = [0, 1, 0]
    out = {a: calibrate_and_evaluate(cal, ev, failed, window=2, aggregate=a) for a in ("padded_mean", "mean", "max")}
    # threshold = U_max of the calibration rollouts: 1/2 (padded), 1 (mean and max: U_1 = u_1)
    assert [out[a]["threshold"] for a in ("padded_mean", "mean", "max")] == [0.5, 1.0, 1.0]
    # the failure's U: padded and mean [0, 1.5, 1.5], max [0, 3, 3] -> alarm at t = 2 in each
    for a, row in out.items():
        U = [sliding_window(u, 2, a) for u in ev]
        assert row["tpr"] == 1.0 and row["detection_time"] == pytest.approx(100 * 2 / 3), a
        assert row["auroc"] == metrics.auroc([u.max() for u in U], failed)
    _same(out["padded_mean"], calibrate_and_evaluate(cal, ev, failed, window=2))
    held = heldout_false_alarm_rate(cal, [np.array([0.0, 1.5])], window=2, aggregate="max")
    assert held["threshold"] == 1.0 and held["flagged"] == 1
    with pytest.raises(ValueError, match="aggregate must be one of"):
        calibrate_and_evaluate(cal, ev, failed, aggregate="median")


def test_controls_go_through_the_methods_aggregation():
    from pfd_gym.controls import evaluate_with_controls
    from pfd_gym.evaluation import calibrate_and_evaluate

    rng = np.random.default_rng(6)
    cal = [rng.random(n) for n in [2, 3, 2, 2] * 5]
    ev = [rng.random(n) for n in (2, 8, 3, 8)]
    failed, groups = [0, 1, 0, 1], ["a", "a", "b", "b"]
    out = evaluate_with_controls(cal, ev, failed, groups, window=3, draws=5, aggregate="max")
    _same(out["method"], calibrate_and_evaluate(cal, ev, failed, window=3, groups=groups, aggregate="max"))
    lengths = [np.arange(1.0, len(u) + 1) for u in (*cal, *ev)]  # u_t = t, so max pooling gives U_t = t
    _same(out["length"], calibrate_and_evaluate(lengths[:20], lengths[20:], failed, window=3, groups=groups,
                                                aggregate="max"))
    assert out["length"]["threshold"] == 3.0
