"""The `length` and `null` controls, the matched AUROC on a miniature benchmark, and the
held-out conformal false-alarm rate (docs/method.md, items 8-10)."""

import math

import numpy as np
import pytest
from scipy import stats
from sklearn.metrics import roc_auc_score

from pfd_gym.calibration import conformal_rank
from pfd_gym.controls import evaluate_with_controls, length_control, null_control
from pfd_gym.evaluation import calibrate_and_evaluate, heldout_false_alarm_rate

TIME_LIMIT = 40  # inferences: a failure is a timeout, as in pfd-bench


def minibench(seed=0, tasks=4, per_task=20, n_cal=50):
    """pfd-bench's structure in miniature: successes end early (3-15 inferences), failures run
    to the time limit. Returns (calibration lengths, evaluation lengths, failed, groups)."""
    rng = np.random.default_rng(seed)
    failed = np.tile([True, False], tasks * per_task // 2)
    groups = np.repeat(np.arange(tasks), per_task)
    lengths = np.where(failed, TIME_LIMIT, rng.integers(3, 16, size=len(failed)))
    return rng.integers(3, 16, size=n_cal), lengths, failed, groups


def window5(u):
    """U_t with T_w = 5 and a zero-padded start, written out (not pfd_gym.scoring)."""
    return np.array([sum(u[max(0, t - 4): t + 1]) / 5 for t in range(len(u))])


# ---------------------------------------------------------------- length control


def test_length_control_is_the_inference_index_and_its_peak_grows_with_length():
    traces = length_control([np.zeros(1), [0.3] * 4, np.zeros(9)])
    assert [list(t) for t in traces[:2]] == [[1.0], [1.0, 2.0, 3.0, 4.0]]
    peaks = [window5(np.arange(1, n + 1)).max() for n in range(1, 60)]
    # U_max = U_T: (1+..+T)/5 for T <= 5, then the mean of the last five indices, T - 2
    assert peaks[:6] == pytest.approx([0.2, 0.6, 1.2, 2.0, 3.0, 4.0]) and peaks[20] == pytest.approx(19.0)
    assert np.all(np.diff(peaks) > 0)


def test_length_row_auroc_is_the_auroc_of_the_episode_lengths():
    rng = np.random.default_rng(1)
    failed = rng.random(60) < 0.4
    lengths = np.where(failed, rng.integers(5, 41, 60), rng.integers(3, 30, 60))  # overlapping, with ties
    cal = [np.zeros(n) for n in rng.integers(3, 30, 30)]
    out = evaluate_with_controls(cal, [np.zeros(n) for n in lengths], failed, draws=2)
    assert out["length"]["auroc"] == pytest.approx(roc_auc_score(failed, lengths))
    assert 0.5 < out["length"]["auroc"] < 1
    # the threshold is U_max of the k-th shortest calibration rollout (the lengths' conformal quantile)
    k = conformal_rank(30, 0.05)
    t_k = np.sort([len(t) for t in cal])[k - 1]
    assert out["length"]["threshold"] == pytest.approx(window5(np.arange(1, t_k + 1)).max())


def test_length_row_matched_auroc_is_one_half_on_the_minibench():
    cal, lengths, failed, groups = minibench()
    out = evaluate_with_controls([np.zeros(n) for n in cal], [np.zeros(n) for n in lengths], failed, groups,
                                 draws=2)
    assert out["length"]["auroc"] == 1.0  # the clock separates the classes ...
    assert out["length"]["matched_auroc"] == 0.5  # ... and says nothing by the time a success is over


def test_length_row_matched_auroc_when_a_failure_is_shorter():
    # failures of 10 and 2 inferences, successes of 5 and 5: (10,5) ties -> 1/2, (2,5) -> 0
    ev = [np.zeros(n) for n in (10, 2, 5, 5)]
    cal = [np.zeros(5)] * 20
    out = evaluate_with_controls(cal, ev, [1, 1, 0, 0], ["t"] * 4, draws=2)
    assert out["length"]["matched_auroc"] == pytest.approx((0.5 + 0.5 + 0 + 0) / 4)


# ---------------------------------------------------------------- null control


def test_null_control_draws_iid_uniform_scores_of_the_same_lengths():
    shapes = [np.zeros(n) for n in (3, 40, 1, 7)]
    draws = null_control(shapes, draws=300, seed=2)
    assert len(draws) == 300 and all([len(t) for t in d] == [3, 40, 1, 7] for d in draws)
    values = np.concatenate([np.concatenate(d) for d in draws])
    assert stats.kstest(values, "uniform").pvalue > 0.01
    # seeded, and the draws differ from one another
    again = null_control(shapes, draws=300, seed=2)
    assert all(np.array_equal(a, b) for d, e in zip(draws, again) for a, b in zip(d, e))
    assert not np.array_equal(draws[0][1], draws[1][1])
    with pytest.raises(ValueError, match="draws"):
        null_control(shapes, draws=0)


def test_null_matched_auroc_is_one_half_while_its_auroc_shows_the_length_confound():
    cal, lengths, failed, groups = minibench(seed=0)
    method = [np.zeros(n) for n in lengths]  # the method's scores do not enter the null row
    out = evaluate_with_controls([np.zeros(n) for n in cal], method, failed, groups, draws=400, seed=0)
    null = out["null"]
    assert null["draws"] == 400
    # the confound: an uninformative score separates long failures from short successes
    assert null["mean"]["auroc"] > 0.7 and null["low"]["auroc"] > 0.5
    # the matched AUROC does not: 0.5 within the sampling error of 400 draws (sd ~0.04 per draw)
    assert null["mean"]["matched_auroc"] == pytest.approx(0.5, abs=0.015)
    assert null["low"]["matched_auroc"] < 0.5 < null["high"]["matched_auroc"]
    # the 95% range across draws is a range: low <= high everywhere, mean inside it for the AUROCs
    for key in ("auroc", "matched_auroc"):
        assert null["low"][key] <= null["mean"][key] <= null["high"][key]
    assert null["mean"]["num_failures"] == 40 and null["mean"]["num_successes"] == 40


def test_an_informative_score_has_matched_auroc_near_one():
    cal, lengths, failed, groups = minibench(seed=1)
    rng = np.random.default_rng(7)
    calibration = [rng.random(n) for n in cal]
    # higher in failures at every step: failures in [1, 2), successes in [0, 1)
    evaluation = [rng.random(n) + f for n, f in zip(lengths, failed)]
    out = evaluate_with_controls(calibration, evaluation, failed, groups, draws=20)
    assert out["method"]["matched_auroc"] >= 0.99
    assert out["method"]["auroc"] >= 0.99
    # a weaker signal (failures +0.3, overlapping at every step) still beats the null's range
    weak = [rng.random(n) + 0.3 * f for n, f in zip(lengths, failed)]
    row = evaluate_with_controls(calibration, weak, failed, groups, draws=100)
    assert row["method"]["matched_auroc"] > row["null"]["high"]["matched_auroc"]


def test_calibrate_and_evaluate_adds_the_matched_auroc_only_with_groups():
    cal = [np.ones(3)] * 20
    ev = [[0.0, 5.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 10.0], [0.5]]
    # U (window 5): [0, 1], [0.2, 0.2, 0.2], [0, 0, 0, 0, 2], [0.1]
    failed = [1, 0, 1, 0]
    assert "matched_auroc" not in calibrate_and_evaluate(cal, ev, failed)
    out = calibrate_and_evaluate(cal, ev, failed, groups=[0, 0, 1, 1])
    # group 0: L_s=3, failure (2 inferences) max 1 > 0.2 -> 1; group 1: L_s=1, failure's U_1 = 0 < 0.1 -> 0
    assert out["matched_auroc"] == 0.5
    assert out["auroc"] == 1.0  # U_max 1, 2 against 0.2, 0.1


def test_matched_alarm_metrics_are_one_half_for_the_null_and_near_one_for_an_informative_score():
    """The length-controlled balanced accuracy at the conformal threshold: the clock gives the null
    a balanced accuracy above 1/2, the matched one stays at 1/2; a score higher in failures at
    every step reaches about 1."""
    cal, lengths, failed, groups = minibench(seed=3)
    out = evaluate_with_controls([np.zeros(n) for n in cal], [np.zeros(n) for n in lengths], failed, groups,
                                 draws=400, seed=1)
    null = out["null"]["mean"]
    assert null["balanced_accuracy"] > 0.55  # longer failures reach the threshold more often
    assert null["matched_balanced_accuracy"] == pytest.approx(0.5, abs=0.015)
    assert out["null"]["low"]["matched_balanced_accuracy"] < 0.5 < out["null"]["high"]["matched_balanced_accuracy"]
    assert out["length"]["matched_tpr"] <= 1 - out["length"]["tnr"] + 1e-12  # never alarms more than a success
    rng = np.random.default_rng(8)
    calibration = [rng.random(n) for n in cal]
    evaluation = [rng.random(n) + 2 * f for n, f in zip(lengths, failed)]  # above every calibration U_t
    row = evaluate_with_controls(calibration, evaluation, failed, groups, draws=2)["method"]
    assert row["matched_tpr"] == 1.0 and row["tnr"] >= 0.9 and row["matched_balanced_accuracy"] >= 0.95
    assert row["matched_detection_time"] > 0


def test_matched_alarm_rates_by_hand():
    from pfd_gym.metrics import matched_alarm_rates

    # U traces (no window); threshold 0.5. Failures f1 (alarm at t=3), f2 (never); successes s1 (L=2, no
    # alarm), s2 (L=4, alarm at t=4). Pairs: (f1,s1) no (3 > 2), (f1,s2) yes at 3/4, (f2,*) no.
    f1, f2, s1, s2 = [0.1, 0.2, 0.9, 0.1, 0.1], [0.1] * 6, [0.1, 0.3], [0.1, 0.1, 0.1, 0.7]
    out = matched_alarm_rates([f1, f2, s1, s2], [1, 1, 0, 0], ["t"] * 4, 0.5, window=None)
    assert out == {"matched_tpr": 0.25, "tnr": 0.5, "matched_balanced_accuracy": 0.375,
                   "matched_detection_time": 75.0}
    # pairs only within a group: s2 in another group leaves (f1,s1), (f2,s1): no detection
    out = matched_alarm_rates([f1, f2, s1, s2], [1, 1, 0, 0], ["a", "a", "a", "b"], 0.5, window=None)
    assert out["matched_tpr"] == 0.0 and math.isnan(out["matched_detection_time"])


# ---------------------------------------------------------------- held-out false-alarm rate


def test_false_alarm_rate_counts_and_clopper_pearson_interval():
    cal = [[5.0 * s] for s in np.linspace(0.05, 1.0, 20)]  # U_max 0.05 .. 1.0, N=20 -> delta = 1.0
    held = [[0.5]] * 7 + [[5.5], [6.0], [5.0]]  # U_max 0.1 x 7, 1.1, 1.2, and 1.0 (= delta: not flagged)
    out = heldout_false_alarm_rate(cal, held)
    assert out["threshold"] == pytest.approx(1.0)
    assert (out["flagged"], out["num_rollouts"], out["rate"]) == (2, 10, 0.2)
    # Clopper-Pearson from the beta quantiles
    assert out["low"] == pytest.approx(stats.beta.ppf(0.025, 2, 9))
    assert out["high"] == pytest.approx(stats.beta.ppf(0.975, 3, 8))
    # P(X >= 2) for X ~ Binomial(10, 0.05)
    assert out["pvalue_above_alpha"] == pytest.approx(1 - 0.95**10 - 10 * 0.05 * 0.95**9)
    with pytest.raises(ValueError, match="held-out"):
        heldout_false_alarm_rate(cal, [])


def _successes(rng, n, scale=1.0):
    """Exchangeable in-distribution successes: random lengths, a per-rollout level, i.i.d. noise."""
    return [scale * rng.gamma(2.0) * rng.random(int(m)) for m in rng.integers(3, 16, n)]


def test_false_alarm_rate_is_at_most_alpha_on_average_over_splits():
    rng = np.random.default_rng(0)
    rates = []
    for _ in range(400):
        out = heldout_false_alarm_rate(_successes(rng, 50), _successes(rng, 100), alpha=0.05)
        rates.append(out["rate"])
    # split conformal with N=50, k=49: the expected rate is 1 - 49/51 = 0.039 <= alpha = 0.05
    mean = float(np.mean(rates))
    se = float(np.std(rates) / math.sqrt(len(rates)))
    assert mean <= 0.05 and mean == pytest.approx(1 - 49 / 51, abs=4 * se)
    assert 0.025 < mean  # not vacuous: the threshold is not far above the successes


def test_false_alarm_rate_of_shifted_successes_is_above_alpha():
    rng = np.random.default_rng(1)
    out = heldout_false_alarm_rate(_successes(rng, 50), _successes(rng, 200, scale=2.0), alpha=0.05)
    assert out["low"] > 0.05 and out["pvalue_above_alpha"] < 1e-3
