"""The docstring examples run as doctests on the tiny SmolVLA, and none is skipped."""

import doctest
import importlib
import pkgutil

import pytest
import torch
from conftest import _observation, _policy_batch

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
    from pfd_gym.policies import make_policy_from_config, make_processors, tiny_smolvla_config

    torch.manual_seed(0)
    config = tiny_smolvla_config()
    policy = make_policy_from_config(config)
    pre, _ = make_processors(config)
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


def test_the_readme_wrapper_example_runs(tmp_path, monkeypatch):
    """The README's Python block, as a newcomer would paste it (from any directory)."""
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", readme, flags=re.S)
    assert len(blocks) == 1 and "PFDMonitorWrapper" in blocks[0]
    monkeypatch.chdir(tmp_path)
    torch.manual_seed(0)
    namespace: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)
    assert namespace["info"]["pfd_episode"]["max_score"] > 0
