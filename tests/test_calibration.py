import json

import pytest

from pfd_gym.calibration import CalibrationRecord, conformal_threshold, min_calibration_rollouts


def test_threshold_is_kth_smallest():
    scores = list(range(1, 20))  # N = 19, alpha = 0.05 -> k = ceil(20 * 0.95) = 19
    assert conformal_threshold(scores[::-1], alpha=0.05) == 19
    # N = 39 -> k = ceil(40 * 0.95) = 38
    assert conformal_threshold(range(1, 40), alpha=0.05) == 38
    # N = 10, alpha = 0.2 -> k = ceil(11 * 0.8) = ceil(8.8) = 9
    assert conformal_threshold(range(10), alpha=0.2) == 8


def test_too_few_rollouts_names_the_minimum():
    assert min_calibration_rollouts(0.05) == 19
    assert min_calibration_rollouts(0.1) == 9
    with pytest.raises(ValueError, match="at least 19"):
        conformal_threshold(range(18), alpha=0.05)


def test_bad_alpha():
    with pytest.raises(ValueError, match="alpha"):
        conformal_threshold(range(30), alpha=1.5)


SETTINGS = {"name": "pfd", "policy_type": "smolvla", "sigma": 0.1, "num_variants": 5, "seed": 0,
            "mode": "batched", "calibration_exempt": ["seed", "mode"]}


def test_record_roundtrip(tmp_path):
    record = CalibrationRecord.from_scores(range(1, 20), 0.05, SETTINGS, policy={"type": "smolvla"})
    path = record.save(tmp_path / "cal.json")
    data = json.loads(path.read_text())
    assert data["threshold"] == 19 and data["num_rollouts"] == 19 and data["monitor"]["sigma"] == 0.1
    loaded = CalibrationRecord.load(path, monitor=dict(SETTINGS, seed=7, mode="sequential"))
    assert loaded == record


def test_record_refuses_another_setting(tmp_path):
    path = CalibrationRecord.from_scores(range(1, 20), 0.05, SETTINGS).save(tmp_path / "cal.json")
    with pytest.raises(ValueError, match="sigma: calibrated 0.1, now 0.2"):
        CalibrationRecord.load(path, monitor=dict(SETTINGS, sigma=0.2))


def test_load_rejects_other_json(tmp_path):
    path = tmp_path / "x.json"
    path.write_text("{}")
    with pytest.raises(ValueError, match="not a pfd-gym calibration record"):
        CalibrationRecord.load(path)
