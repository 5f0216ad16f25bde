"""`lerobot-rollout --monitor pfd` through the plugin: the real console script on the Meta-World robot."""

import json
import os
import pty
import subprocess
import sys
import time

import numpy as np
import pytest
from test_rollout_robot import rollout_cmd  # the same command, robot and dataset flags

import pfd_gym.envs  # noqa: F401  (sets MUJOCO_GL before anything imports mujoco)
from pfd_gym.data import columns as C
from pfd_gym.scoring import sliding_window

SCORE_COLUMNS = list(C.monitor_features("pfd")) + [C.EPISODE_SEED, C.END_REASON]
STEPS = 30  # the tiny SmolVLA executes 10 actions per chunk: inferences at frames 0, 10, 20


EPISODIC = ("--strategy.type=episodic", f"--robot.episode_length={STEPS}", "--dataset.num_episodes=1",
            "--dataset.episode_time_s=600", "--dataset.reset_time_s=0")


def run_env(run):
    return dict(os.environ, HF_HUB_OFFLINE="1", HF_LEROBOT_HOME=str(run / "hf_lerobot"))


#: lerobot-rollout's own entry point, under a fixed torch seed (lerobot-rollout has no seed option and
#: torch seeds its generator at random per process): two runs are then comparable frame by frame
SEEDED = """import sys, torch
torch.manual_seed(0)
sys.argv[0] = "lerobot-rollout"
from lerobot.scripts.lerobot_rollout import main
main()
"""


def run_rollout(checkpoint, run, *extra, expect=0, dataset=True, seeded=False):
    run.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    cmd = [a for a in rollout_cmd(checkpoint, run, *extra) if dataset or not a.startswith("--dataset.")]
    if seeded:
        cmd[:1] = [sys.executable, "-c", SEEDED]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=run_env(run), timeout=600)
    assert proc.returncode == expect, proc.stderr[-4000:]
    return proc, time.perf_counter() - t0


def load(run):
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset("local/rollout_mw", root=run / "ds")
    log = [json.loads(x) for x in (run / "robot.jsonl").read_text().splitlines()]
    record_path = run / "ds" / "pfd_rollout.json"
    record = json.loads(record_path.read_text()) if record_path.exists() else None
    return ds, log, record


def column(ds, key):
    values = ds.hf_dataset[key]
    return [v if isinstance(v, str) else v.item() for v in values]


def lerobot_columns(ds):
    return {k: np.stack([np.asarray(ds[i][k]) for i in range(ds.num_frames)])
            for k in ds.features if k not in SCORE_COLUMNS and k != "index"}


@pytest.fixture(scope="module")
def scored(checkpoint, tmp_path_factory):
    """One monitored episodic episode of 30 steps without a threshold: the scores only."""
    run = tmp_path_factory.mktemp("scored")
    _, seconds = run_rollout(checkpoint, run, *EPISODIC, "--monitor", "pfd")
    print(f"lerobot-rollout episodic --monitor pfd, 1 x {STEPS} steps: {seconds:.1f} s")
    return run


@pytest.mark.slow
def test_monitored_episode_carries_the_monitors_scores_per_frame(scored):
    ds, log, record = load(scored)
    assert ds.num_episodes == 1 and ds.num_frames == STEPS
    for key, ft in {**C.monitor_features("pfd"), C.EPISODE_SEED: None, C.END_REASON: None}.items():
        assert key in ds.features, key
        if ft is not None:
            assert ds.features[key]["dtype"] == ft["dtype"]
    inference = column(ds, C.inference_column())
    assert inference == [1] * 10 + [2] * 10 + [3] * 10  # one inference per chunk of 10 actions
    (episode,) = record["episodes"]
    assert record["threshold"] is None and not any(column(ds, C.alarm_column()))
    assert len(episode["raw_score_trace"]) == 3 and min(episode["raw_score_trace"]) > 0
    check_scores_are_the_monitors(ds, episode)
    assert column(ds, C.END_REASON) == ["timeout"] * STEPS and column(ds, C.EPISODE_SEED) == [0] * STEPS
    steps = [x for x in log if x["event"] == "step"]
    assert len(steps) == STEPS
    states = np.stack([ds[i]["observation.state"].numpy() for i in range(STEPS)])
    np.testing.assert_array_equal(states, np.array([s["state"][:4] for s in steps], dtype=np.float32))


