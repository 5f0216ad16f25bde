import math

import pytest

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
