"""Faults during a monitored run: each is a clear error (on_error="stop") or an unscored inference
(on_error="continue"), and never a changed action or a changed weight."""

import errno
import json
import math
import subprocess
import warnings

import numpy as np
import pytest
import test_wrapper
import torch
from test_wrapper import BlinkEnv, run_episode

from pfd_gym import PFD, CalibrationRecord, PFDMonitorWrapper
from pfd_gym.calibration import CalibrationRecordError, settings_for
from pfd_gym.wrapper.tap import MonitorFault

tiny = test_wrapper.tiny  # the tiny SmolVLA fixture, whose weights are checked unchanged after each test


def _actions(policy, pre, **wrapper):
    """What the env received in one 25-step episode: unmonitored (wrapper=None) or through the wrapper."""
    inner = BlinkEnv()
    env = inner if wrapper.pop("plain", False) else PFDMonitorWrapper(inner, policy, **wrapper)
    try:
        infos, _, _ = run_episode(env, policy, pre)
    finally:
        env.close()
    return inner.received, infos


class FailOn:
    """Make the `n`-th call of ``obj.name`` (1-based, counted from now) raise, the others pass through."""

    def __init__(self, obj, name, n, error=RuntimeError("injected fault")):
        self.obj, self.name, self.n, self.error, self.calls = obj, name, n, error, 0
        self.original = getattr(obj, name)
        setattr(obj, name, self)

    def __call__(self, *args, **kwargs):
        self.calls += 1
        if self.calls == self.n:
            raise self.error
        return self.original(*args, **kwargs)

    def undo(self):
        setattr(self.obj, self.name, self.original)


def _failing_score(monitor, n):
    """The `n`-th inference's deferred score (the asynchronous worker's part) raises."""
    original = monitor.predict_split
    calls = [0]

    def predict_split(batch, noise=None):
        chunk, score = original(batch, noise)
        calls[0] += 1
        if calls[0] != n:
            return chunk, score

        def failing():
            raise RuntimeError("injected worker fault")

        return chunk, failing

    monitor.predict_split = predict_split


@pytest.mark.parametrize("asynchronous", [False, True])
def test_a_forward_that_raises_among_the_variants_is_an_unscored_inference_and_the_action_stays(tiny, asynchronous):
    """The perturbed pass of the second inference raises: that inference is unscored (NaN), the policy's own chunk
    is executed (the unmonitored run's actions, bit for bit), the later inferences are scored again."""
    policy, pre = tiny
    plain, _ = _actions(policy, pre, plain=True)
    monitor = PFD(policy, sigma=0.5)
    # the first call of each inference's perturbed pass is the one at layer 1 of the VLM (a target of PFD)
    layer = policy.model.vlm_with_expert.vlm.model.text_model.layers[1].mlp.down_proj
    calls = [0]

    def hook(module, args):
        if torch.is_grad_enabled() is False and args[0].shape[0] > 1:  # only the K-1 perturbed variants' batch
            calls[0] += 1
            if calls[0] == 2:
                raise RuntimeError("injected fault in a perturbed variant")

    handle = layer.register_forward_pre_hook(hook)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            received, infos = _actions(policy, pre, monitor=monitor, threshold=math.inf, on_error="continue",
                                       asynchronous=asynchronous)
    finally:
        handle.remove()
    assert calls[0] >= 3
    for a, b in zip(received, plain, strict=True):
        np.testing.assert_array_equal(a, b)
    episode = infos[-1]["pfd_episode"]
    raw = episode["raw_score_trace"]
    assert math.isnan(raw[1]) and all(math.isfinite(u) for i, u in enumerate(raw) if i != 1)
    assert math.isnan(episode["score_trace"][1]) and episode["max_score"] == max(episode["score_trace"][i]
                                                                                  for i in (0, 2))
    assert infos[-1]["pfd_unscored"] == 1 and not any(i["pfd_alarm"] for i in infos)


def test_on_error_stop_raises_a_monitor_fault_before_the_action_and_leaves_the_policy_as_it_was(tiny):
    policy, pre = tiny
    monitor = PFD(policy, sigma=0.5)
    fail = FailOn(monitor, "predict_prepared", 2)
    inner = BlinkEnv()
    env = PFDMonitorWrapper(inner, policy, monitor, threshold=math.inf)
    try:
        with pytest.raises(MonitorFault, match="pfd could not score this inference: injected fault .*on_error='continue'"):
            run_episode(env, policy, pre)
        assert len(inner.received) == 10  # the first chunk's 10 actions; the second chunk was never returned
    finally:
        fail.undo()
        env.close()