def forced_threshold(record):
    """A threshold the windowed score crosses first at the second inference (frame 10).

    lerobot-rollout has no seed (torch draws the policy's noise from a per-process random seed), so
    scores differ a little from run to run; U_2 is about twice U_1 (window 5), and the midpoint leaves
    a wide margin on either side.
    """
    trace = record["episodes"][0]["score_trace"]
    assert 1.5 * trace[0] < trace[1], trace
    return (trace[0] + trace[1]) / 2


def check_scores_are_the_monitors(ds, episode):
    """The per-frame columns: the plugin's record of the monitor's raw scores, windowed as the monitor does."""
    inference = np.array(column(ds, C.inference_column()))
    raw = np.array(episode["raw_score_trace"])
    assert inference.min() >= 1 and len(raw) == inference.max()
    np.testing.assert_allclose(column(ds, C.raw_score_column()), raw[inference - 1], rtol=1e-6)
    np.testing.assert_allclose(column(ds, C.score_column()), sliding_window(raw, 5)[inference - 1], rtol=1e-6)
    assert episode["frame_inference"] == inference.tolist()


@pytest.mark.slow
def test_alarm_at_a_forced_threshold_ends_the_episode_at_the_alarms_frame(checkpoint, scored, tmp_path):
    _, _, ref_record = load(scored)
    threshold = forced_threshold(ref_record)
    _, seconds = run_rollout(checkpoint, tmp_path, *EPISODIC, "--monitor", "pfd", f"--monitor.threshold={threshold!r}",
                             "--monitor.terminate_on_alarm=true")
    print(f"lerobot-rollout episodic, alarm at frame 10 (threshold {threshold:.4g}): {seconds:.1f} s")
    ds, log, record = load(tmp_path)
    assert ds.num_episodes == 1 and ds.num_frames == 11  # frames 0..10: the alarm's frame is the last
    scores = np.array(column(ds, C.score_column()))
    alarms = column(ds, C.alarm_column())
    assert alarms == [False] * 10 + [True] and alarms == (scores > np.float32(threshold)).tolist()
    assert column(ds, C.END_REASON) == ["alarm"] * 11
    (episode,) = record["episodes"]
    assert (episode["alarm_frame"], episode["first_alarm"], episode["end_reason"]) == (10, 2, "alarm")
    assert record["threshold"] == threshold
    check_scores_are_the_monitors(ds, episode)
    # the robot made exactly the 11 recorded steps in that episode, with the recorded actions
    steps = [x for x in log if x["event"] == "step"]
    assert len(steps) == 11 and all(s["episode"] == 0 for s in steps)
    ends = [x for x in log if x["event"] == "episode_end"]
    assert ends[0]["steps"] == 11
    actions = np.stack([ds[i]["action"].numpy() for i in range(11)])
    np.testing.assert_allclose(np.clip(actions, -1, 1), [s["action"] for s in steps], atol=1e-6)


@pytest.fixture(scope="module")
def seeded_runs(checkpoint, tmp_path_factory):
    """The same episode (torch seed 0) without --monitor and with it."""
    root = tmp_path_factory.mktemp("seeded")
    run_rollout(checkpoint, root / "plain", *EPISODIC, seeded=True)
    run_rollout(checkpoint, root / "monitored", *EPISODIC, "--monitor", "pfd", seeded=True)
    return root


@pytest.mark.slow
def test_a_calibration_record_gives_the_threshold_and_one_for_other_weights_is_refused(checkpoint, scored, tmp_path):
    from pfd_gym.calibration import CalibrationRecord

    _, _, ref_record = load(scored)
    threshold = forced_threshold(ref_record)
    settings = ref_record["settings"]["pfd"]
    CalibrationRecord(threshold=threshold, alpha=0.05, num_rollouts=1, monitor=settings).save(tmp_path / "cal.json")
    run_rollout(checkpoint, tmp_path / "ok", *EPISODIC, "--monitor", "pfd", f"--monitor.calibration={tmp_path / 'cal.json'}",
                "--monitor.terminate_on_alarm=true")
    ds, _, record = load(tmp_path / "ok")
    assert record["threshold"] == threshold and ds.num_frames == 11
    assert column(ds, C.END_REASON) == ["alarm"] * 11
    other = {**settings, "weights": "0" * 24}
    CalibrationRecord(threshold=threshold, alpha=0.05, num_rollouts=1, monitor=other).save(tmp_path / "other.json")
    proc, _ = run_rollout(checkpoint, tmp_path / "bad", *EPISODIC, "--monitor", "pfd",
                          f"--monitor.calibration={tmp_path / 'other.json'}", expect=1)
    assert "calibration record was made for a policy with other weights" in proc.stderr


