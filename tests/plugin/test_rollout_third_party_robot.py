"""`lerobot-rollout --monitor pfd` on a robot that is not pfd-gym's: a third-party plugin of the tests' own.

`third_party/lerobot_robot_pfd_test` (random camera frames, a joint state, no success signal, episodes
ended by lerobot's clock) is installed the way lerobot finds any plugin: a distribution whose name
starts with ``lerobot_robot_`` on the subprocess's path. Nothing in the rollout hooks may assume the
project's Meta-World robot: the score columns are written, and the end reasons are ``timeout``,
``alarm`` or ``hand-over`` (never ``success``: the robot does not report one).
"""

import json
import os
import pty
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from test_rollout_monitor import _Lines, column, stop_after_corrections
from test_rollout_robot import LEROBOT_ROLLOUT

from pfd_gym.data import columns as C

THIRD_PARTY = Path(__file__).parent / "third_party"
PLUGIN = "lerobot_robot_pfd_test"
RENAME = '--rename_map={"observation.images.front": "observation.image"}'


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """A folder that holds the plugin and its ``.dist-info``: what ``pip install`` of it would leave."""
    root = tmp_path_factory.mktemp("site")
    shutil.copytree(THIRD_PARTY / PLUGIN, root / PLUGIN)
    info = root / f"{PLUGIN}-0.0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {PLUGIN}\nVersion: 0.0.1\n")
    return root


def command(checkpoint, run, *extra):
    return [
        LEROBOT_ROLLOUT, f"--policy.path={checkpoint}", "--policy.device=cpu", "--robot.type=pfd_test_arm",
        f"--robot.log_path={run / 'robot.jsonl'}", f"--robot.calibration_dir={run / 'calibration'}", RENAME,
        "--dataset.repo_id=local/rollout_arm", f"--dataset.root={run / 'ds'}", "--dataset.single_task=move",
        "--dataset.push_to_hub=false", "--dataset.video=false", "--dataset.fps=30", "--fps=30",
        "--play_sounds=false", "--return_to_initial_position=false", "--dataset.num_episodes=1",
        "--dataset.reset_time_s=0", *extra,
    ]


def environment(site, run):
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_LEROBOT_HOME=str(run / "hf_lerobot"), PYTHONPATH=str(site))
    env.pop("DISPLAY", None), env.pop("WAYLAND_DISPLAY", None)
    return env


def load(run):
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset("local/rollout_arm", root=run / "ds")
    steps = [json.loads(x) for x in (run / "robot.jsonl").read_text().splitlines()]
    record = json.loads((run / "ds" / "pfd_rollout.json").read_text())
    return ds, steps, record


def recorded_actions_are_the_robots(ds, steps):
    actions = np.stack([ds[i]["action"].numpy() for i in range(ds.num_frames)])
    sent = np.array([[s["action"][f"joint_{j}.pos"] for j in range(4)] for s in steps], dtype=np.float32)
    np.testing.assert_array_equal(actions, sent[: ds.num_frames])


@pytest.mark.slow
def test_episodic_scores_every_frame_and_ends_by_time_without_a_success_signal(checkpoint, site, tmp_path):
    proc = subprocess.run(
        command(checkpoint, tmp_path, "--strategy.type=episodic", "--dataset.episode_time_s=6", "--monitor", "pfd"),
        capture_output=True, text=True, env=environment(site, tmp_path), timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    ds, steps, record = load(tmp_path)
    assert ds.num_episodes == 1 and ds.num_frames >= 1
    for key in C.monitor_features("pfd"):
        assert key in ds.features, key
    (episode,) = record["episodes"]
    assert column(ds, C.END_REASON) == ["timeout"] * ds.num_frames  # no success signal: the clock ended it
    assert episode["end_reason"] == "timeout" and len(episode["raw_score_trace"]) >= 1
    assert min(episode["raw_score_trace"]) > 0
    raw = np.array(episode["raw_score_trace"])
    inference = np.array(column(ds, C.inference_column()))
    np.testing.assert_allclose(column(ds, C.raw_score_column()), raw[inference - 1], rtol=1e-6)
    recorded_actions_are_the_robots(ds, steps)


@pytest.mark.slow
def test_episodic_alarm_ends_the_episode_at_its_first_frame(checkpoint, site, tmp_path):
    proc = subprocess.run(
        command(checkpoint, tmp_path, "--strategy.type=episodic", "--dataset.episode_time_s=60", "--monitor", "pfd",
                "--monitor.threshold=0", "--monitor.terminate_on_alarm=true"),
        capture_output=True, text=True, env=environment(site, tmp_path), timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    ds, steps, record = load(tmp_path)
    assert ds.num_frames == 1 and column(ds, C.END_REASON) == ["alarm"]  # every u > 0: the first frame alarms
    assert column(ds, C.alarm_column()) == [True] and len(steps) == 1
    (episode,) = record["episodes"]
    assert (episode["alarm_frame"], episode["first_alarm"], episode["end_reason"]) == (0, 1, "alarm")
    recorded_actions_are_the_robots(ds, steps)


def _leader_action():
    """The plugin's ``LEADER_ACTION``, read from its source (importing it would register its types here)."""
    import ast

    tree = ast.parse((THIRD_PARTY / PLUGIN / "__init__.py").read_text())
    (value,) = [n.value for n in tree.body if isinstance(n, ast.Assign) and n.targets[0].id == "LEADER_ACTION"]
    return np.array(ast.literal_eval(value), dtype=np.float32)


@pytest.mark.slow
def test_dagger_alarm_hands_over_to_the_third_party_teleoperator(checkpoint, site, tmp_path):
    cmd = command(checkpoint, tmp_path, "--strategy.type=dagger", "--strategy.record_autonomous=true",
                  "--strategy.smooth_handover=false", "--teleop.type=pfd_test_leader", "--dataset.episode_time_s=600",
                  "--monitor", "pfd", "--monitor.threshold=0", "--monitor.terminate_on_alarm=true")
    master, slave = pty.openpty()  # lerobot reads DAgger's keys (Esc: stop) from its terminal without a display
    proc = subprocess.Popen(cmd, stdin=slave, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=environment(site, tmp_path))
    os.close(slave)
    out = _Lines(proc.stdout)
    stop_after_corrections(proc, out, master, tmp_path / "robot.jsonl", 8)
    ds, steps, record = load(tmp_path)
    flags = [bool(ds[i]["intervention"]) for i in range(ds.num_frames)]
    # frame 0 is the policy's (its first inference alarms); the leader drives every recorded frame after it
    assert flags[0] is False and all(flags[1:]) and len(flags) >= 4
    assert set(column(ds, C.END_REASON)) == {"hand-over"}
    (episode,) = record["episodes"]
    assert (episode["handover_frame"], episode["first_alarm"], episode["end_reason"]) == (0, 1, "hand-over")
    actions = np.stack([ds[i]["action"].numpy() for i in range(1, ds.num_frames)])
    np.testing.assert_array_equal(actions, np.broadcast_to(_leader_action(), actions.shape))
    # the robot's steps: the policy's one, one paused tick holding its action (not recorded), the leader's
    assert len(steps) == ds.num_frames + 1
    assert steps[1]["action"] == steps[0]["action"]