def test_an_exception_inside_the_asynchronous_worker(tiny):
    """stop: the worker's error comes out as a MonitorFault when its score is taken; continue: that inference is
    unscored, a warning is logged, and the actions are the unmonitored run's."""
    policy, pre = tiny
    plain, _ = _actions(policy, pre, plain=True)
    monitor = PFD(policy, sigma=0.5)
    _failing_score(monitor, 2)
    with pytest.raises(MonitorFault, match="worker failed on inference 2: RuntimeError\\('injected worker fault'\\)"):
        _actions(policy, pre, monitor=monitor, threshold=math.inf, asynchronous=True)
    monitor = PFD(policy, sigma=0.5)
    _failing_score(monitor, 2)
    received, infos = _actions(policy, pre, monitor=monitor, threshold=math.inf, asynchronous=True,
                               on_error="continue")
    for a, b in zip(received, plain, strict=True):
        np.testing.assert_array_equal(a, b)
    raw = infos[-1]["pfd_episode"]["raw_score_trace"]
    assert [math.isnan(u) for u in raw] == [False, True, False] and infos[-1]["pfd_unscored"] == 1


class NaNEnv(BlinkEnv):
    """BlinkEnv whose state is NaN from the 11th step on (a sensor that died)."""

    def _obs(self):
        obs = super()._obs()
        if getattr(self, "t", 0) >= 10:
            obs["agent_pos"][:] = np.nan
        return obs


def test_a_nan_observation_is_refused_or_unscored_and_the_policy_acts_on_it_as_without_the_monitor(tiny):
    policy, pre = tiny
    inner = NaNEnv()
    run_episode(inner, policy, pre)
    plain = inner.received
    inner = NaNEnv()
    env = PFDMonitorWrapper(inner, policy, PFD(policy, sigma=0.5), threshold=math.inf)
    with pytest.raises(MonitorFault, match="NaN or inf in observation.state"):
        run_episode(env, policy, pre)
    env.close()
    inner = NaNEnv()
    env = PFDMonitorWrapper(inner, policy, PFD(policy, sigma=0.5), threshold=math.inf, on_error="continue")
    infos, _, _ = run_episode(env, policy, pre)
    env.close()
    for a, b in zip(inner.received, plain, strict=True):
        np.testing.assert_array_equal(a, b)  # NaN where the unmonitored policy's actions are NaN
    raw = infos[-1]["pfd_episode"]["raw_score_trace"]
    assert math.isfinite(raw[0]) and all(math.isnan(u) for u in raw[1:])


def test_a_truncated_or_corrupted_calibration_record_is_refused_saying_so(tiny, tmp_path):
    policy, _ = tiny
    monitor = PFD(policy, sigma=0.5)
    path = CalibrationRecord.from_scores(np.linspace(0.1, 0.3, 19), 0.05, settings_for(monitor, 5)).save(
        tmp_path / "cal.json")
    good = path.read_text()
    assert CalibrationRecord.load(path).digest is not None
    path.write_text(good[: len(good) // 2])  # a write cut short
    with pytest.raises(CalibrationRecordError, match="truncated or corrupted .*not valid JSON.*--monitor.calibrate"):
        PFDMonitorWrapper(BlinkEnv(), policy, monitor, threshold=path)
    assert "_get_action_chunk" not in vars(policy)  # refused before the policy was touched
    data = json.loads(good)
    path.write_text(json.dumps({**data, "threshold": data["threshold"] * 0.5}))  # one number changed
    with pytest.raises(CalibrationRecordError, match="do not match its digest"):
        CalibrationRecord.load(path)
    path.write_text(json.dumps({**data, "threshold": data["threshold"] * 0.5, "digest": None}))
    with pytest.raises(CalibrationRecordError, match="not the conformal threshold of its own scores"):
        CalibrationRecord.load(path)
    path.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(CalibrationRecordError, match="corrupted"):
        CalibrationRecord.load(path)


@pytest.fixture
def full_disk(tmp_path):
    """A 3 MB filesystem of its own (tmpfs), as full as a disk gets; skipped where mounting is not allowed."""
    mount = tmp_path / "small"
    mount.mkdir()
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mount)], capture_output=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({proc.stderr.decode().strip()})")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], check=False)


def test_a_full_disk_while_recording_stops_with_the_error_and_keeps_the_finished_episodes(full_disk):
    """pfd-collect on a disk that fills up: an OSError ENOSPC stops it; the episodes saved before are recovered."""
    from test_collect import OPTIONS, TASK, tiny_loaded

    from pfd_gym.data.collect import collect
    from pfd_gym.data.durable import recover_dataset

    root = full_disk / "ds"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(OSError) as exc:
            collect(root, tiny_loaded(), [TASK], 50, max_episode_steps=30, monitor=OPTIONS, progress=False)
    assert exc.value.errno == errno.ENOSPC
    recovery = recover_dataset(root)
    assert recovery.episodes >= 1
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset("pfd_gym/ds", root=root)
    assert ds.num_episodes == recovery.episodes and ds.num_frames == 30 * recovery.episodes