@pytest.mark.slow
def test_without_monitor_the_dataset_is_plain_lerobots_and_the_monitor_changes_no_lerobot_column(seeded_runs):
    ds, log, record = load(seeded_runs / "plain")
    ref, _, _ = load(seeded_runs / "monitored")
    assert record is None and not (seeded_runs / "plain" / "ds" / "pfd_rollout.json").exists()
    assert not any(k.startswith("pfd.") for k in ds.features)
    # the monitored dataset has lerobot's features plus the score columns; the plain one lerobot's only
    assert {k: v for k, v in ref.features.items() if k not in SCORE_COLUMNS} == ds.features
    assert ds.num_frames == ref.num_frames == STEPS
    plain, monitored = lerobot_columns(ds), lerobot_columns(ref)
    assert plain.keys() == monitored.keys()
    for key in plain:  # the monitor's executed chunk is the policy's: every lerobot column is bitwise the same
        np.testing.assert_array_equal(plain[key], monitored[key], err_msg=key)
    steps = [x for x in log if x["event"] == "step"]
    np.testing.assert_allclose(np.clip(plain["action"], -1, 1), [s["action"] for s in steps], atol=1e-6)


@pytest.mark.slow
def test_async_scores_equal_sync_scores_and_the_actions_stay_the_policys(checkpoint, seeded_runs, tmp_path):
    _, seconds = run_rollout(checkpoint, tmp_path, *EPISODIC, "--monitor", "pfd", "--monitor.async=true", seeded=True)
    print(f"lerobot-rollout episodic --monitor pfd --monitor.async=true, 1 x {STEPS} steps: {seconds:.1f} s")
    ds, _, record = load(tmp_path)
    sync, _, sync_record = load(seeded_runs / "monitored")
    assert record["asynchronous"] and ds.features == sync.features
    np.testing.assert_array_equal(record["episodes"][0]["raw_score_trace"], sync_record["episodes"][0]["raw_score_trace"])
    a, b = lerobot_columns(ds), lerobot_columns(sync)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    # a score arrives when its worker is done: a frame holds the latest score in, never a later one
    lag = np.array(column(sync, C.inference_column())) - np.array(column(ds, C.inference_column()))
    assert (lag >= 0).all()
    print(f"async: frames whose score was still computing: {int((lag > 0).sum())} of {STEPS}")


@pytest.mark.slow
def test_a_resumed_dataset_continues_the_episode_numbers_and_keeps_the_earlier_record(checkpoint, tmp_path):
    """lerobot-rollout --resume=true appends to a monitored dataset: the next episode is monitor episode 1 (its
    own factors), its columns are the monitor's, and pfd_rollout.json keeps episode 0 with a record per run."""
    run_rollout(checkpoint, tmp_path, *EPISODIC, "--monitor", "pfd")
    first = load(tmp_path)[2]
    run_rollout(checkpoint, tmp_path, *EPISODIC, "--monitor", "pfd", "--resume=true")
    ds, _, record = load(tmp_path)
    assert ds.num_episodes == 2 and ds.num_frames == 2 * STEPS
    assert column(ds, C.EPISODE_SEED) == [0] * STEPS + [1] * STEPS
    assert [e["episode_index"] for e in record["episodes"]] == [0, 1]
    assert record["episodes"][0] == first["episodes"][0]
    assert [r["first_episode"] for r in record["runs"]] == [0, 1]
    assert record["runs"][0]["settings"] == record["runs"][1]["settings"] == first["settings"]
    raw = np.array(column(ds, C.raw_score_column()))
    inference = np.array(column(ds, C.inference_column()))
    for e, episode in enumerate(record["episodes"]):
        rows = slice(e * STEPS, (e + 1) * STEPS)
        np.testing.assert_allclose(raw[rows], np.array(episode["raw_score_trace"])[inference[rows] - 1], rtol=1e-6)
    # another episode's factors: the second episode's scores are not the first's
    assert record["episodes"][1]["raw_score_trace"] != record["episodes"][0]["raw_score_trace"]


