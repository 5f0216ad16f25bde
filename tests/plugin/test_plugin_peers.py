"""The deep ensemble and the learned detector by name in lerobot-eval and lerobot-rollout (issue 27, point 4).

Fast: the options, the members a run loads, the learned detector's split as the plugin's session keeps it.
Slow: the real ``lerobot-eval`` console script on the shipped ``smolvla_mw4``: a labelled set recorded on two
tasks, the learned detector fitted on it and scoring a third; the ensemble with the shipped members; both act
as the unmonitored policy does.
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from conftest import _observation, _policy_batch, tiny_smolvla_and_preprocessor
from lerobot_env_pfd_gym.options import MonitorConfig, parse_monitor_args, split_monitor_args
from lerobot_env_pfd_gym.rollout_hooks import check_options
from lerobot_env_pfd_gym.session import LABELLED_FILE, MonitorSession, load_members, shipped_policy_name

from pfd_gym.monitors import InputRecorder, weights_fingerprint
from pfd_gym.monitors.reference import load_rollouts, save_rollouts
from pfd_gym.policies.checkpoints import (
    ensemble_member_dir,
    ensemble_members,
    load_reference_policy,
    reference_policy_dir,
)

LEROBOT_EVAL = shutil.which("lerobot-eval", path=str(Path(sys.executable).parent))


@pytest.mark.parametrize("prog", ["lerobot-eval", "lerobot-rollout"])
@pytest.mark.parametrize("args, message", [
    (["--monitor", "pfd", "--monitor.members=a,b"], "--monitor.members is the ensemble's option"),
    (["--monitor", "pfd", "--monitor.labelled=d"], "--monitor.labelled is the learned detector's option"),
    (["--monitor", "learned"], "give --monitor.labelled=<dir> (make one with --monitor.record_labelled=<dir>"),
    (["--monitor", "learned", "--monitor.labelled=d", "--monitor.baseline=index"], "run learned without"),
    (["--monitor", "pfd", "--monitor.record_labelled=d", "--monitor.terminate_on_alarm", "--monitor.threshold=1"],
     "cannot act with --monitor.record_labelled: recording a labelled set"),
])
def test_options_that_do_not_apply_are_refused_with_what_to_do(prog, args, message, capsys):
    with pytest.raises(SystemExit) as err:
        parse_monitor_args(split_monitor_args(args)[0], prog=prog)
    assert err.value.code == 2 and message in capsys.readouterr().err


def test_the_lists_parse_and_lerobot_rollout_refuses_to_record_a_labelled_set(capsys):
    cfg = parse_monitor_args(split_monitor_args(["--monitor", "learned", "--monitor.labelled=d",
                                                 "--monitor.heldout_tasks=a, b"])[0])
    assert cfg.names == ["learned"] and cfg.heldout_list == ["a", "b"]
    cfg = parse_monitor_args(split_monitor_args(["--monitor=ensemble", "--monitor.members=x/seed_1,/d"])[0])
    assert cfg.member_list == ["x/seed_1", "/d"]
    with pytest.raises(SystemExit):
        check_options(MonitorConfig(type="pfd", record_labelled="d"))
    assert "lerobot-eval --monitor.record_labelled=<dir>" in capsys.readouterr().err


def test_an_ensemble_without_members_names_the_shipped_ones():
    policy, _ = tiny_smolvla_and_preprocessor()
    with pytest.raises(ValueError, match=r"--monitor.members=<checkpoint dir>.*smolvla_mw4/seed_\d+.*"
                                         r"--policy.path=smolvla_mw4"):
        MonitorSession(MonitorConfig(type="ensemble")).build("ensemble", policy)
    with pytest.raises(ValueError, match="unknown ensemble member 'nope'"):
        MonitorSession(MonitorConfig(type="ensemble", members="nope")).build("ensemble", policy)


def test_the_shipped_policy_loads_its_shipped_members_by_default():
    shipped = reference_policy_dir("smolvla_mw4")
    assert shipped_policy_name(SimpleNamespace(config=SimpleNamespace(pretrained_path=str(shipped)))) == "smolvla_mw4"
    assert shipped_policy_name(SimpleNamespace(config=SimpleNamespace(pretrained_path=None))) is None
    policy = load_reference_policy("smolvla_mw4")[0]
    policy.config.pretrained_path = shipped  # as lerobot's make_policy sets it from --policy.path
    names = ensemble_members("smolvla_mw4")
    state = torch.get_rng_state()
    members = load_members([], policy)
    # building the members draws nothing from the generator the policy's noise comes from
    assert torch.equal(torch.get_rng_state(), state)
    assert len(members) == len(names) >= 4 and all(not m.training for m in members)
    assert [weights_fingerprint(m) for m in members] == [
        weights_fingerprint(load_reference_policy(ensemble_member_dir(n))[0]) for n in names]


TASKS = ("task_a", "task_b", "task_c")


def _labelled_set(policy, pre, directory, offset=0):
    """4 rollouts of each of three tasks, two of them failed, as a run writes them (``offset``: other scenes)."""
    recorder = InputRecorder(policy)
    rollouts = []
    for j, task in enumerate(TASKS):
        for r in range(4):
            recorder.reset(seed=10 * j + r)
            for t in range(2):
                recorder.predict(_policy_batch(pre, _observation(1, seed=offset + 100 * j + 10 * r + t)))
            rollouts.append(recorder.finish(success=r % 2 == 0, task=task))
    save_rollouts(rollouts, directory / LABELLED_FILE)
    return directory


@pytest.fixture(scope="module")
def labelled(tmp_path_factory):
    """A tiny SmolVLA's labelled set: 4 rollouts of each of three tasks, two of them failed, as a run writes it."""
    policy, pre = tiny_smolvla_and_preprocessor()
    return policy, _labelled_set(policy, pre, tmp_path_factory.mktemp("labelled"))


