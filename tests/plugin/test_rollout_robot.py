"""The Meta-World robot and expert teleoperator for lerobot, in process and through the real `lerobot-rollout`."""

import json
import os
import pty
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import pfd_gym.envs  # noqa: F401  (sets MUJOCO_GL before anything imports mujoco)

LEROBOT_ROLLOUT = shutil.which("lerobot-rollout", path=str(Path(sys.executable).parent))


def make_robot(tmp_path, **kw):
    from lerobot_env_pfd_gym.robot import MetaWorldRobot, MetaWorldRobotConfig

    kw.setdefault("calibration_dir", tmp_path / "calibration")
    return MetaWorldRobot(MetaWorldRobotConfig(**kw))


def test_robot_features_steps_and_resets_the_env_with_consecutive_seeds(tmp_path):
    from lerobot_env_pfd_gym.robot import ACTION_KEYS, STATE_KEYS

    log = tmp_path / "log.jsonl"
    robot = make_robot(tmp_path, episode_length=3, seed=7, image_size=32, log_path=log, id="r1")
    assert robot.observation_features == {**{k: float for k in STATE_KEYS}, "image": (32, 32, 3)}
    assert list(robot.action_features) == list(ACTION_KEYS)
    robot.connect()
    try:
        ref = pfd_gym.envs.MetaWorldShiftEnv(task="drawer-open-v3", image_size=32, max_episode_steps=3)
        ref_obs, _ = ref.reset(seed=7)
        obs = robot.get_observation()
        assert obs["image"].shape == (32, 32, 3) and obs["image"].dtype == np.uint8
        np.testing.assert_array_equal(obs["image"], ref_obs["pixels"])
        assert [obs[k] for k in STATE_KEYS] == pytest.approx(ref_obs["agent_pos"].tolist())
        action = {"x.vel": 0.5, "y.vel": -2.0, "z.vel": 0.0, "gripper.vel": 1.0}
        sent = robot.send_action(action)
        assert sent["y.vel"] == -1.0  # clipped as the env clips
        ref_obs, *_ = ref.step(np.array([0.5, -1.0, 0.0, 1.0], dtype=np.float32))
        np.testing.assert_array_equal(robot.get_observation()["image"], ref_obs["pixels"])
        np.testing.assert_allclose(robot.privileged_state(), ref.get_state())
        robot.send_action(action)
        robot.send_action(action)  # third step: the time limit ends the env episode
        assert robot.episode_done and robot.finished_episodes[-1]["reason"] == "time_limit"
        robot.send_action(action)  # ignored: the episode is over
        assert robot.step_index == 3
        robot.get_observation()  # resets with the next seed
        assert (robot.episode_index, robot.episode_seed, robot.step_index) == (1, 8, 0)
        # the start-pose command lerobot sends between episodes ends a started episode and does not step
        robot.send_action(action)
        robot.send_action({k: 0.0 for k in STATE_KEYS})
        assert robot.finished_episodes[-1] == {
            "event": "episode_end", "episode": 1, "seed": 8, "steps": 1, "success": False, "reason": "returned_to_start"
        }
        ref.close()
    finally:
        robot.disconnect()
    lines = [json.loads(x) for x in log.read_text().splitlines()]
    assert [x["event"] for x in lines] == ["reset", "step", "step", "step", "episode_end", "reset", "step", "episode_end"]
    assert lines[3]["truncated"] and lines[1]["action"] == [0.5, -1.0, 0.0, 1.0] and len(lines[1]["state"]) == 39