def test_without_monitor_the_plugin_hooks_nothing(monkeypatch):
    import lerobot.rollout
    import lerobot.rollout.context
    import lerobot.scripts.lerobot_rollout as script
    import lerobot_env_pfd_gym
    from lerobot.datasets import LeRobotDataset

    argv = ["lerobot-rollout", "--strategy.type=episodic"]
    assert lerobot_env_pfd_gym.install_rollout(argv) is None and argv == ["lerobot-rollout", "--strategy.type=episodic"]
    assert script.build_rollout_context is lerobot.rollout.build_rollout_context
    assert script.create_strategy is lerobot.rollout.create_strategy
    assert lerobot.rollout.context.LeRobotDataset is LeRobotDataset


class _Lines:
    def __init__(self, stream):
        import threading

        self.lines: list[str] = []
        threading.Thread(target=lambda: self.lines.extend(stream), daemon=True).start()

    def wait_for(self, text, proc, timeout=300):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if any(text in x for x in list(self.lines)):
                return
            if proc.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"never saw {text!r}; output tail:\n{''.join(self.lines[-40:])}")


def _steps(path):
    return sum('"event": "step"' in x for x in path.read_text().splitlines()) if path.exists() else 0


def start_dagger(checkpoint, run, threshold, *extra):
    cmd = rollout_cmd(
        checkpoint, run, "--strategy.type=dagger", *extra, "--strategy.smooth_handover=false",
        "--teleop.type=metaworld_expert", "--robot.episode_length=200", "--dataset.num_episodes=1",
        "--monitor", "pfd", f"--monitor.threshold={threshold!r}", "--monitor.terminate_on_alarm=true",
    )
    env = run_env(run)
    env.pop("DISPLAY", None), env.pop("WAYLAND_DISPLAY", None)
    master, slave = pty.openpty()  # lerobot reads DAgger's keys (Esc: stop) from its terminal without a display
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdin=slave, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    os.close(slave)
    return proc, _Lines(proc.stdout), master, t0


