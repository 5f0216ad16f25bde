"""Baseline-relative scores: the formulas by hand, their invariants, the monitor that applies them live."""

import math

import numpy as np
import pytest
import torch
from conftest import assert_same_weights, snapshot
from test_baselines import _noise, _record

from pfd_gym import PFD, CalibrationRecord
from pfd_gym.baseline import InferenceBaseline, parse_baseline
from pfd_gym.calibration import settings_for
from pfd_gym.controls import null_control
from pfd_gym.evaluation import calibrate_and_evaluate
from pfd_gym.monitors import RND, BaselineRelative, NotFittedError, make_monitor, score_rollouts


# ---------------------------------------------------------------- the formulas
def test_index_baseline_is_the_per_task_median_by_index_in_each_form():
    # task a: three successes scoring (1, 4), (2, 8), (4, 2) -> medians 2 and 4 at inferences 1 and 2
    ref = [np.array([1.0, 4.0]), np.array([2.0, 8.0]), np.array([4.0, 2.0]), np.array([10.0, 10.0])]
    tasks = ["a", "a", "a", "b"]
    trace = [np.array([6.0, 2.0, 8.0])]  # a third inference: past the reference, index 2's baseline
    ratio = InferenceBaseline(form="ratio").fit(ref, tasks).transform(trace, ["a"])[0]
    np.testing.assert_allclose(ratio, [3.0, 0.5, 2.0])
    log_ratio = InferenceBaseline(form="log_ratio").fit(ref, tasks).transform(trace, ["a"])[0]
    np.testing.assert_allclose(log_ratio, np.log([3.0, 0.5, 2.0]))
    # z: the log-ratio over task a's spread, 1.4826 x MAD of its reference residuals log(u / median)
    residuals = np.log([1 / 2, 2 / 2, 4 / 2, 4 / 4, 8 / 4, 2 / 4])
    spread = 1.4826 * np.median(np.abs(residuals - np.median(residuals)))
    z = InferenceBaseline(form="z").fit(ref, tasks).transform(trace, ["a"])[0]
    np.testing.assert_allclose(z, np.log([3.0, 0.5, 2.0]) / spread)


def test_a_task_the_reference_lacks_gets_the_pooled_baseline():
    ref = [np.array([1.0]), np.array([2.0]), np.array([4.0]), np.array([100.0]), np.array([200.0])]
    baseline = InferenceBaseline(form="ratio", min_rollouts=1).fit(ref, ["a", "a", "a", "b", "b"])
    # pooled over all five: median 4
    np.testing.assert_allclose(baseline.transform([np.array([8.0])], ["unseen"])[0], [2.0])
    pooled = InferenceBaseline(form="ratio", per_task=False).fit(ref, ["a", "a", "a", "b", "b"])
    np.testing.assert_allclose(pooled.transform([np.array([8.0])], ["a"])[0], [2.0])


def test_past_the_index_that_min_rollouts_reach_the_last_such_index_holds():
    ref = [np.array([1.0, 1.0, 1.0]), np.array([1.0, 1.0]), np.array([1.0, 1.0, 9.0, 9.0])]
    baseline = InferenceBaseline(form="ratio", min_rollouts=2).fit(ref)
    # index 2 has two rollouts (1 and 9: median 5 on log scale = 3), index 3 only one: index 2's baseline
    np.testing.assert_allclose(baseline.transform([np.full(5, 3.0)])[0], [3.0, 3.0, 1.0, 1.0, 1.0])


def test_scaling_every_score_of_a_task_at_one_index_leaves_the_ratio_unchanged():
    rng = np.random.default_rng(0)
    ref = [rng.uniform(0.5, 2.0, 6) for _ in range(5)]
    ev = [rng.uniform(0.5, 2.0, 6) for _ in range(4)]
    before = InferenceBaseline(form="ratio").fit(ref, ["a"] * 5).transform(ev, ["a"] * 4)
    for traces in (ref, ev):
        for t in traces:
            t[3] *= 7.0  # the same factor at inference 4, reference and evaluated rollouts alike
    after = InferenceBaseline(form="ratio").fit(ref, ["a"] * 5).transform(ev, ["a"] * 4)
    for a, b in zip(before, after):
        np.testing.assert_allclose(a, b, rtol=1e-12)


def test_zero_scores_stay_finite():
    baseline = InferenceBaseline(form="log_ratio").fit([np.array([0.0, 0.2]), np.array([0.0, 0.4])])
    out = baseline.transform([np.zeros(2)])[0]
    assert np.isfinite(out).all() and out[0] == 0.0  # 0 against a baseline of 0 (both at the floor)