def test_expert_teleoperator_plays_the_scripted_expert_on_the_robot_state(tmp_path):
    from lerobot_env_pfd_gym.robot import get_robot
    from lerobot_env_pfd_gym.teleoperator import MetaWorldExpert, MetaWorldExpertConfig

    robot = make_robot(tmp_path, task="button-press-topdown-v3", episode_length=200, image_size=32, id="mw")
    robot.connect()
    try:
        assert get_robot("mw") is robot and get_robot() is robot
        teleop = MetaWorldExpert(MetaWorldExpertConfig(robot_id="mw", calibration_dir=tmp_path / "t"))
        teleop.connect()
        assert teleop.feedback_features == {} and list(teleop.action_features) == list(robot.action_features)
        expert = pfd_gym.envs.make_expert("button-press-topdown-v3")
        for _ in range(200):
            robot.get_observation()
            want = np.clip(expert.get_action(robot.privileged_state()), -1, 1)
            got = teleop.get_action()
            np.testing.assert_allclose(list(got.values()), want, atol=1e-6)
            robot.send_action(got)
            if robot.episode_done:
                break
        assert robot.finished_episodes and robot.finished_episodes[0]["success"]  # the expert presses the button
        teleop.disconnect()
    finally:
        robot.disconnect()
    with pytest.raises(RuntimeError, match="no connected metaworld robot"):
        get_robot("mw")


def test_bad_robot_settings_are_refused(tmp_path):
    with pytest.raises(ValueError, match="unknown task"):
        make_robot(tmp_path, task="drawer-open")
    with pytest.raises(ValueError, match="unknown shift"):
        make_robot(tmp_path, shift="colour")


# ---------------------------------------------------------------- the real lerobot-rollout


def rollout_cmd(checkpoint, tmp_path, *extra):
    return [
        LEROBOT_ROLLOUT, f"--policy.path={checkpoint}", "--policy.device=cpu", "--robot.type=metaworld",
        "--robot.task=drawer-open-v3", "--robot.seed=100", f"--robot.calibration_dir={tmp_path / 'calibration'}",
        f"--robot.log_path={tmp_path / 'robot.jsonl'}", "--dataset.repo_id=local/rollout_mw",
        f"--dataset.root={tmp_path / 'ds'}", "--dataset.single_task=open the drawer", "--dataset.push_to_hub=false",
        "--dataset.video=false", "--dataset.fps=30", "--fps=30", "--play_sounds=false",
        "--return_to_initial_position=false", *extra,
    ]


def rollout_env(tmp_path):
    return dict(os.environ, HF_HUB_OFFLINE="1", HF_LEROBOT_HOME=str(tmp_path / "hf_lerobot"))


def load(tmp_path):
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset("local/rollout_mw", root=tmp_path / "ds")
    log = [json.loads(x) for x in (tmp_path / "robot.jsonl").read_text().splitlines()]
    return ds, log


@pytest.mark.slow
def test_lerobot_rollout_episodic_records_one_env_episode_per_dataset_episode(checkpoint, tmp_path):
    cmd = rollout_cmd(
        checkpoint, tmp_path, "--strategy.type=episodic", "--robot.episode_length=12", "--dataset.num_episodes=2",
        "--dataset.episode_time_s=300", "--dataset.reset_time_s=0",
    )
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=rollout_env(tmp_path), timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    print(f"lerobot-rollout episodic, 2 x 12 steps: {time.perf_counter() - t0:.1f} s")
    ds, log = load(tmp_path)
    assert ds.num_episodes == 2 and ds.num_frames == 24
    assert ds.features["observation.state"]["names"] == ["hand_x.pos", "hand_y.pos", "hand_z.pos", "gripper.pos"]
    assert ds.features["action"]["names"] == ["x.vel", "y.vel", "z.vel", "gripper.vel"]
    assert ds.features["observation.images.image"]["shape"] == (64, 64, 3)
    assert ds.meta.robot_type == "metaworld"
    episodes = [int(e) for e in ds.hf_dataset["episode_index"]]
    assert episodes == [0] * 12 + [1] * 12
    ends = [x for x in log if x["event"] == "episode_end"]
    assert [(e["seed"], e["steps"], e["reason"]) for e in ends] == [(100, 12, "time_limit"), (101, 12, "time_limit")]
    # frame i of the dataset is step i of the robot: same state, and the policy's action (the robot clips it)
    steps = [x for x in log if x["event"] == "step"]
    states = np.stack([ds[i]["observation.state"].numpy() for i in range(24)])
    actions = np.stack([ds[i]["action"].numpy() for i in range(24)])
    np.testing.assert_array_equal(states, np.array([s["state"][:4] for s in steps], dtype=np.float32))
    np.testing.assert_allclose(np.clip(actions, -1, 1), [s["action"] for s in steps], atol=1e-6)
    image = ds[0]["observation.images.image"]
    assert image.shape == (3, 64, 64) and float(image.max()) <= 1.0


