"""pfd-collect: a monitored tiny SmolVLA on a real Meta-World env writes a LeRobotDataset with the score columns."""

import json
import warnings

import numpy as np
import pytest
import torch

from pfd_gym.data import columns as C
from pfd_gym.data.collect import COLLECT_INFO, MonitorOptions, collect, collect_seed, inference_noise
from pfd_gym.seeds import COLLECT_SEED_BASE

TASK = "drawer-open-v3"
N_ACTION_STEPS = 2
#: a tiny PFD: 3 variants, large sigma (random weights), window 5
OPTIONS = MonitorOptions(sigma=0.5, num_variants=3, rank=8, seed=0, window=5)


def tiny_loaded(seed: int = 0, **overrides):
    """A tiny random-weight SmolVLA (2 denoising steps, chunks of 4, 2 executed) as a LoadedPolicy."""
    from pfd_gym.policies import make_policy_from_config, make_processors, tiny_smolvla_config
    from pfd_gym.policies.loading import LoadedPolicy

    params = dict(chunk_size=4, n_action_steps=N_ACTION_STEPS, num_steps=2)
    params.update(overrides)
    config = tiny_smolvla_config(**params)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        policy = make_policy_from_config(config)
    policy.eval()
    pre, post = make_processors(config)
    return LoadedPolicy(name=f"tiny-test-{seed}", policy=policy, preprocessor=pre, postprocessor=post, type="smolvla")