def test_a_learned_detectors_record_is_refused_for_a_labelled_set_with_the_same_tasks_and_other_episodes(
        labelled, tmp_path):
    from pfd_gym.calibration import CalibrationRecord

    policy, directory = labelled
    session = MonitorSession(MonitorConfig(type="learned", labelled=str(directory), heldout_tasks="task_c"))
    (monitor,) = session.monitors(policy).values()
    record = CalibrationRecord.from_scores(range(1, 20), 0.05, session.calibration_settings(monitor))
    path = record.save(tmp_path / "cal.json")
    again = MonitorSession(MonitorConfig(type="learned", labelled=str(directory), heldout_tasks="task_c",
                                         calibration=str(path)))
    assert again.monitors(policy) and again.threshold == 19
    _, pre = tiny_smolvla_and_preprocessor()
    other = _labelled_set(policy, pre, tmp_path / "other", offset=5000)
    refused = MonitorSession(MonitorConfig(type="learned", labelled=str(other), heldout_tasks="task_c",
                                           calibration=str(path)))
    with pytest.raises(ValueError, match="made with a learned fitted on other data"):
        refused.monitors(policy)  # the same training tasks (task_a, task_b), other episodes


def test_the_learned_detector_never_trains_on_the_evaluated_or_held_out_tasks(labelled):
    policy, directory = labelled
    session = MonitorSession(MonitorConfig(type="learned", labelled=str(directory)))
    session.evaluated_tasks = ["task_c"]  # what lerobot-eval's --env.task names
    (monitor,) = session.monitors(policy).values()
    assert monitor.heldout_tasks == ("task_c",) and monitor.train_tasks_ == ["task_a", "task_b"]
    assert session.calibration_settings(monitor)["train_tasks"] == ["task_a", "task_b"]
    session.check_task("task_c")  # held out: scored
    with pytest.raises(ValueError, match=r"trained on episodes of 'task_a'.*--monitor.heldout_tasks=task_a"):
        session.check_task("task_a")  # a task an env config did not name, met while the run goes on
    both = MonitorSession(MonitorConfig(type="learned", labelled=str(directory), heldout_tasks="task_b"))
    both.evaluated_tasks = ["task_c"]
    assert both.monitors(policy)["learned"].train_tasks_ == ["task_a"]


def test_a_labelled_set_with_nothing_left_to_train_on_says_what_it_holds(labelled, tmp_path):
    policy, directory = labelled
    session = MonitorSession(MonitorConfig(type="learned", labelled=str(directory), heldout_tasks="task_a,task_b"))
    session.evaluated_tasks = ["task_c"]
    with pytest.raises(ValueError, match=r"got only nothing \(its tasks: task_a, task_b, task_c; held out: "
                                         r"task_a, task_b, task_c\)"):
        session.monitors(policy)
    with pytest.raises(FileNotFoundError, match="--monitor.record_labelled=<dir>"):
        MonitorSession(MonitorConfig(type="learned", labelled=str(tmp_path))).monitors(policy)


# ---------------------------------------------------------------- slow: the real lerobot-eval console script
def lerobot_eval(out, *extra, task="window-open-v3", length=30, episodes=2):
    cmd = [
        LEROBOT_EVAL, "--policy.path=smolvla_mw4", "--policy.device=cpu", "--env.type=metaworld_shift",
        f"--env.task={task}", "--env.shift=pos", f"--env.episode_length={length}", f"--eval.n_episodes={episodes}",
        f"--eval.batch_size={episodes}", "--eval.use_async_envs=false", "--seed=1000", f"--output_dir={out}", *extra,
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, HF_HUB_OFFLINE="1"), timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads((out / "eval_info.json").read_text()), out


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    return lerobot_eval(tmp_path_factory.mktemp("plain") / "eval")[0]