def test_embedding_baseline_uses_the_nearest_reference_inferences():
    # two clusters in e: u is 1 near e = 0 and 100 near e = 10, whatever the index
    e_ref = [np.array([[0.0], [10.0], [0.1]]), np.array([[10.1], [0.2], [9.9]])]
    u_ref = [np.array([1.0, 100.0, 1.0]), np.array([100.0, 1.0, 100.0])]
    baseline = InferenceBaseline(by="embedding", form="ratio", n_neighbors=2).fit(u_ref, None, e_ref)
    out = baseline.transform([np.array([2.0, 200.0])], None, [np.array([[0.05], [10.05]])])[0]
    np.testing.assert_allclose(out, [2.0, 2.0])
    with pytest.raises(ValueError, match="embeddings"):
        InferenceBaseline(by="embedding").fit(u_ref)


def test_bad_options_are_refused_with_the_valid_ones():
    with pytest.raises(ValueError, match="'index', 'index_pooled', 'embedding'"):
        parse_baseline("state")
    with pytest.raises(ValueError, match="'ratio', 'log_ratio', 'z'"):
        parse_baseline("index:diff")
    with pytest.raises(ValueError, match="no inference"):
        InferenceBaseline().fit([np.zeros(0)])
    with pytest.raises(NotFittedError):
        InferenceBaseline().transform([np.ones(2)])


# ---------------------------------------------------------------- controls through the same path
def _synthetic(n_fail=20, n_succ=20, length=10, seed=0):
    """Successes peak at inference 3 (a phase of the task); failures do too, and rise 3x at their last inference."""
    phase = np.ones(length)
    phase[2] = 10.0
    rng = np.random.default_rng(seed)
    succ = [phase * rng.uniform(0.99, 1.01, length) for _ in range(n_succ)]
    fail = []
    for _ in range(n_fail):
        u = phase * rng.uniform(0.99, 1.01, length)
        u[-1] *= 3.0  # outside the window that holds the peak
        fail.append(u)
    return succ, fail


def test_the_baseline_keeps_a_signal_that_the_phase_peak_hides_and_an_iid_score_stays_at_one_half():
    succ, fail = _synthetic()
    ref, cal, held = succ[:5], succ[5:15] + _synthetic(0, 10, seed=1)[0], succ[15:]
    ev, failed = fail + held, [1] * len(fail) + [0] * len(held)
    groups = ["a"] * len(ev)
    paper = calibrate_and_evaluate(cal, ev, failed, alpha=0.1, groups=groups)
    baseline = InferenceBaseline(form="log_ratio").fit(ref)
    rel = calibrate_and_evaluate(baseline.transform(cal), baseline.transform(ev), failed, alpha=0.1, groups=groups,
                                 aggregate="running_mean")
    assert paper["matched_auroc"] < 0.75  # the window's max sits on the phase peak both classes share
    assert rel["matched_auroc"] == 1.0  # the positive control: relative to the peak, the rise shows
    # the null control through the same baseline, window and metrics
    values = []
    for draw in null_control(ref + cal + ev, draws=200, seed=0):
        r, c, e = draw[: len(ref)], draw[len(ref): len(ref) + len(cal)], draw[len(ref) + len(cal):]
        b = InferenceBaseline(form="log_ratio").fit(r)
        values.append(calibrate_and_evaluate(b.transform(c), b.transform(e), failed, alpha=0.1, groups=groups,
                                             aggregate="running_mean")["matched_auroc"])
    assert abs(np.mean(values) - 0.5) < 0.03


# ---------------------------------------------------------------- the monitor
@pytest.fixture(scope="module")
def ref_and_eval(smolvla):
    policy, batch = smolvla
    torch.manual_seed(0)
    return _record(policy, batch, rollouts=3, steps=4), _record(policy, batch, rollouts=2, steps=5, seed=7, shift=0.3)


@pytest.mark.parametrize("baseline", ["index", "index_pooled:z", "embedding:ratio"])
def test_monitor_keeps_the_executed_chunk_and_weights_and_scores_as_the_recorded_path(smolvla, ref_and_eval, baseline):
    policy, batch = smolvla
    reference, evaluation = ref_and_eval
    before = snapshot(policy)
    monitor = make_monitor("pfd", policy, sigma=0.2, baseline=baseline).fit(reference)
    assert isinstance(monitor, BaselineRelative) and monitor.name == "pfd"
    # live: one episode of five inferences, each with its own z0
    monitor.reset(seed=3, num_entries=1)
    live = []
    for t, inference in enumerate(evaluation.rollouts[0].inferences):
        noise = inference.noise
        chunk, u = monitor.predict(dict(inference.batch), noise)
        with torch.no_grad():
            torch.testing.assert_close(chunk, policy.predict_action_chunk(dict(inference.batch), noise=noise),
                                       rtol=0, atol=0)
        live.append(float(u[0]))
    # recorded inputs: the wrapped monitor's raw scores through the fitted baseline, as pfd-bench scores them
    rollout = evaluation.rollouts[0]
    rollout.seed = 3
    raw = score_rollouts(monitor.monitor, [rollout])[0]
    offline = monitor.baseline_.transform([raw], [rollout.inferences[0].batch["task"][0]],
                                          None if monitor.by == "index" else [_embeddings(monitor, rollout)])[0]
    np.testing.assert_allclose(live, offline, rtol=1e-4, atol=1e-6)  # batched vs one by one, float32
    # batched rows round differently from one by one in float32
    np.testing.assert_allclose(score_rollouts(monitor, [rollout])[0], live, rtol=1e-4, atol=1e-6)
    assert_same_weights(policy, before)


