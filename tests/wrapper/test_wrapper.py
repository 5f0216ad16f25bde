import gc
import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import assert_same_weights, snapshot
from gymnasium import spaces
from gymnasium.vector import AutoresetMode

from pfd_gym import PFD, CalibrationRecord, PFDMonitorVectorWrapper, PFDMonitorWrapper
from pfd_gym.calibration import settings_for
from pfd_gym.policies import make_processors, to_policy_batch

KEYS = ("pfd_score", "pfd_raw_score", "pfd_alarm", "pfd_threshold", "pfd_inference", "pfd_terminated")


class BlinkEnv(gym.Env):
    """Not a manipulation env: a random picture and a 4-vector, episodes of fixed length."""

    metadata = {"render_modes": []}

    def __init__(self, length: int = 25):
        self.length = length
        self.observation_space = spaces.Dict(
            {
                "pixels": spaces.Box(0, 255, (64, 64, 3), np.uint8),
                "agent_pos": spaces.Box(-np.inf, np.inf, (4,), np.float32),
            }
        )
        self.action_space = spaces.Box(-np.inf, np.inf, (4,), np.float32)
        self.received: list[np.ndarray] = []

    def _obs(self):
        return {
            "pixels": self.np_random.integers(0, 256, (64, 64, 3), dtype=np.uint8),
            "agent_pos": self.np_random.normal(size=4).astype(np.float32),
        }

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {"episode_length": self.length}

    def step(self, action):
        self.received.append(np.array(action, copy=True))
        self.t += 1
        return self._obs(), 0.0, False, self.t >= self.length, {}


@pytest.fixture
def tiny(smolvla):
    policy, _ = smolvla
    pre, _ = make_processors(policy.config)
    before = snapshot(policy)
    yield policy, pre
    policy.reset()
    assert_same_weights(policy, before)
    assert "_get_action_chunk" not in vars(policy) and not hasattr(policy, "_pfd_tap")


def run_episode(env, policy, pre, seed=0, task="blink", max_steps=1000):
    torch.manual_seed(seed)
    policy.reset()
    obs, info = env.reset(seed=seed)
    infos = [info]
    for _ in range(max_steps):
        action = policy.select_action(to_policy_batch(obs, pre, task))
        obs, reward, terminated, truncated, info = env.step(action[0].numpy())
        infos.append(info)
        if terminated or truncated:
            return infos, terminated, truncated
    raise AssertionError("episode did not end")


def test_keys_present_and_finite_at_every_step_and_actions_unchanged(tiny):
    policy, pre = tiny
    plain = BlinkEnv()
    run_episode(plain, policy, pre)
    inner = BlinkEnv()
    env = PFDMonitorWrapper(inner, policy, PFD(policy, sigma=0.5), threshold=1.0)
    infos, terminated, truncated = run_episode(env, policy, pre)
    assert truncated and not terminated
    for info in infos:
        for key in KEYS:
            assert key in info
        assert math.isfinite(info["pfd_score"]) and math.isfinite(info["pfd_raw_score"])
    # 25 steps, a chunk of 10 actions per inference: inferences at steps 1, 11, 21
    assert [i["pfd_inference"] for i in infos[1:]] == [1] * 10 + [2] * 10 + [3] * 5
    episode = infos[-1]["pfd_episode"]
    assert len(episode["score_trace"]) == 3 and episode["max_score"] == max(episode["score_trace"])
    # U_t of the window: the first inference is u_1 / 5 (zero-padded start)
    assert episode["score_trace"][0] == pytest.approx(episode["raw_score_trace"][0] / 5)
    assert episode["first_alarm"] is None
    # the env received exactly what it receives without the wrapper
    assert len(inner.received) == len(plain.received) == 25
    for a, b in zip(inner.received, plain.received):
        np.testing.assert_array_equal(a, b)
    env.close()


def test_threshold_zero_terminates_at_the_first_inference(tiny):
    policy, pre = tiny
    env = PFDMonitorWrapper(BlinkEnv(), policy, PFD(policy, sigma=0.5), threshold=0.0, terminate_on_alarm=True)
    infos, terminated, truncated = run_episode(env, policy, pre)
    assert terminated and len(infos) == 2
    last = infos[-1]
    assert last["pfd_alarm"] and last["pfd_terminated"] and last["pfd_inference"] == 1
    assert last["pfd_episode"]["first_alarm"] == 1
    assert "is_success" not in last and "success" not in last
    env.close()