class _Lines:
    """Collects a subprocess's output lines on a thread, so the test can wait for one."""

    def __init__(self, stream):
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream):
        for line in stream:
            self.lines.append(line)

    def wait_for(self, text, proc, timeout=240):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if any(text in x for x in self.lines):
                return
            if proc.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"never saw {text!r}; output tail:\n{''.join(self.lines[-40:])}")


def _steps(path):
    if not path.exists():
        return 0
    return sum('"event": "step"' in x for x in path.read_text().splitlines())


def _wait_steps(path, n, proc, timeout=240):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        if _steps(path) >= n:
            return
        time.sleep(0.05)
    raise AssertionError(f"the robot never reached {n} steps (at {_steps(path)})")


@pytest.mark.slow
def test_lerobot_rollout_dagger_hands_over_to_the_expert_and_marks_the_interventions(checkpoint, tmp_path):
    """DAgger's hand-over keys (space: pause, tab: correct, Esc: stop) typed into a pseudo-terminal.

    lerobot-rollout 0.6.1 reads them from its stdin when it is a TTY and no display is present.
    """
    cmd = rollout_cmd(
        checkpoint, tmp_path, "--strategy.type=dagger", "--strategy.record_autonomous=true",
        "--strategy.smooth_handover=false", "--teleop.type=metaworld_expert", "--robot.episode_length=200",
        "--dataset.num_episodes=1",
    )
    env = rollout_env(tmp_path)
    env.pop("DISPLAY", None), env.pop("WAYLAND_DISPLAY", None)
    master, slave = pty.openpty()
    proc = subprocess.Popen(cmd, stdin=slave, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    os.close(slave)
    out = _Lines(proc.stdout)
    log_path = tmp_path / "robot.jsonl"
    try:
        out.wait_for("Using terminal keyboard input", proc)
        _wait_steps(log_path, 6, proc)
        os.write(master, b" ")
        out.wait_for("autonomous -> paused", proc)
        os.write(master, b"\t")
        out.wait_for("paused -> correcting", proc)
        n = _steps(log_path)
        _wait_steps(log_path, n + 8, proc)
        os.write(master, b"\x1b")
        proc.wait(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
        os.close(master)
    assert proc.returncode == 0, "".join(out.lines[-40:])
    ds, log = load(tmp_path)
    assert ds.num_episodes == 1
    flags = [bool(ds[i]["intervention"]) for i in range(ds.num_frames)]
    first = flags.index(True)
    print(f"lerobot-rollout dagger: {ds.num_frames} frames, {sum(flags)} interventions from frame {first}")
    assert first >= 6 and not any(flags[:first]) and all(flags[first:]) and sum(flags) >= 8
    # every intervention frame's action is the expert's on the robot's state at that step
    expert = pfd_gym.envs.make_expert("drawer-open-v3")
    by_state = {tuple(np.float32(x["state"][:4])): x for x in log if x["event"] == "step"}
    for i in range(first, ds.num_frames):
        step = by_state[tuple(ds[i]["observation.state"].numpy())]
        want = np.clip(expert.get_action(np.array(step["state"])), -1, 1)
        np.testing.assert_allclose(ds[i]["action"].numpy(), want, atol=1e-6)
        np.testing.assert_allclose(step["action"], want, atol=1e-6)