def _embeddings(monitor, rollout):
    return np.concatenate([monitor._embed(b, z) for b, z in rollout.batches()])


def test_monitor_without_a_reference_fit_is_refused_and_a_fitted_inner_monitor_is_fitted_too(smolvla, ref_and_eval):
    policy, batch = smolvla
    monitor = make_monitor("pfd", policy, sigma=0.2, baseline="index")
    with pytest.raises(NotFittedError, match="fit\\(reference\\)"):
        monitor.predict(batch, _noise(policy))
    rnd = make_monitor("rnd", policy, epochs=2, baseline="index").fit(ref_and_eval[0])
    assert isinstance(rnd.monitor, RND) and hasattr(rnd.monitor, "predictor_")
    state = rnd.fitted_state()
    again = make_monitor("rnd", policy, epochs=2, baseline="index").load_fitted_state(state)
    chunk_a, u_a = rnd.predict(batch, _noise(policy))
    chunk_b, u_b = again.predict(batch, _noise(policy))
    assert torch.equal(chunk_a, chunk_b) and torch.allclose(u_a, u_b)


def test_a_calibration_record_names_its_baseline_and_is_refused_with_another(smolvla, ref_and_eval):
    policy, _ = smolvla
    reference, evaluation = ref_and_eval
    plain = PFD(policy, sigma=0.2)
    relative = make_monitor("pfd", policy, sigma=0.2, baseline="index").fit(reference)
    record = CalibrationRecord.from_scores([0.1] * 19, 0.05, settings_for(relative, 5, "running_mean"))
    assert record.monitor["baseline"]["by"] == "index" and record.monitor["baseline"]["fitted"]
    record.check(settings_for(relative, 5, "running_mean"))
    with pytest.raises(ValueError, match="baseline"):
        record.check(settings_for(plain, 5, "running_mean"))
    with pytest.raises(ValueError, match="aggregate"):
        record.check(settings_for(relative, 5))
    refit = make_monitor("pfd", policy, sigma=0.2, baseline="index").fit(evaluation)  # another reference set
    with pytest.raises(ValueError, match="baseline"):
        record.check(settings_for(refit, 5, "running_mean"))
    # and a record without a baseline is refused for a relative monitor
    with pytest.raises(ValueError, match="baseline"):
        CalibrationRecord.from_scores([0.1] * 19, 0.05, settings_for(plain, 5)).check(settings_for(relative, 5))


@pytest.mark.parametrize("aggregate", ["running_mean", "cusum"])
def test_the_wrapper_reports_the_relative_score_accumulated_over_the_episode(smolvla, aggregate):
    from test_wrapper import BlinkEnv, run_episode

    from pfd_gym import PFDMonitorWrapper
    from pfd_gym.monitors import InputRecorder as Recorder
    from pfd_gym.monitors import ReferenceSet
    from pfd_gym.policies import make_processors

    policy, _ = smolvla
    pre, _ = make_processors(policy.config)
    recorder = Recorder(policy)
    rollouts = []
    for seed in range(3):  # the reference set: three episodes of the same env, recorded through the wrapper
        env = PFDMonitorWrapper(BlinkEnv(), policy, recorder, threshold=math.inf)
        run_episode(env, policy, pre, seed=seed)
        env.close()
        rollouts.append(recorder.finish(success=True))
    monitor = make_monitor("pfd", policy, sigma=0.2, baseline="index:ratio").fit(ReferenceSet(rollouts))
    before = snapshot(policy)
    plain = BlinkEnv()
    run_episode(plain, policy, pre, seed=5)
    inner = BlinkEnv()
    env = PFDMonitorWrapper(inner, policy, monitor, threshold=math.inf, aggregate=aggregate)
    infos, _, truncated = run_episode(env, policy, pre, seed=5)
    env.close()
    assert truncated
    np.testing.assert_array_equal(np.stack(inner.received), np.stack(plain.received))  # the same actions
    last = infos[-1]["pfd_episode"]
    raw = np.asarray(last["raw_score_trace"])
    # ratio scores are > 0, so the running mean is the cumulative sum over the count and CUSUM the sum itself
    summed = np.cumsum(raw) if aggregate == "cusum" else np.cumsum(raw) / np.arange(1, len(raw) + 1)
    np.testing.assert_allclose(last["score_trace"], summed, rtol=1e-9)
    assert len(raw) >= 2 and (raw > 0).all() and not np.allclose(raw, 1.0)
    assert_same_weights(policy, before)
