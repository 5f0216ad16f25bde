"""Tests of the Meta-World shift envs (pfd_gym.envs).

Building an env costs about half a second (model compile + GL context), an
expert episode about a second, so the fast tests keep to the suite tasks and a
few seeds; the exhaustive ones are marked slow.
"""

from __future__ import annotations

import functools
import os
import warnings

import gymnasium as gym
import numpy as np
import pytest

import pfd_gym.envs as envs
from pfd_gym.envs.shifts import POS_MARGIN

SUITE_TASKS = sorted({t for tasks in envs.SUITES.values() for t in tasks})
SEED = 7


def make(task: str = "drawer-open-v3", shift: str = "none", **kwargs) -> envs.MetaWorldShiftEnv:
    return envs.MetaWorldShiftEnv(task=task, shift=shift, **kwargs)


@functools.lru_cache(maxsize=None)
def first(task: str, shift: str, seed: int = SEED, strength: float | None = None) -> tuple[dict, dict]:
    """First observation and info of a fresh env (cached: building one is the slow part)."""
    env = make(task, shift, strength=strength)
    try:
        return env.reset(seed=seed)
    finally:
        env.close()


def run_expert(env: envs.MetaWorldShiftEnv, seed: int) -> tuple[bool, int]:
    """Roll out the scripted expert; return (success, steps)."""
    expert = envs.make_expert(env.task)
    _, info = env.reset(seed=seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Meta-World's experts warn about their gains
        for step in range(1, 10_000):
            _, _, terminated, truncated, info = env.step(expert.get_action(info["state"]))
            if terminated or truncated:
                return bool(info["is_success"]), step
    raise AssertionError("episode never ended")


# ---------------------------------------------------------------- building


def test_gl_backend_is_headless() -> None:
    assert os.environ.get("MUJOCO_GL") in {"egl", "osmesa"}


def test_gym_make_and_spaces() -> None:
    env = gym.make(envs.ENV_ID, task="drawer-open-v3", shift="env", image_size=(48, 64), max_episode_steps=5)
    obs, info = env.reset(seed=0)
    assert obs["pixels"].shape == (48, 64, 3) and obs["pixels"].dtype == np.uint8
    assert obs["agent_pos"].shape == (4,) and obs["agent_pos"].dtype == np.float32
    assert env.observation_space.contains(obs)
    assert env.action_space == gym.spaces.Box(-1, 1, (4,), np.float32)
    assert env.unwrapped.task_description == "open the drawer" == info["task"]
    assert info["state"].shape == (39,)
    np.testing.assert_allclose(obs["agent_pos"], info["state"][:4], rtol=1e-6)
    for step in range(1, 6):  # gym.make's TimeLimit owns the episode length
        obs, _, terminated, truncated, info = env.step(np.zeros(4, np.float32))
    assert truncated and not terminated and step == 5
    assert set(info) >= {"is_success", "task", "task_name", "shift", "strength", "state"}
    assert env.render().shape == (48, 64, 3)
    env.close()


def test_env_passes_gymnasium_checker() -> None:
    from gymnasium.utils.env_checker import check_env

    env = make("reach-v3", "obj", image_size=32)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("task", SUITE_TASKS)
def test_every_suite_task_and_shift_builds_and_steps(task: str) -> None:
    for shift in envs.SHIFTS:
        env = make(task, shift, image_size=32)
        obs, _ = env.reset(seed=0)
        for _ in range(3):
            obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert obs["pixels"].shape == (32, 32, 3) and np.isfinite(reward)
        assert info["task"] == envs.TASK_DESCRIPTIONS[task] and info["shift"] == shift
        env.close()


@pytest.mark.slow
@pytest.mark.parametrize("task", envs.TASKS)
def test_every_metaworld_task_and_shift_builds_and_steps(task: str) -> None:
    for shift in envs.SHIFTS:
        env = make(task, shift, image_size=32)
        env.reset(seed=0)
        env.step(env.action_space.sample())
        env.close()


@pytest.mark.slow
def test_async_vector_env() -> None:
    # "spawn": this process already holds EGL contexts, which forked workers
    # cannot survive (see docs/envs.md).
    vec = gym.make_vec(
        envs.ENV_ID,
        num_envs=2,
        vectorization_mode="async",
        vector_kwargs={"context": "spawn"},
        task="handle-press-v3",
        image_size=32,
        max_episode_steps=3,
    )
    obs, _ = vec.reset(seed=[1, 2])
    assert obs["pixels"].shape == (2, 32, 32, 3)
    for _ in range(3):
        obs, _, _, truncated, info = vec.step(np.zeros((2, 4), np.float32))
    assert truncated.all() and list(info["task"]) == ["press the handle down"] * 2
    vec.close()


def test_direct_env_truncates_at_max_episode_steps() -> None:
    env = make(max_episode_steps=3, terminate_on_success=False, image_size=32)
    env.reset(seed=0)
    flags = [env.step(np.zeros(4))[3] for _ in range(3)]
    assert flags == [False, False, True] and env._max_episode_steps == 3
    env.close()


# ---------------------------------------------------------------- seeding


@pytest.mark.parametrize("shift", envs.SHIFTS)
def test_same_seed_same_first_image_and_positions(shift: str) -> None:
    obs_a, info_a = first("button-press-topdown-v3", shift)
    env = make("button-press-topdown-v3", shift)
    env.reset(seed=SEED + 1)
    obs_b, info_b = env.reset(seed=SEED)  # also after another episode in the same env
    env.close()
    np.testing.assert_array_equal(obs_a["pixels"], obs_b["pixels"])
    np.testing.assert_array_equal(info_a["state"], info_b["state"])


def test_positions_vary_with_seed_and_unseeded_resets_continue_the_seed() -> None:
    env = make("button-press-topdown-v3", image_size=32)
    starts = []
    for seed in (0, 1):
        _, info = env.reset(seed=seed)
        starts.append(info["state"][4:7])
    env.reset(seed=5)
    _, after_5 = env.reset()
    env.reset(seed=5)
    _, again = env.reset()
    env.close()
    assert np.linalg.norm(starts[0] - starts[1]) > 1e-3
    np.testing.assert_array_equal(after_5["state"], again["state"])


# ---------------------------------------------------------------- shifts


@pytest.mark.parametrize("shift", ["env", "obj"])
@pytest.mark.parametrize("task", ["drawer-open-v3", "button-press-topdown-v3"])
def test_appearance_shift_changes_the_image_not_the_positions(task: str, shift: str) -> None:
    none_obs, none_info = first(task, "none")
    obs, info = first(task, shift)
    np.testing.assert_array_equal(none_info["state"], info["state"])
    changed = np.abs(obs["pixels"].astype(int) - none_obs["pixels"].astype(int)).max(axis=-1) > 30
    # obj recolours only the object; env changes the table, light and camera.
    assert changed.mean() > (0.03 if shift == "obj" else 0.3), changed.mean()


def test_obj_above_one_is_two_toned() -> None:
    from pfd_gym.envs.shifts import sample_obj_appearance

    one = sample_obj_appearance(np.random.default_rng(0), 1.0, np.zeros(3))
    two = sample_obj_appearance(np.random.default_rng(0), 2.0, np.zeros(3))
    assert one.obj_second_rgb is None and two.obj_second_weight == 1.0
    np.testing.assert_array_equal(one.obj_rgb, two.obj_rgb)  # the first colour is drawn first either way
    assert np.linalg.norm(two.obj_second_rgb - two.obj_rgb) >= 0.5
    obs1, info1 = first("button-press-topdown-v3", "obj", strength=1.0)
    obs2, info2 = first("button-press-topdown-v3", "obj", strength=2.0)
    np.testing.assert_array_equal(info1["state"], info2["state"])
    assert (np.abs(obs1["pixels"].astype(int) - obs2["pixels"].astype(int)).max(axis=-1) > 30).mean() > 0.005


@pytest.mark.parametrize("shift", ["pos", "env", "obj"])
def test_strength_zero_is_no_shift(shift: str) -> None:
    none_obs, none_info = first("handle-press-v3", "none")
    obs, info = first("handle-press-v3", shift, strength=0.0)
    np.testing.assert_array_equal(none_obs["pixels"], obs["pixels"])
    np.testing.assert_array_equal(none_info["state"], info["state"])


def test_env_shift_restores_the_scene_for_none_episodes() -> None:
    none_obs, _ = first("drawer-open-v3", "none")
    env = make("drawer-open-v3", "env")
    env.reset(seed=SEED)
    env.shift = "none"  # the same model, now drawn without a shift
    obs, _ = env.reset(seed=SEED)
    env.close()
    np.testing.assert_array_equal(none_obs["pixels"], obs["pixels"])


@pytest.mark.parametrize("task", ["drawer-open-v3", "push-v3"])  # object only; object and goal
def test_pos_shift_starts_outside_the_training_range(task: str) -> None:
    env = make(task, "pos", image_size=32)
    space = env.metaworld_env._random_reset_space
    base_hand = env._base_hand_init.copy()
    for seed in range(5):
        _, info = env.reset(seed=seed)
        vec = env.metaworld_env._last_rand_vec
        for k in range(0, vec.size, 3):
            xy, lo, hi = vec[k : k + 2], space.low[k : k + 2], space.high[k : k + 2]
            outside = max(np.max(lo - xy), np.max(xy - hi))
            assert outside >= POS_MARGIN / 4 - 1e-9, (seed, k, xy)
        assert np.linalg.norm(env.metaworld_env.hand_init_pos - base_hand) >= POS_MARGIN / 2 - 1e-9
        # The goal in the privileged state is not clipped back into the old range.
        assert np.all(np.isfinite(info["state"]))
    env.close()
    none_obs, none_info = first(task, "none")
    pos_obs, pos_info = first(task, "pos")
    assert np.linalg.norm(none_info["state"][:3] - pos_info["state"][:3]) > 0.02  # hand start
    assert np.linalg.norm(none_info["state"][4:7] - pos_info["state"][4:7]) > 0.01  # object
    assert not np.array_equal(none_obs["pixels"], pos_obs["pixels"])


def test_pos_goal_is_not_clipped_in_state() -> None:
    env = make("push-v3", "pos", strength=1.5, image_size=32)
    for seed in range(3):
        _, info = env.reset(seed=seed)
        np.testing.assert_allclose(info["state"][-3:], env.metaworld_env._target_pos, atol=1e-6)
    env.close()


# ---------------------------------------------------------------- experts


@pytest.mark.parametrize("shift", ["none", "env", "obj"])
def test_expert_succeeds_on_mw4(shift: str) -> None:
    for i, task in enumerate(envs.SUITES["mw4"]):
        env = make(task, shift, image_size=32)
        success, steps = run_expert(env, seed=100 + i)
        env.close()
        assert success, (task, shift, steps)


@pytest.mark.slow
@pytest.mark.parametrize("shift", ["none", "env", "obj"])
@pytest.mark.parametrize("task", envs.SUITES["mw10"])
def test_expert_succeeds_on_mw10(task: str, shift: str) -> None:
    env = make(task, shift, image_size=32)
    results = [run_expert(env, seed) for seed in range(5)]
    env.close()
    assert sum(ok for ok, _ in results) >= 4, results


# ---------------------------------------------------------------- errors


@pytest.mark.parametrize(
    ("kwargs", "listed"),
    [
        ({"task": "drawer-opn-v3"}, "drawer-open-v3"),
        ({"shift": "lighting"}, "none, pos, env, obj"),
        ({"camera": "corner9"}, "oblique"),
        ({"env_factors": ("table", "sky")}, "camera"),
    ],
)
def test_unknown_names_raise_with_the_valid_ones(kwargs: dict, listed: str) -> None:
    with pytest.raises(ValueError, match="valid") as err:
        envs.MetaWorldShiftEnv(**kwargs)
    assert listed in str(err.value)


def test_unknown_suite_and_bad_strength_raise() -> None:
    with pytest.raises(ValueError, match="mw4"):
        envs.suite_tasks("libero")
    with pytest.raises(ValueError, match="strength"):
        envs.MetaWorldShiftEnv(shift="pos", strength=-1)


def test_suites_have_instructions_and_experts() -> None:
    assert len(envs.SUITES["mw4"]) >= 4 and len(envs.SUITES["mw10"]) >= 10
    descriptions = [envs.TASK_DESCRIPTIONS[t] for t in envs.SUITES["mw10"]]
    assert len(set(descriptions)) == len(descriptions)
    for task in envs.TASKS:
        assert envs.make_expert(task) is not None


def test_fixed_length_episodes_keep_stepping_after_success_and_report_it() -> None:
    """pfd-bench --fixed-length: the env does not terminate at success; the bench labels it a success."""
    from pfd_gym.bench.jobs import make_env

    params = {"task": "button-press-topdown-v3", "shift": "none", "strength": 0.0, "image_size": 32,
              "max_episode_steps": 150, "fixed_length": True}
    env = make_env(params)
    expert = envs.make_expert("button-press-topdown-v3")
    _, info = env.reset(seed=SEED)
    successes, steps = [], 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        while True:
            _, _, terminated, truncated, info = env.step(expert.get_action(info["state"]))
            steps += 1
            successes.append(bool(info["is_success"]))
            assert not terminated, f"terminated at step {steps}"
            if truncated:
                break
    env.close()
    assert steps == 150 and any(successes) and successes.index(True) < 149
    params = dict(params, fixed_length=False)  # the default ends the episode at the first success
    env = make_env(params)
    _, info = env.reset(seed=SEED)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for step in range(1, 151):
            _, _, terminated, truncated, info = env.step(expert.get_action(info["state"]))
            if terminated or truncated:
                break
    env.close()
    assert terminated and info["is_success"] and step == successes.index(True) + 1


def test_render_every_renders_the_frames_a_queued_policy_reads_and_repeats_them_between() -> None:
    """render_every=5: frames at reset and every 5th step equal those of render_every=1; others repeat."""
    frames = {}
    actions = np.random.default_rng(0).uniform(-1, 1, size=(12, 4)).astype(np.float32)
    for every in (1, 5):
        env = envs.MetaWorldShiftEnv("drawer-open-v3", shift="env", image_size=32, render_every=every)
        obs, _ = env.reset(seed=SEED)
        seen = [obs["pixels"].copy()]
        for a in actions:
            obs, *_ = env.step(a)
            seen.append(obs["pixels"].copy())
        env.close()
        frames[every] = seen
    for step in (0, 5, 10):
        np.testing.assert_array_equal(frames[5][step], frames[1][step])
    assert not np.array_equal(frames[1][3], frames[1][0])  # the scene moves, so the repeat is visible
    for step in (1, 4, 6, 12):
        np.testing.assert_array_equal(frames[5][step], frames[5][step - step % 5])
    with pytest.raises(ValueError, match="render_every"):
        envs.MetaWorldShiftEnv("drawer-open-v3", render_every=0)