def _episodes(out) -> list[dict]:
    return json.loads((out / "monitor_traces.json").read_text())["episodes"]


def _same_episodes(info, plain):
    for key in ("sum_rewards", "max_rewards", "successes"):
        assert info["per_task"][0]["metrics"][key] == plain["per_task"][0]["metrics"][key], key


@pytest.fixture(scope="module")
def recorded_set(tmp_path_factory):
    """A labelled set recorded by lerobot-eval on two tasks under `pos` at 60 steps (seed 1000): one success
    among eight episodes, the rest failures."""
    root = tmp_path_factory.mktemp("labelled_run")
    _, out = lerobot_eval(root / "record", "--monitor", "pfd", "--monitor.num_variants=2",
                          f"--monitor.record_labelled={root / 'set'}",
                          task="drawer-open-v3,button-press-topdown-v3", length=60, episodes=4)
    return root / "set", _episodes(out)


@pytest.mark.slow
def test_lerobot_eval_records_a_labelled_set_and_the_learned_detector_scores_a_task_it_never_saw(
        plain, recorded_set, tmp_path):
    directory, traces = recorded_set
    rollouts = load_rollouts(directory / LABELLED_FILE)
    assert [(r.meta["task"], r.success, r.seed) for r in rollouts] == [(e["task"], e["success"], e["seed"]) for e in traces]
    assert {r.meta["task"] for r in rollouts} == {"drawer-open-v3", "button-press-topdown-v3"}
    assert {r.success for r in rollouts} == {True, False}
    assert [len(r.inferences) for r in rollouts] == [len(e["monitors"]["pfd"]["raw"]) for e in traces]

    info, out = lerobot_eval(tmp_path / "learned", "--monitor", "learned", f"--monitor.labelled={directory}")
    settings = info["monitor"]["overall"]["learned"]["settings"]
    assert settings["heldout_tasks"] == ["window-open-v3"]  # the task --env.task evaluates
    assert settings["train_tasks"] == ["button-press-topdown-v3", "drawer-open-v3"]
    raw = [np.asarray(e["monitors"]["learned"]["raw"]) for e in _episodes(out)]
    assert all(len(u) == 6 and ((u >= 0) & (u <= 1)).all() for u in raw)  # 30 steps, 5 actions per inference; P(failure)
    _same_episodes(info, plain)


@pytest.mark.slow
def test_lerobot_rollout_learned_holds_out_the_robots_task_and_writes_its_scores(recorded_set, tmp_path):
    from lerobot.datasets import LeRobotDataset
    from test_rollout_robot import rollout_cmd, rollout_env

    from pfd_gym.data import columns as C

    directory, _ = recorded_set
    cmd = [a.replace("--robot.task=drawer-open-v3", "--robot.task=window-open-v3")
           for a in rollout_cmd("smolvla_mw4", tmp_path)]
    cmd += ["--strategy.type=episodic", "--robot.episode_length=20", "--dataset.num_episodes=1",
            "--dataset.episode_time_s=600", "--dataset.reset_time_s=0", "--monitor", "learned",
            f"--monitor.labelled={directory}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=rollout_env(tmp_path), timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    record = json.loads((tmp_path / "ds" / "pfd_rollout.json").read_text())
    settings = record["settings"]["learned"]
    assert settings["heldout_tasks"] == ["window-open-v3"] and "window-open-v3" not in settings["train_tasks"]
    ds = LeRobotDataset("local/rollout_mw", root=tmp_path / "ds")
    raw = np.asarray([v.item() for v in ds.hf_dataset[C.raw_score_column("learned")]])
    assert ds.num_frames == 20 and ((raw >= 0) & (raw <= 1)).all()
    np.testing.assert_allclose(np.unique(raw), np.unique(record["episodes"][0]["raw_score_trace"]), rtol=1e-6)


@pytest.mark.slow
def test_lerobot_eval_ensemble_runs_the_shipped_members_by_default_also_asynchronously(plain, tmp_path):
    info, out = lerobot_eval(tmp_path / "ensemble", "--monitor", "ensemble")
    settings = info["monitor"]["overall"]["ensemble"]["settings"]
    expected = [weights_fingerprint(load_reference_policy(ensemble_member_dir(n))[0])
                for n in ensemble_members("smolvla_mw4")]
    assert settings["members"] == expected and len(expected) >= 4
    raw = [np.asarray(e["monitors"]["ensemble"]["raw"]) for e in _episodes(out)]
    assert all(len(u) == 6 and (u > 0).all() for u in raw)
    _same_episodes(info, plain)
    # off the critical path (the worker runs the members' passes): the same episodes and the same scores
    info, out = lerobot_eval(tmp_path / "async", "--monitor", "ensemble", "--monitor.async=true")
    assert [e["monitors"]["ensemble"]["raw"] for e in _episodes(out)] == [u.tolist() for u in raw]
    _same_episodes(info, plain)