def stop_after_corrections(proc, out, master, log_path, n_steps):
    try:
        out.wait_for("handing over to the teleoperator", proc)
        out.wait_for("paused -> correcting", proc)
        n = _steps(log_path)
        deadline = time.monotonic() + 300
        while _steps(log_path) < n + n_steps and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        os.write(master, b"\x1b")  # Esc: stop
        proc.wait(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
        os.close(master)
    assert proc.returncode == 0, "".join(out.lines[-40:])


@pytest.mark.slow
def test_dagger_alarm_hands_over_to_the_expert_and_marks_the_interventions(checkpoint, scored, tmp_path):
    _, _, ref_record = load(scored)
    threshold = forced_threshold(ref_record)
    proc, out, master, t0 = start_dagger(checkpoint, tmp_path, threshold, "--strategy.record_autonomous=true")
    stop_after_corrections(proc, out, master, tmp_path / "robot.jsonl", 8)
    ds, log, record = load(tmp_path)
    flags = [bool(ds[i]["intervention"]) for i in range(ds.num_frames)]
    print(f"lerobot-rollout dagger --monitor: {ds.num_frames} frames, {sum(flags)} interventions from frame "
          f"{flags.index(True)}, {time.perf_counter() - t0:.1f} s")
    # frames 0..10 are the policy's (the alarm at frame 10, its second inference); then the expert drives
    assert flags[:11] == [False] * 11 and all(flags[11:]) and sum(flags) >= 8
    assert column(ds, C.alarm_column())[10] and not any(column(ds, C.alarm_column())[:10])
    assert set(column(ds, C.END_REASON)) == {"hand-over"}
    (episode,) = record["episodes"]
    assert episode["handover_frame"] == 10 and episode["frame_intervention"] == flags
    # after the hand-over no inference runs: the columns keep the alarm's values
    assert set(column(ds, C.inference_column())[10:]) == {2}
    # the recorded steps: the policy's 11, one paused tick holding the last action (not recorded), the expert's
    steps = [x for x in log if x["event"] == "step"]
    assert len(steps) == ds.num_frames + 1
    expert = pfd_gym.envs.make_expert("drawer-open-v3")
    for i in range(11, ds.num_frames):
        step = steps[i + 1]
        np.testing.assert_array_equal(np.float32(step["state"][:4]), ds[i]["observation.state"].numpy())
        want = np.clip(expert.get_action(np.array(step["state"])), -1, 1)
        np.testing.assert_allclose(ds[i]["action"].numpy(), want, atol=1e-6)


@pytest.mark.slow
def test_dagger_corrections_only_the_alarm_hands_over_and_the_expert_frames_are_recorded(checkpoint, scored, tmp_path):
    """lerobot's default DAgger mode (record_autonomous=false) records only the corrections."""
    _, _, ref_record = load(scored)
    threshold = forced_threshold(ref_record)
    proc, out, master, t0 = start_dagger(checkpoint, tmp_path, threshold, "--strategy.record_autonomous=false")
    stop_after_corrections(proc, out, master, tmp_path / "robot.jsonl", 8)
    ds, log, record = load(tmp_path)
    flags = [bool(ds[i]["intervention"]) for i in range(ds.num_frames)]
    print(f"lerobot-rollout dagger corrections-only --monitor: {ds.num_frames} frames, all interventions, "
          f"{time.perf_counter() - t0:.1f} s")
    assert ds.num_episodes == 1 and all(flags) and len(flags) >= 8
    assert set(column(ds, C.END_REASON)) == {"hand-over"} and set(column(ds, C.inference_column())) == {2}
    assert all(column(ds, C.alarm_column()))
    (episode,) = record["episodes"]
    assert episode["first_alarm"] == 2 and episode["alarm_frame"] is None  # the policy's frames are not recorded
    steps = [x for x in log if x["event"] == "step"]
    # the policy's 11 steps (the alarm at the 11th, the second inference), one paused tick, then the expert's
    expert = pfd_gym.envs.make_expert("drawer-open-v3")
    for i in range(ds.num_frames):
        step = steps[12 + i]
        np.testing.assert_array_equal(np.float32(step["state"][:4]), ds[i]["observation.state"].numpy())
        np.testing.assert_allclose(ds[i]["action"].numpy(), np.clip(expert.get_action(np.array(step["state"])), -1, 1),
                                   atol=1e-6)


@pytest.mark.parametrize(
    "extra, message",
    [
        (("--strategy.type=sentry",), "cannot honour the alarm with --strategy.type=sentry"),
        (("--strategy.type=highlight",), "cannot honour the alarm with --strategy.type=highlight"),
        (("--strategy.type=base",), "cannot honour the alarm with --strategy.type=base"),
    ],
    ids=["sentry", "highlight", "base"],
)
def test_what_cannot_honour_the_alarm_is_refused_before_the_robot_connects(checkpoint, tmp_path, extra, message):
    proc, _ = run_rollout(checkpoint, tmp_path, *extra, "--monitor", "pfd", "--monitor.threshold=0.1", expect=2,
                          dataset="base" not in extra[0])  # lerobot refuses a dataset for base itself
    assert message in proc.stderr and "use --" in proc.stderr
    assert not (tmp_path / "robot.jsonl").exists()


def test_options_lerobot_rollout_cannot_use_are_refused(checkpoint, tmp_path):
    proc, _ = run_rollout(checkpoint, tmp_path, *EPISODIC, "--monitor", "pfd",
                          f"--monitor.record_reference={tmp_path / 'r'}", expect=2)
    assert "lerobot-rollout: error: --monitor.record_reference" in proc.stderr and "lerobot-eval" in proc.stderr
    proc, _ = run_rollout(checkpoint, tmp_path, *EPISODIC, "--monitor", "pfd", f"--monitor.calibrate={tmp_path / 'c'}",
                          "--monitor.threshold=0.1", "--monitor.terminate_on_alarm=true", expect=2)
    assert "lerobot-rollout: error: --monitor.calibrate calibrates on whole successful episodes" in proc.stderr
    proc, _ = run_rollout(checkpoint, tmp_path, *EPISODIC, "--monitor", "pfd", "--monitor.terminate_on_alarm=true",
                          expect=2)
    assert "needs --monitor.calibration=<file> or --monitor.threshold=<float>" in proc.stderr