def run(root, loaded, episodes=1, steps=8, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return collect(root, loaded, [TASK], episodes, max_episode_steps=steps, monitor=OPTIONS,
                       progress=False, **kwargs)


def load(root):
    from lerobot.datasets import LeRobotDataset

    return LeRobotDataset("test/collected", root=root)


def column(ds, key):
    return np.asarray(ds.hf_dataset.with_format(None)[key]).reshape(-1)


@pytest.fixture(scope="module")
def loaded():
    return tiny_loaded()


@pytest.fixture(scope="module")
def scores_only(loaded, tmp_path_factory):
    """One 8-step episode without a threshold: 4 inferences, no alarm."""
    root = tmp_path_factory.mktemp("collect") / "scores"
    return root, run(root, loaded)


def test_collected_dataset_carries_the_monitors_values(scores_only):
    root, result = scores_only
    (ep,) = result.episodes
    assert ep.seed == COLLECT_SEED_BASE == collect_seed(0, 0)
    assert (ep.length, ep.end_reason, ep.first_alarm) == (8, "timeout", None)
    assert len(ep.raw_score_trace) == 8 // N_ACTION_STEPS and all(u > 0 for u in ep.raw_score_trace)
    ds = load(root)
    for key, ft in {**C.monitor_features(), **C.episode_features()}.items():
        assert ds.meta.features[key]["dtype"] == ft["dtype"]
    # frame t carries the inference its action came from: frames 0-1 inference 1, 2-3 inference 2, ...
    inference = column(ds, C.inference_column())
    assert inference.tolist() == [1, 1, 2, 2, 3, 3, 4, 4]
    expected_raw = np.array([ep.raw_score_trace[i - 1] for i in inference], np.float32)
    expected_score = np.array([ep.score_trace[i - 1] for i in inference], np.float32)
    assert np.array_equal(column(ds, C.raw_score_column()), expected_raw)
    assert np.array_equal(column(ds, C.score_column()), expected_score)
    assert not column(ds, C.alarm_column()).any() and not column(ds, C.INTERVENTION).any()
    assert column(ds, C.DONE).tolist() == [False] * 7 + [True]
    assert set(column(ds, C.END_REASON)) == {"timeout"} and set(column(ds, C.EPISODE_SEED)) == {ep.seed}
    info = json.loads((root / COLLECT_INFO).read_text())
    assert info["episodes"][0]["raw_score_trace"] == ep.raw_score_trace and info["threshold"] is None


def test_terminate_on_alarm_ends_the_recorded_episode_at_the_alarms_frame(scores_only, loaded, tmp_path):
    _, first = scores_only
    trace = first.episodes[0].score_trace  # U_t rises over the first T_w inferences (zero-padded window)
    threshold = (trace[1] + trace[2]) / 2  # first alarm at inference 3, computed on frame 4
    result = run(tmp_path / "alarm", loaded, threshold=threshold, terminate_on_alarm=True)
    (ep,) = result.episodes
    # the same seed gives the same factors and noise, hence the same scores up to the alarm
    assert ep.raw_score_trace == first.episodes[0].raw_score_trace[:3]
    assert (ep.first_alarm, ep.end_reason, ep.success) == (3, "alarm", False)
    assert ep.length == 2 * N_ACTION_STEPS + 1  # the alarm's frame is the episode's last
    ds = load(tmp_path / "alarm")
    assert ds.meta.total_episodes == 1 and ds.meta.total_frames == 5
    alarm = column(ds, C.alarm_column())
    assert alarm.tolist() == [False, False, False, False, True]
    assert np.array_equal(column(ds, C.score_column()), np.float32([trace[0]] * 2 + [trace[1]] * 2 + [trace[2]]))
    assert column(ds, C.DONE)[-1] and set(column(ds, C.END_REASON)) == {"alarm"}
    assert float(ds[4][C.score_column()]) == np.float32(ep.score_trace[-1]) > threshold


def test_handover_marks_the_experts_frames_as_interventions(scores_only, loaded, tmp_path):
    from pfd_gym.envs import make_expert

    _, first = scores_only
    trace = first.episodes[0].score_trace
    result = run(tmp_path / "dagger", loaded, steps=9, threshold=(trace[1] + trace[2]) / 2, handover=True)
    (ep,) = result.episodes
    assert (ep.first_alarm, ep.end_reason, ep.handover_frame, ep.length) == (3, "hand-over", 5, 9)
    assert len(ep.raw_score_trace) == 3  # the policy is not asked after the hand-over
    ds = load(tmp_path / "dagger")
    assert column(ds, C.INTERVENTION).tolist() == [False] * 5 + [True] * 4
    assert set(column(ds, C.inference_column())[5:]) == {3}
    assert set(column(ds, C.END_REASON)) == {"hand-over"}
    # the first intervention frame's action is the scripted expert's: replaying the recorded actions on a fresh
    # env at the same seed reaches the same (privileged) state, where the expert gives that action
    import gymnasium as gym

    import pfd_gym.envs  # noqa: F401

    env = gym.make("pfd_gym/MetaWorld-v0", task=TASK, max_episode_steps=9)
    obs, info = env.reset(seed=ep.seed)
    actions = np.stack(column_rows(ds, "action"))
    for t in range(5):
        obs, _, _, _, info = env.step(actions[t])
    expert = make_expert(TASK)
    assert np.allclose(actions[5], np.clip(expert.get_action(info["state"]), -1, 1), atol=1e-6)
    env.close()


def column_rows(ds, key):
    return [np.asarray(v, np.float32) for v in ds.hf_dataset.with_format(None)[key]]


def test_generation_noise_is_a_function_of_seed_and_inference(loaded):
    from pfd_gym.monitors import make_monitor

    mon = make_monitor("pfd", loaded.policy, sigma=0.5)
    a, b = inference_noise(mon, 7, 1), inference_noise(mon, 7, 1)
    assert torch.equal(a, b) and a.shape == (1, 4, loaded.policy.config.max_action_dim)
    assert not torch.equal(a, inference_noise(mon, 7, 2)) and not torch.equal(a, inference_noise(mon, 8, 1))


def test_bad_options_are_refused_before_anything_is_written(loaded, tmp_path):
    from pfd_gym.calibration import CalibrationRecord, settings_for

    with pytest.raises(ValueError, match="need a threshold"):
        run(tmp_path / "a", loaded, terminate_on_alarm=True)
    with pytest.raises(ValueError, match="exclude each other"):
        run(tmp_path / "a", loaded, threshold=1.0, terminate_on_alarm=True, handover=True)
    other = tiny_loaded(seed=1)
    record = CalibrationRecord.from_scores([0.1, 0.2, 0.3], 0.5, settings_for(OPTIONS.build(other), OPTIONS.window))
    path = record.save(tmp_path / "other.json")
    with pytest.raises(ValueError, match="other weights"):
        run(tmp_path / "b", loaded, threshold=path, terminate_on_alarm=True)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_collect_seeds_are_their_own_range():
    from pfd_gym import seeds

    assert seeds.COLLECT_SEED_BASE == 4_000_000
    assert collect_seed(9, seeds.SEEDS_PER_TASK - 1) < 5_000_000
    assert collect_seed(0, 0) > seeds.BENCH_EVAL_SEED_BASE + 10 * seeds.SEEDS_PER_TASK
