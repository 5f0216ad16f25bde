import json

import numpy as np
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


# ---- the aggregation and the reduction are part of what a threshold depends on
def test_settings_for_records_the_aggregation_and_refuses_a_bad_one():
    from pfd_gym.calibration import settings_for

    assert settings_for(SETTINGS, 5) == {**SETTINGS, "window": 5, "aggregate": "padded_mean"}
    assert settings_for(SETTINGS, 3, "max")["aggregate"] == "max"
    with pytest.raises(ValueError, match="aggregate must be one of 'padded_mean', 'mean', 'max'"):
        settings_for(SETTINGS, 5, "sum")


def test_a_record_is_refused_for_another_aggregation_or_reduction(tmp_path):
    from pfd_gym.calibration import settings_for

    path = CalibrationRecord.from_scores(range(1, 20), 0.05, settings_for(SETTINGS, 5, "max")).save(tmp_path / "c.json")
    CalibrationRecord.load(path, monitor=settings_for(SETTINGS, 5, "max"))
    with pytest.raises(ValueError, match="aggregate: calibrated 'max', now 'padded_mean'"):
        CalibrationRecord.load(path, monitor=settings_for(SETTINGS, 5))
    normalized = dict(SETTINGS, reduce="normalized")
    path = CalibrationRecord.from_scores(range(1, 20), 0.05, settings_for(normalized, 5)).save(tmp_path / "n.json")
    with pytest.raises(ValueError, match="reduce: calibrated 'normalized', now 'mean'"):
        CalibrationRecord.load(path, monitor=settings_for(dict(SETTINGS, reduce="mean"), 5))


def test_a_record_from_before_the_options_reads_as_the_papers_setting(tmp_path):
    from pfd_gym.calibration import settings_for

    old = dict(SETTINGS, window=5)  # no aggregate, reduce or position_dims: written before they existed
    path = CalibrationRecord.from_scores(range(1, 20), 0.05, old).save(tmp_path / "old.json")
    now = settings_for(dict(SETTINGS, reduce="mean", position_dims=[0, 1, 2]), 5)
    CalibrationRecord.load(path, monitor=now)
    with pytest.raises(ValueError, match="aggregate: calibrated 'padded_mean', now 'mean'"):
        CalibrationRecord.load(path, monitor=settings_for(SETTINGS, 5, "mean"))
    with pytest.raises(ValueError, match="reduce: calibrated 'mean', now 'position'"):
        CalibrationRecord.load(path, monitor=dict(now, reduce="position"))


def test_a_functional_band_holds_its_level_on_new_rollouts_and_follows_the_phase():
    from pfd_gym.calibration import functional_band, normalize_by_band

    rng = np.random.default_rng(0)
    phase = np.array([1.0, 5.0, 1.0, 1.0])  # a peak every success has at inference 2

    def draw(n):
        return [phase + rng.normal(0, 0.2, 4) for _ in range(n)]

    band = functional_band(draw(200), draw(200), alpha=0.1)
    np.testing.assert_allclose(band["center"], phase, atol=0.05)
    crossed = np.mean([normalize_by_band(u, band).max() > band["q"] for u in draw(4000)])
    assert abs(crossed - 0.1) < 0.03  # the band is crossed anywhere by about alpha of new successes
    # a rise of 1.0 at inference 4 crosses the band, though it stays far below the phase peak
    rise = phase.copy()
    rise[3] += 1.0
    assert normalize_by_band(rise, band).max() > band["q"] and rise[3] < phase.max() / 2
    with pytest.raises(ValueError, match="two calibration rollouts"):
        functional_band([[1.0]], [[1.0]] * 20)