def test_threshold_infinity_never_terminates_and_no_threshold_warns_once(tiny):
    policy, pre = tiny
    env = PFDMonitorWrapper(BlinkEnv(), policy, PFD(policy, sigma=0.5), threshold=math.inf, terminate_on_alarm=True)
    infos, terminated, truncated = run_episode(env, policy, pre)
    assert truncated and not terminated and not any(i["pfd_alarm"] for i in infos)
    env.close()
    with pytest.warns(UserWarning, match="alarm never fires"):
        env = PFDMonitorWrapper(BlinkEnv(), policy, PFD(policy, sigma=0.5), terminate_on_alarm=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        infos, terminated, _ = run_episode(env, policy, pre)
    assert not terminated and infos[-1]["pfd_threshold"] == math.inf
    env.close()


def test_threshold_from_a_calibration_record(tiny, tmp_path):
    policy, pre = tiny
    monitor = PFD(policy, sigma=0.5)
    record = CalibrationRecord.from_scores(np.linspace(0, 1, 19), 0.05, settings_for(monitor, 5))
    path = record.save(tmp_path / "cal.json")
    env = PFDMonitorWrapper(BlinkEnv(), policy, monitor, threshold=str(path))
    assert env.threshold == 1.0
    env.close()
    with pytest.raises(ValueError, match="window: calibrated 5, now 3"):
        PFDMonitorWrapper(BlinkEnv(), policy, monitor, threshold=path, window=3)
    assert "_get_action_chunk" not in vars(policy)


def test_reset_starts_a_new_episode_with_new_factors(tiny):
    policy, pre = tiny
    monitor = PFD(policy, sigma=0.5)
    env = PFDMonitorWrapper(BlinkEnv(length=5), policy, monitor, threshold=1.0)
    run_episode(env, policy, pre, seed=3)
    assert monitor.episode == 3
    first = monitor.factors[monitor.target_names[0]].A.clone()
    env.reset()
    assert monitor.episode == 4 and not torch.equal(first, monitor.factors[monitor.target_names[0]].A)
    _, info = env.reset(seed=3)
    assert torch.equal(first, monitor.factors[monitor.target_names[0]].A) and info["pfd_inference"] == 0
    env.close()


def test_close_and_garbage_collection_give_the_policy_back(tiny):
    policy, pre = tiny
    methods = dict(vars(policy))
    env = PFDMonitorWrapper(BlinkEnv(length=3), policy, PFD(policy, sigma=0.5), threshold=1.0)
    assert "_get_action_chunk" in vars(policy)
    with pytest.raises(RuntimeError, match="already monitored"):
        PFDMonitorWrapper(BlinkEnv(), policy, PFD(policy, sigma=0.5), threshold=1.0)
    run_episode(env, policy, pre)
    env.close()
    assert vars(policy).keys() == methods.keys()
    env = PFDMonitorWrapper(BlinkEnv(length=3), policy, PFD(policy, sigma=0.5), threshold=1.0)
    del env
    gc.collect()
    assert vars(policy).keys() == methods.keys()


def test_single_wrapper_refuses_a_vector_env(tiny):
    policy, _ = tiny
    envs = gym.vector.SyncVectorEnv([lambda: BlinkEnv()] * 2)
    with pytest.raises(TypeError, match="PFDMonitorVectorWrapper"):
        PFDMonitorWrapper(envs, policy, PFD(policy, sigma=0.5), threshold=1.0)


def _vector_run(policy, pre, mode, steps, threshold=1.0, terminate=False):
    envs = gym.vector.SyncVectorEnv(
        [lambda: BlinkEnv(length=12), lambda: BlinkEnv(length=30)], autoreset_mode=mode
    )
    monitor = PFD(policy, sigma=0.5, seed=1)
    envs = PFDMonitorVectorWrapper(envs, policy, monitor, threshold=threshold, terminate_on_alarm=terminate)
    torch.manual_seed(0)
    policy.reset()
    obs, info = envs.reset(seed=0)
    records = [info]
    for _ in range(steps):
        action = policy.select_action(to_policy_batch(obs, pre, "blink"))
        obs, reward, terminated, truncated, info = envs.step(action.numpy())
        records.append(dict(info, terminated=terminated.copy(), truncated=truncated.copy()))
    return envs, monitor, records


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_vector_env_keeps_windows_apart_and_resets_the_right_one(tiny, mode):
    policy, pre = tiny
    envs, monitor, records = _vector_run(policy, pre, mode, steps=16)
    for info in records:
        for key in KEYS:
            assert info[key].shape == (2,) and info[f"_{key}"].all()
    # sub-env 0 ends at step 12; sub-env 1 goes on
    end = records[12]
    assert end["truncated"].tolist() == [True, False]
    assert end["_pfd_episode"].tolist() == [True, False] and end["pfd_episode"][1] is None
    assert len(end["pfd_episode"][0]["score_trace"]) == 2  # inferences at steps 1 and 11
    assert monitor.episodes[1] == 1  # entry 1 keeps its first episode (seed 0 + 1)
    assert monitor.episodes[0] not in (0, 1)  # entry 0 got a new one
    # sub-env 1's counter never restarts; sub-env 0's restarts in its new episode
    counts = np.array([info["pfd_inference"] for info in records[1:]])
    assert (np.diff(counts[:, 1]) >= 0).all() and counts[-1, 1] == 2
    restart = 13 if mode == AutoresetMode.NEXT_STEP else 12
    assert counts[restart, 0] <= 1 and counts[11, 0] == 2
    # the windows are apart: sub-env 1's trace is untouched by sub-env 0's reset
    trace_1 = [r["pfd_score"][1] for r in records[1:]]
    assert trace_1[12] == trace_1[11]
    envs.close()


def test_vector_terminate_on_alarm(tiny):
    policy, pre = tiny
    with pytest.raises(ValueError, match="SAME_STEP or DISABLED"):
        _vector_run(policy, pre, AutoresetMode.NEXT_STEP, steps=1, threshold=0.0, terminate=True)
    assert "_get_action_chunk" not in vars(policy)
    envs, _, records = _vector_run(policy, pre, AutoresetMode.SAME_STEP, steps=2, threshold=0.0, terminate=True)
    first = records[1]
    assert first["terminated"].all() and first["pfd_terminated"].all()
    assert first["_final_obs"].all() and first["pfd_episode"][0]["first_alarm"] == 1
    # final_info holds each alarmed sub-env's own last info, as the vector env's own ends do (an empty
    # one reads as success for every sub-env in lerobot 0.6.1's rollout)
    final = first["final_info"]
    assert first["_final_info"].all() and final["pfd_alarm"].tolist() == [True, True] and final["_pfd_alarm"].all()
    # both sub-envs started new episodes right away (no inference in them yet: the
    # policy's action queue still holds the chunk of step 1)
    assert records[2]["pfd_inference"].tolist() == [0, 0] and not records[2]["pfd_alarm"].any()
    envs.close()


class ActionLog(gym.Wrapper):
    """Keeps every action the inner env receives."""

    def __init__(self, env):
        super().__init__(env)
        self.received = []

    def step(self, action):
        self.received.append(np.array(action, copy=True))
        return self.env.step(action)


def test_metaworld_actions_identical_with_and_without_the_wrapper(tiny):
    import pfd_gym.envs  # noqa: F401  (registers the env)

    policy, pre = tiny
    runs = []
    for monitored in (False, True):
        log = ActionLog(gym.make("pfd_gym/MetaWorld-v0", task="drawer-open-v3", max_episode_steps=15))
        env = PFDMonitorWrapper(log, policy, PFD(policy, sigma=0.5), threshold=1.0) if monitored else log
        infos, _, truncated = run_episode(env, policy, pre, task="open the drawer")
        assert truncated
        if monitored:
            assert all(math.isfinite(i["pfd_score"]) for i in infos) and infos[-1]["pfd_inference"] == 2
        runs.append(log.received)
        env.close()
    assert len(runs[0]) == len(runs[1]) == 15
    for a, b in zip(*runs):
        np.testing.assert_array_equal(a, b)
