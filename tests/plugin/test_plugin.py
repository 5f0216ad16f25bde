"""The lerobot plugin, through the real `lerobot-eval` console script in a subprocess."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import alarm_metrics_by_hand, auroc_by_hand, window_by_hand

LEROBOT_EVAL = shutil.which("lerobot-eval", path=str(Path(sys.executable).parent))


def lerobot_eval(checkpoint, out, *extra, check=True):
    cmd = [
        LEROBOT_EVAL, f"--policy.path={checkpoint}", "--policy.device=cpu", "--env.type=metaworld_shift",
        "--env.task=drawer-open-v3", "--env.shift=pos", "--env.episode_length=12", "--eval.n_episodes=2",
        "--eval.batch_size=2", "--eval.use_async_envs=false", "--seed=1000", f"--output_dir={out}", *extra,
    ]
    env = dict(os.environ, HF_HUB_OFFLINE="1")
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    if check:
        assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def test_monitor_pfd_adds_a_section_that_agrees_with_the_saved_traces(checkpoint, tmp_path):
    out = tmp_path / "eval"
    lerobot_eval(checkpoint, out, "--monitor", "pfd", "--monitor.sigma=0.5", "--monitor.num_variants=3")
    info = json.loads((out / "eval_info.json").read_text())
    section = info["monitor"]["overall"]["pfd"]
    assert section["settings"]["sigma"] == 0.5 and section["settings"]["num_variants"] == 3
    assert section["num_failures"] + section["num_successes"] == 2
    assert info["monitor"]["per_group"]["metaworld_shift"]["pfd"]["num_failures"] == section["num_failures"]
    assert info["monitor"]["per_task"][0]["monitors"]["pfd"]["name"] == "pfd"
    traces = json.loads((out / "monitor_traces.json").read_text())
    assert traces["format"] == "pfd-gym monitor traces v1" and len(traces["episodes"]) == 2
    assert [e["seed"] for e in traces["episodes"]] == [1000, 1001]
    raw = [e["monitors"]["pfd"]["raw"] for e in traces["episodes"]]
    assert all(len(r) == 2 and min(r) > 0 for r in raw)  # 12 steps, chunks of 10: two inferences
    failed = [not e["success"] for e in traces["episodes"]]
    expected_auroc = auroc_by_hand([max(window_by_hand(r)) for r in raw], failed)
    assert (section["auroc"] is None and np.isnan(expected_auroc)) or section["auroc"] == pytest.approx(expected_auroc)
    for e, r in zip(traces["episodes"], raw):
        np.testing.assert_allclose(e["monitors"]["pfd"]["score"], window_by_hand(r))
    assert (out / "monitor_scores.png").stat().st_size > 1000
    # the successes the monitor section counts are lerobot's own
    assert section["num_successes"] == sum(info["per_task"][0]["metrics"]["successes"])


def test_several_monitors_score_the_same_episodes_and_a_threshold_gives_every_metric(checkpoint, tmp_path):
    from pfd_gym.calibration import CalibrationRecord

    out = tmp_path / "eval"
    lerobot_eval(checkpoint, out, "--monitor=pfd,sampling", "--monitor.sigma=0.5", "--monitor.num_variants=3")
    traces = json.loads((out / "monitor_traces.json").read_text())
    assert all(set(e["monitors"]) == {"pfd", "sampling"} for e in traces["episodes"])
    # a calibration record made for these settings -> TPR, TNR, balanced accuracy and detection time
    settings = json.loads((out / "eval_info.json").read_text())["monitor"]["overall"]["pfd"]["settings"]
    threshold = float(np.median([e["monitors"]["pfd"]["max_score"] for e in traces["episodes"]]))
    record = CalibrationRecord(threshold=threshold, alpha=0.05, num_rollouts=19, monitor=settings)
    record.save(tmp_path / "cal.json")
    out2 = tmp_path / "eval2"
    lerobot_eval(checkpoint, out2, "--monitor.type=pfd", "--monitor.sigma=0.5", "--monitor.num_variants=3",
                 f"--monitor.calibration={tmp_path / 'cal.json'}")
    section = json.loads((out2 / "eval_info.json").read_text())["monitor"]["overall"]["pfd"]
    traces2 = json.loads((out2 / "monitor_traces.json").read_text())
    scores = [e["monitors"]["pfd"]["score"] for e in traces2["episodes"]]
    failed = [not e["success"] for e in traces2["episodes"]]
    expected = alarm_metrics_by_hand(scores, failed, threshold)
    for key in ("tpr", "tnr", "balanced_accuracy", "detection_time"):
        want = expected[key]
        assert (section[key] is None and np.isnan(want)) or section[key] == pytest.approx(want), key
    assert section["threshold"] == threshold


def test_without_monitor_there_is_no_trace_of_the_plugin(checkpoint, tmp_path):
    out = tmp_path / "eval"
    lerobot_eval(checkpoint, out)
    info = json.loads((out / "eval_info.json").read_text())
    assert "monitor" not in info
    assert not (out / "monitor_traces.json").exists() and not (out / "monitor_scores.png").exists()
    assert set(info) == {"per_task", "per_group", "overall"}


def test_bad_monitor_options_get_lerobots_usual_error(checkpoint, tmp_path):
    proc = lerobot_eval(checkpoint, tmp_path / "a", "--monitor.sigmaa=0.5", check=False)
    assert proc.returncode != 0 and "sigmaa" in proc.stderr
    proc = lerobot_eval(checkpoint, tmp_path / "b", "--monitor", "bogus", check=False)
    assert proc.returncode == 2 and "unknown monitor bogus" in proc.stderr


@pytest.mark.slow
def test_monitor_baseline_scores_relative_to_the_reference_set_under_the_running_mean(checkpoint, smolvla, tmp_path):
    from test_baselines import _record

    from pfd_gym.monitors import ReferenceSet

    policy, batch = smolvla  # the same tiny config and seed as `checkpoint`: the same weights
    reference = _record(policy, batch, rollouts=2, steps=2)
    ReferenceSet(reference.rollouts).save(tmp_path / "ref" / "reference.pt")
    proc = lerobot_eval(checkpoint, tmp_path / "none", "--monitor", "pfd", "--monitor.baseline=index", check=False)
    assert proc.returncode != 0 and "needs a reference set" in proc.stderr
    proc = lerobot_eval(checkpoint, tmp_path / "bad", "--monitor", "pfd", "--monitor.baseline=state", check=False)
    assert proc.returncode == 2 and "'index', 'index_pooled', 'embedding'" in proc.stderr
    out = tmp_path / "eval"
    lerobot_eval(checkpoint, out, "--monitor", "pfd", "--monitor.sigma=0.5", "--monitor.num_variants=3",
                 "--monitor.baseline=index:ratio", "--monitor.aggregate=running_mean",
                 f"--monitor.reference={tmp_path / 'ref'}")
    section = json.loads((out / "eval_info.json").read_text())["monitor"]["overall"]["pfd"]
    assert section["settings"]["baseline"]["by"] == "index" and section["settings"]["baseline"]["form"] == "ratio"
    assert section["settings"]["aggregate"] == "running_mean" and section["settings"]["baseline"]["fitted"]
    traces = json.loads((out / "monitor_traces.json").read_text())
    assert traces["aggregate"] == "running_mean"
    for e in traces["episodes"]:
        raw = np.asarray(e["monitors"]["pfd"]["raw"])
        assert len(raw) == 2 and (raw > 0).all()
        np.testing.assert_allclose(e["monitors"]["pfd"]["score"], np.cumsum(raw) / np.arange(1, len(raw) + 1))
