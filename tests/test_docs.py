"""The docstring examples run as doctests on the tiny SmolVLA, and the README's examples run as written."""

import doctest
import importlib
import pkgutil

import pytest
import torch
from conftest import _observation, _policy_batch, tiny_smolvla_and_preprocessor

import pfd_gym


def _modules():
    names = []
    for info in pkgutil.walk_packages(pfd_gym.__path__, "pfd_gym."):
        if info.name.endswith("__main__"):  # running it is the command line itself
            continue
        module = importlib.import_module(info.name)
        if any(t.examples for t in doctest.DocTestFinder().find(module)):
            names.append(info.name)
    return names


@pytest.fixture(scope="module")
def globs():
    """What the examples call ``policy``, ``preprocessor``, ``batch`` and ``reference``."""
    from pfd_gym.monitors import InputRecorder as Recorder
    from pfd_gym.monitors import ReferenceSet

    policy, pre = tiny_smolvla_and_preprocessor()
    batch = _policy_batch(pre, _observation(1))
    recorder = Recorder(policy)
    rollouts = []
    for r in range(2):
        recorder.reset(seed=r)
        for t in range(3):
            recorder.predict(_policy_batch(pre, _observation(1, seed=10 * r + t)))
        rollouts.append(recorder.finish(success=True))
    return {"policy": policy, "preprocessor": pre, "batch": batch, "reference": ReferenceSet(rollouts)}


MODULES = _modules()


def test_the_examples_are_found():
    assert {"pfd_gym.monitors.pfd", "pfd_gym.wrapper.single", "pfd_gym.wrapper.vector", "pfd_gym.scoring"} <= set(MODULES)


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples_run(name, globs):
    module = importlib.import_module(name)
    tests = doctest.DocTestFinder().find(module, globs=dict(vars(module)))
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    for test in tests:
        skipped = [ex.source for ex in test.examples if ex.options.get(doctest.SKIP)]
        assert not skipped, f"{test.name} skips {skipped}"
        test.globs.update(globs)
        runner.run(test)
    result = runner.summarize(verbose=False)
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples failed in {name}"


def _readme_blocks(language: str) -> list[str]:
    """The README's fenced code blocks in ``language``."""
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    return re.findall(rf"```{language}\n(.*?)```", readme, flags=re.S)


def test_the_readme_wrapper_example_runs(tmp_path, monkeypatch):
    """The README's Python block, as a newcomer would paste it (from any directory)."""
    blocks = _readme_blocks("python")
    assert len(blocks) == 1 and "PFDMonitorWrapper" in blocks[0]
    monkeypatch.chdir(tmp_path)
    torch.manual_seed(0)
    namespace: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)
    assert namespace["info"]["pfd_episode"]["max_score"] > 0


def _readme_lerobot_commands() -> dict[str, list[str]]:
    """The README's `lerobot-eval` and `lerobot-rollout` commands, as argument lists."""
    import shlex

    blocks = [b for b in _readme_blocks("bash") if "lerobot-eval " in b]
    assert len(blocks) == 1, "the README has one bash block with the lerobot commands"
    lines = blocks[0].replace("\\\n", " ").splitlines()
    commands = {}
    for line in lines:
        args = shlex.split(line)
        if args and args[0] in ("lerobot-eval", "lerobot-rollout"):
            commands[args[0]] = args
    assert set(commands) == {"lerobot-eval", "lerobot-rollout"}
    return commands


def _shortened(args: list[str], values: dict[str, str], drop: tuple[str, ...] = ()) -> list[str]:
    """``args`` with the given ``--key=value`` options replaced (or added) and ``drop`` removed."""
    out = [a for a in args if a.split("=", 1)[0] not in values and a.split("=", 1)[0] not in drop]
    return out + [f"{k}={v}" for k, v in values.items()]


@pytest.mark.slow
def test_the_readme_lerobot_commands_run_from_a_directory_outside_the_repository(tmp_path):
    """The README's two lerobot commands, every flag as printed, with shorter episodes, run in tmp_path.

    The README's `lerobot-eval` reads the calibration record its text tells how to make first; here a
    fixed threshold stands in for it, so the command runs on its own.
    """
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    bin_dir = Path(sys.executable).parent
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_LEROBOT_HOME=str(tmp_path / "hf_lerobot"),
               PATH=f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}")
    commands = _readme_lerobot_commands()

    evaluate = _shortened(commands["lerobot-eval"], {
        "--eval.n_episodes": "1", "--eval.batch_size": "1", "--env.episode_length": "6",
        "--output_dir": str(tmp_path / "eval"), "--monitor.threshold": "0.01"}, drop=("--monitor.calibration",))
    proc = subprocess.run(evaluate, cwd=tmp_path, capture_output=True, text=True, env=env, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    section = info["monitor"]["overall"]["pfd"]
    assert section["num_failures"] + section["num_successes"] == 4  # mw4: one episode per task

    rollout = _shortened(commands["lerobot-rollout"], {
        "--dataset.num_episodes": "1", "--robot.episode_length": "6", "--dataset.root": str(tmp_path / "rollout"),
        "--robot.calibration_dir": str(tmp_path / "calibration")})
    proc = subprocess.run(rollout, cwd=tmp_path, capture_output=True, text=True, env=env, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset("local/rollout_mw", root=tmp_path / "rollout")
    assert ds.num_episodes == 1 and ds.num_frames == 6
    from pfd_gym.data import columns

    assert set(columns.monitor_features("pfd")) <= set(ds.features), sorted(ds.features)
