"""The hand-over value study (experiments/handover_value): offline hand-over outcomes by replay, the strategies'
budgets, reproducibility, and the deprecated entry points that still run it."""

import json
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from test_collect import OPTIONS, tiny_loaded

from pfd_gym.data.collect import collect

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # the studies import from the repository root, wherever pytest was started
    sys.path.insert(0, str(ROOT))

import experiments.handover_value as hv  # noqa: E402
from experiments.handover_value import cli, stages  # noqa: E402

TASK = "drawer-open-v3"
BASE = 6_000_000
SCENE = hv.Scene(shift="pos", max_episode_steps=16)


@pytest.fixture(scope="module")
def loaded():
    return tiny_loaded()


@pytest.fixture(scope="module")
def recorded(loaded):
    """3 policy-alone episodes of 16 steps under the pos shift (8 inferences each) and their outcome tables."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        episodes = hv.run_policy_alone(loaded, OPTIONS, [TASK], 3, SCENE, first_seed=BASE, progress=False)
        outcomes = hv.outcome_table(episodes, SCENE, progress=False)
    return episodes, outcomes


def test_replay_reproduces_the_recording(recorded):
    episodes, outcomes = recorded
    assert [e.seed for e in episodes] == [BASE, BASE + 1, BASE + 2]
    env = SCENE.make(TASK, render_every=1)
    try:
        for ep in episodes:
            assert ep.length == 16 and len(ep.score_trace) == 8 and len(ep.frames) == len(ep.states) == 16
            hv.verify_replay(env, ep)  # every hand state and frame, and the end, as recorded
        ep = episodes[0]
        # the check bites: another action at frame 3 moves the hand, another frame digest is caught
        bad = hv.PolicyEpisode(**{**ep.__dict__, "actions": [list(a) for a in ep.actions]})
        bad.actions[3] = [1.0, 1.0, 1.0, 1.0]
        with pytest.raises(hv.ReplayMismatch, match="hand state at frame 4"):
            hv.verify_replay(env, bad)
        bad = hv.PolicyEpisode(**{**ep.__dict__, "frames": ep.frames[:5] + ["0" * 16] + ep.frames[6:]})
        with pytest.raises(hv.ReplayMismatch, match="image at frame 5"):
            hv.verify_replay(env, bad)
    finally:
        env.close()
    # a hand-over after the alarm at inference t: the expert acts from frame (t - 1) * 2 + 1 to the time limit
    for ep, rows in zip(episodes, outcomes):
        assert [o.frame for o in rows] == [1, 3, 5, 7, 9, 11, 13, 15] == ep.handover_frames()
        assert all(o.length == 16 and o.expert_frames == 16 - o.frame for o in rows)


def test_random_strategies_make_exactly_the_uncertainty_strategys_hand_overs(recorded):
    episodes, outcomes = recorded
    table = hv.Table.build(episodes, outcomes)
    rng = np.random.default_rng(0)
    for budget in range(len(episodes) + 1):
        for make in (hv.random_episode_choices, hv.random_rate_choices):
            choice = make(table, budget, 300, rng)
            assert choice.shape == (300, 3)
            assert (table.evaluate(choice)["handovers"] == budget).all()
            assert (choice < table.candidates).all()
            # the hand-over times vary (a constant rate that reaches every episode is 1: all at the first inference)
            if 0 < budget and (make is hv.random_episode_choices or budget < len(episodes)):
                assert len(np.unique(choice[choice >= 0])) > 1
    trace_values = sorted({u for e in episodes for u in e.score_trace})
    threshold = trace_values[len(trace_values) // 2]
    result = hv.compare(episodes, table, threshold, draws=200, seed=3)
    budget = result["uncertainty"]["handovers"]
    assert budget == sum(e.first_alarm(threshold) is not None for e in episodes)
    for name in ("random-episode", "random-rate"):
        assert result[name]["handovers"] == {"mean": budget, "lo": budget, "hi": budget}


def test_random_rate_reaches_long_episodes_more_often():
    # two episodes with 1 and 40 possible hand-over inferences, budget 1: a uniform episode draw picks each half the
    # time, a constant alarm rate reaches the long one far more often (as a state-blind alarm would)
    table = hv.Table(
        policy_success=np.array([False, False]),
        candidates=np.array([1, 40]),
        success=np.zeros((2, 40), bool),
        expert_frames=np.zeros((2, 40), np.int64),
    )
    rng = np.random.default_rng(0)
    uniform = hv.random_episode_choices(table, 1, 4000, rng)
    rate = hv.random_rate_choices(table, 1, 4000, rng)
    assert abs((uniform[:, 1] >= 0).mean() - 0.5) < 0.05
    assert (rate[:, 1] >= 0).mean() > 0.8
    assert hv.alarm_rate_for(table, 0) == 0.0 and hv.alarm_rate_for(table, 2) == 1.0


def test_forced_threshold_hands_over_every_episode_at_its_first_frame(recorded, loaded, tmp_path):
    episodes, outcomes = recorded
    table = hv.Table.build(episodes, outcomes)
    # U_1 = u_1 / T_w > 0: threshold 0 raises the alarm at the first inference, computed on frame 0, whose action
    # the policy still executes; the expert acts from frame 1 on
    result = hv.compare(episodes, table, 0.0, draws=50)
    assert result["uncertainty_choice"] == [0, 0, 0]
    assert result["uncertainty"]["handovers"] == result["budget"] == 3
    assert result["uncertainty"]["expert_frames"] == 3 * 15
    # the same as pfd-collect --handover at threshold 0, live
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        live = collect(tmp_path / "live", loaded, [TASK], 3, shift="pos", threshold=0.0, handover=True,
                       monitor=OPTIONS, max_episode_steps=16, first_seed=BASE, progress=False)
    assert [e.handover_frame for e in live.episodes] == [1, 1, 1]
    assert [e.length for e in live.episodes] == [o[0].length for o in outcomes]


def _live_matches_offline(loaded, tmp_path, steps, episodes_per_task):
    scene = hv.Scene(shift="pos", max_episode_steps=steps)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        episodes = hv.run_policy_alone(loaded, OPTIONS, [TASK], episodes_per_task, scene, first_seed=BASE,
                                       progress=False)
        outcomes = hv.outcome_table(episodes, scene, progress=False)
        table = hv.Table.build(episodes, outcomes)
        # a threshold between U_2 and U_3 of the first episode: alarms at different inferences across episodes
        trace = episodes[0].score_trace
        threshold = (trace[1] + trace[2]) / 2
        choice = hv.uncertainty_choice(episodes, table, threshold)
        live = collect(tmp_path / f"live{steps}", loaded, [TASK], episodes_per_task, shift="pos",
                       threshold=threshold, handover=True, monitor=OPTIONS, max_episode_steps=steps, first_seed=BASE,
                       progress=False)
    for ep, rows, c, lv in zip(episodes, outcomes, choice, live.episodes):
        assert lv.seed == ep.seed and lv.raw_score_trace == ep.raw_score_trace[: len(lv.raw_score_trace)]
        if c < 0:
            assert lv.handover_frame is None and (lv.length, lv.success) == (ep.length, ep.success)
        else:
            o = rows[c]
            assert (lv.handover_frame, lv.length, lv.success) == (o.frame, o.length, o.success)
    return outcomes, choice


def test_offline_hand_over_equals_a_live_pfd_collect_run(loaded, tmp_path):
    outcomes, choice = _live_matches_offline(loaded, tmp_path, steps=24, episodes_per_task=3)
    assert (choice >= 0).any()


@pytest.mark.slow
def test_offline_hand_over_equals_live_when_the_expert_succeeds(loaded, tmp_path):
    # long enough for the expert to open the drawer after the hand-over
    outcomes, choice = _live_matches_offline(loaded, tmp_path, steps=160, episodes_per_task=3)
    assert any(rows[c].success for rows, c in zip(outcomes, choice) if c >= 0)


def test_calibration_uses_split_conformal_on_the_successes(loaded, tmp_path, monkeypatch):
    from pfd_gym import seeds
    from pfd_gym.calibration import CalibrationRecord, conformal_threshold, settings_for

    rng = np.random.default_rng(1)

    def fake(loaded_, options, tasks, n, scene, *, first_seed, shift=None, progress=True, desc=""):
        assert shift == "none" and first_seed == seeds.HANDOVER_CALIB_SEED_BASE
        return [hv.PolicyEpisode(TASK, 0, first_seed + e, 10, e != 3, 2, [], [], [], [0.1] * 5,
                                 list(rng.random(5))) for e in range(n)]

    monkeypatch.setattr(stages, "run_policy_alone", fake)
    cfg = hv.HandoverConfig(policy=loaded.name, tasks=[TASK], calib_episodes_per_task=21, monitor=OPTIONS)
    record, episodes = hv.calibrate(loaded, cfg, SCENE, progress=False)
    u_max = [e.max_score for e in episodes if e.success]
    assert len(u_max) == 20 and record.threshold == conformal_threshold(u_max, 0.05)
    record.check(settings_for(OPTIONS.build(loaded), OPTIONS.window))
    path = record.save(tmp_path / "c.json")
    assert CalibrationRecord.load(path).threshold == record.threshold
    cfg.calib_episodes_per_task = 19  # 18 successes
    with pytest.raises(ValueError, match="needs 19"):
        hv.calibrate(loaded, cfg, SCENE, progress=False)


def _config(**kw):
    return hv.HandoverConfig(policy="tiny-test-0", tasks=[TASK], episodes_per_task=3, max_episode_steps=16,
                             monitor=OPTIONS, draws=100, curve_draws=20, **kw)


def test_seeded_runs_reproduce_and_stages_are_reused(loaded, recorded, tmp_path, monkeypatch):
    episodes, _ = recorded
    trace_values = sorted({u for e in episodes for u in e.score_trace})
    threshold = trace_values[len(trace_values) // 2]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a = hv.measure(_config(), tmp_path / "a", threshold=threshold, loaded=loaded, progress=False)
        b = hv.measure(_config(), tmp_path / "b", threshold=threshold, loaded=loaded, progress=False, plot=False)
    strip = lambda r: {k: v for k, v in r.items() if k not in ("seconds", "calibration")}  # noqa: E731
    assert strip(a) == strip(b)
    # the same policy-alone episodes as the fixture's (same seeds, factors and noise)
    assert [e["u_max"] for e in a["per_episode"]] == [e.max_score for e in episodes]
    assert (tmp_path / "a" / hv.REPORT_FILE).read_text().startswith("# Hand-over value")
    assert (tmp_path / "a" / hv.PLOT_FILE).stat().st_size > 10_000
    assert json.loads((tmp_path / "a" / hv.RESULT_FILE).read_text())["budget"] == a["budget"]

    # a second run in the same directory reuses the episodes and the outcomes: no policy run, no replay
    def refuse(*args, **kwargs):
        raise AssertionError("stage not reused")

    monkeypatch.setattr(stages, "run_policy_alone", refuse)
    monkeypatch.setattr(stages, "outcome_table", refuse)
    c = hv.measure(_config(), tmp_path / "a", threshold=threshold, loaded=loaded, progress=False, plot=False)
    assert strip(c) == strip(a)
    # another draw seed: other random draws, the same uncertainty strategy
    d = hv.measure(_config(draw_seed=5), tmp_path / "a", threshold=threshold, loaded=loaded, progress=False,
                   plot=False)
    assert d["uncertainty"] == a["uncertainty"]


def test_seed_ranges_are_their_own():
    from pfd_gym import seeds
    from pfd_gym.data.collect import collect_seed

    assert (seeds.HANDOVER_EVAL_SEED_BASE, seeds.HANDOVER_CALIB_SEED_BASE) == (6_000_000, 7_000_000)
    assert seeds.HANDOVER_EVAL_SEED_BASE > seeds.SIGMA_RULE_SEED_BASE + 10 * seeds.SEEDS_PER_TASK
    assert collect_seed(9, seeds.SEEDS_PER_TASK - 1, seeds.HANDOVER_EVAL_SEED_BASE) < seeds.HANDOVER_CALIB_SEED_BASE
    assert hv.HandoverConfig().first_seed == seeds.HANDOVER_EVAL_SEED_BASE
    assert hv.HandoverConfig().calib_first_seed == seeds.HANDOVER_CALIB_SEED_BASE


def test_cli(tmp_path, capsys):
    cli.main(["--policy", "tiny-random-smolvla", "--tasks", TASK, "--episodes-per-task", "2", "--max-episode-steps", "8",
             "--threshold", "0", "--sigma", "0.5", "--num-variants", "3", "--rank", "8", "--draws", "50",
             "--curve-draws", "10", "--out", str(tmp_path / "cli"), "--no-progress"])
    out = capsys.readouterr().out
    assert "| uncertainty (first alarm) | 2 |" in out and "Budget: **2 hand-overs**" in out
    for name in (hv.REPORT_FILE, hv.PLOT_FILE, hv.RESULT_FILE, "episodes.json", "outcomes.json"):
        assert (tmp_path / "cli" / name).exists()


def test_the_old_command_warns_and_runs_the_study(capsys):
    """``pfd-handover-value`` (the shim's main) runs the study's command line, with a DeprecationWarning until 0.3.0."""
    from pfd_gym.data import handover_value as shim

    with pytest.warns(DeprecationWarning, match="removed in 0.3.0"), pytest.raises(SystemExit) as done:
        shim.main(["--help"])
    assert done.value.code == 0
    out, err = capsys.readouterr()
    assert out.startswith("usage: pfd-handover-value") and "--episodes-per-task" in out and "--curve-draws" in out
    assert err.count("\n") == 1 and "experiments/handover_value" in err and "removed in 0.3.0" in err
    # the old module's names are the study's, with the same warning
    with pytest.warns(DeprecationWarning, match="experiments.handover_value.measure"):
        assert shim.measure is hv.measure
    with pytest.raises(AttributeError):
        shim.no_such_name


def test_the_old_command_without_the_repository_says_where_the_study_lives(monkeypatch, tmp_path):
    from pfd_gym.data import handover_value as shim

    monkeypatch.setattr(shim, "STUDY", tmp_path / "experiments" / "handover_value")
    with pytest.warns(DeprecationWarning), pytest.raises(SystemExit, match="experiments/handover_value"):
        shim.main(["--help"])


def test_the_old_module_runs_from_any_directory(tmp_path):
    """``python -m pfd_gym.data.handover_value`` finds the study beside the package, not in the working directory."""
    run = subprocess.run([sys.executable, "-m", "pfd_gym.data.handover_value", "--help"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert run.stdout.startswith("usage: pfd-handover-value") and "removed in 0.3.0" in run.stderr
