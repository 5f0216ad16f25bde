import math

import numpy as np
import pytest
import torch
from test_wrapper import BlinkEnv, run_episode  # noqa: F401  (a non-manipulation env)

from pfd_gym import PFD, PFDMonitorWrapper
from pfd_gym.evaluation import calibrate_and_evaluate
from pfd_gym.monitors import ACE, MONITORS, RND, PCAKMeans, ReferenceSet, Sampling, make_monitor, score_rollouts
from pfd_gym.monitors import InputRecorder as Recorder


def _noise(policy, batch_size=2, seed=0):
    cfg = policy.config
    return torch.randn(batch_size, cfg.chunk_size, cfg.max_action_dim, generator=torch.Generator().manual_seed(seed))


# ---- recorded rollouts and reference sets
def _record(policy, batch, rollouts=2, steps=3, seed=0, shift=0.0):
    recorder = Recorder(policy)
    g = torch.Generator().manual_seed(seed)
    out = []
    for r in range(rollouts):
        recorder.reset(seed=seed + r)
        for _ in range(steps):
            b = dict(batch)
            b["observation.image"] = (batch["observation.image"][:1] + shift + 0.01 * torch.randn(
                batch["observation.image"][:1].shape, generator=g)).clamp(0, 1)
            b = {k: v[:1] for k, v in b.items()}
            recorder.predict(b)
        out.append(recorder.finish(success=True))
    return ReferenceSet(out)


@pytest.fixture(scope="module")
def reference(smolvla):
    policy, batch = smolvla
    torch.manual_seed(0)
    return _record(policy, batch)


def test_recorder_keeps_inputs_and_noise_and_round_trips(smolvla, reference, tmp_path):
    assert len(reference) == 2 and all(len(r.inferences) == 3 for r in reference.rollouts)
    assert reference.rollouts[0].inferences[0].noise.shape == (1, 10, 8)
    path = reference.save(tmp_path / "ref.pt")
    loaded = ReferenceSet.load(path)
    a, b = loaded.rollouts[1].inferences[2], reference.rollouts[1].inferences[2]
    assert torch.equal(a.noise, b.noise) and torch.equal(a.batch["observation.image"], b.batch["observation.image"])
    with pytest.raises(ValueError, match="successful rollouts only"):
        ReferenceSet([type(reference.rollouts[0])([], success=False)])


def test_score_rollouts_in_batches_equals_one_by_one(smolvla, reference):
    policy, _ = smolvla
    pfd = PFD(policy, sigma=0.5, seed=3)
    batched = score_rollouts(pfd, reference.rollouts, max_batch=32)
    single = score_rollouts(pfd, reference.rollouts, max_batch=1)
    for x, y in zip(batched, single):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-9)
    assert all(len(u) == 3 and (u > 0).all() for u in batched)


# ---- Sampling
def test_sampling_samples_are_the_policy_under_documented_noise_and_u_is_their_variance(smolvla):
    """Sample 0 on z0; sample k on the k-th draw of the episode's private generator; u by hand."""
    from pfd_gym.perturb import episode_generator

    policy, batch = smolvla
    noise = _noise(policy)
    sampling = Sampling(policy, num_samples=3, seed=4, mode="sequential")
    sampling.reset(seed=9)
    _, u = sampling.predict(dict(batch), noise=noise)
    g = episode_generator(4, 9)
    extra = torch.stack([torch.randn((2, *noise.shape[1:]), generator=g) for _ in range(2)], dim=1)  # per entry
    chunks = [policy.predict_action_chunk(dict(batch), noise=noise)]
    chunks += [policy.predict_action_chunk(dict(batch), noise=extra[k]) for k in range(2)]
    c = torch.stack(chunks).double()
    by_hand = ((c - c.mean(0)) ** 2).sum(0).div(3).mean(dim=(-2, -1))  # population variance over K
    torch.testing.assert_close(u.double(), by_hand, rtol=1e-5, atol=1e-9)
    assert (u > 0).all()


def test_sampling_leaves_the_global_random_stream_alone(smolvla):
    policy, batch = smolvla
    torch.manual_seed(5)
    policy.predict_action_chunk(dict(batch))
    after_plain = torch.randn(3)
    torch.manual_seed(5)
    Sampling(policy, num_samples=5).predict(dict(batch))
    assert torch.equal(torch.randn(3), after_plain)


def test_sampling_refuses_a_deterministic_policy(act):
    policy, _ = act
    with pytest.raises(ValueError, match="deterministic.*Use PFD"):
        Sampling(policy)
    with pytest.raises(ValueError, match="deterministic"):
        ACE(policy)


# ---- PCA-KMeans and RND on embeddings
def test_pca_kmeans_scores_far_points_higher(smolvla):
    policy, _ = smolvla
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(3, 16)) * 5
    ref = np.concatenate([c + 0.1 * rng.normal(size=(40, 16)) for c in centres])
    monitor = PCAKMeans(policy, n_components=4, n_clusters=3).fit_embeddings(ref)
    near = monitor.score_embeddings(centres + 0.1 * rng.normal(size=centres.shape))
    far = monitor.score_embeddings(centres + 3.0)
    assert near.max() < far.min()


def test_rnd_error_is_lower_on_its_training_embeddings():
    from pfd_gym.policies import make_policy_from_config, tiny_act_config

    rnd = RND(make_policy_from_config(tiny_act_config()), epochs=150, seed=0)
    rng = np.random.default_rng(0)
    train = rng.normal(size=(256, 32))
    rnd.fit_embeddings(train)
    shifted = rng.normal(size=(256, 32)) * 3 + 2
    assert rnd.score_embeddings(train).mean() < 0.5 * rnd.score_embeddings(shifted).mean()


# ---- every monitor: one battery, one test id per monitor
MONITOR_NAMES = list(MONITORS)
SMALL = {"pfd": {"sigma": 0.5}, "sampling": {}, "ace": {"scale": 0.01},
         "pca_kmeans": {"n_components": 3, "n_clusters": 2}, "rnd": {"epochs": 2},
         "activation_noise": {"sigma": 0.5}, "stac": {"shift": 5}, "learned": {"epochs": 2},
         "ensemble": {}}


@pytest.fixture(params=MONITOR_NAMES)
def monitor(request, smolvla, reference):
    """Each monitor, built by the project's factory and fitted where it needs a reference set."""
    from dataclasses import replace

    policy, _ = smolvla
    params = dict(SMALL[request.param])
    if request.param == "ensemble":  # two random members of the same tiny class stand in for trained ones
        from pfd_gym.policies import make_policy_from_config, tiny_smolvla_config

        params["members"] = [make_policy_from_config(tiny_smolvla_config()) for _ in range(2)]
    m = make_monitor(request.param, policy, **params)
    if getattr(m, "needs_failure_labels", False):  # the learned detector: the same rollouts, half labelled failed
        return m.fit([replace(r, success=i % 2 == 0) for i, r in enumerate(reference.rollouts)])
    return m.fit(reference) if m.requires_reference else m


def test_every_monitor_executes_the_unmonitored_chunk(smolvla, monitor):
    policy, batch = smolvla
    noise = _noise(policy)
    expected = policy.predict_action_chunk(dict(batch), noise=noise)
    chunk, u = monitor.predict(dict(batch), noise=noise)
    assert torch.equal(chunk, expected)
    assert u.shape == (2,) and torch.isfinite(u).all()


def test_every_monitor_refuses_noise_of_another_batch_size(smolvla, monitor):
    policy, batch = smolvla
    with pytest.raises(ValueError, match="noise has batch size 3 but the batch has 2"):
        monitor.predict(dict(batch), noise=_noise(policy, batch_size=3))


def test_every_monitor_leaves_weights_hooks_and_methods_alone_also_after_an_exception(smolvla, monitor):
    from conftest import assert_same_weights, hook_count, raising_inside, snapshot

    policy, batch = smolvla
    before, hooks, methods = snapshot(policy), hook_count(policy), set(vars(policy)) | set(vars(policy.model))
    monitor.predict(dict(batch), noise=_noise(policy))

    with raising_inside(policy):
        monitor.predict(dict(batch), noise=_noise(policy))
    assert_same_weights(policy, before)
    assert hook_count(policy) == hooks and set(vars(policy)) | set(vars(policy.model)) == methods


def test_every_monitor_is_reproducible_under_its_seed(smolvla, reference, monitor):
    a = score_rollouts(monitor, reference.rollouts)
    b = score_rollouts(monitor, reference.rollouts)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))


def _by_hand(cal_raw, eval_raw, failed, window=5, alpha=0.05):
    """Window, conformal threshold and metrics of docs/method.md written out with loops."""
    def u_max(u):
        return max(sum(u[max(0, t - window + 1) : t + 1]) / window for t in range(len(u)))

    cal = sorted(u_max(list(u)) for u in cal_raw)
    k = math.ceil((len(cal) + 1) * (1 - alpha))
    threshold = cal[k - 1]
    scores = [u_max(list(u)) for u in eval_raw]
    pos = [s for s, f in zip(scores, failed) if f]
    neg = [s for s, f in zip(scores, failed) if not f]
    auroc = sum((p > n) + 0.5 * (p == n) for p in pos for n in neg) / (len(pos) * len(neg))
    tpr = sum(s > threshold for s in pos) / len(pos)
    tnr = sum(s <= threshold for s in neg) / len(neg)
    return {"threshold": threshold, "auroc": auroc, "tpr": tpr, "tnr": tnr, "balanced_accuracy": (tpr + tnr) / 2}


def test_every_monitor_goes_through_the_same_window_threshold_and_metrics(smolvla, reference, monitor):
    raw = score_rollouts(monitor, reference.rollouts)
    rng = np.random.default_rng(0)
    cal = [r * s for s in rng.uniform(0.5, 1.5, size=10) for r in raw]  # 20 calibration traces
    evaluation = [raw[0], raw[1], raw[0] * 3, raw[1] * 0.2]
    failed = [False, True, True, False]
    out = calibrate_and_evaluate(cal, evaluation, failed, alpha=0.05, window=5)
    expected = _by_hand(cal, evaluation, failed)
    for key, value in expected.items():
        assert out[key] == pytest.approx(value, rel=1e-9, abs=1e-12), key


def test_the_wrapper_takes_any_monitor_with_its_prefix(smolvla, monitor):
    policy, _ = smolvla
    from pfd_gym.policies import make_processors

    pre, _ = make_processors(policy.config)
    env = PFDMonitorWrapper(BlinkEnv(length=3), policy, monitor, threshold=1e9)
    infos, _, _ = run_episode(env, policy, pre)
    p = monitor.name
    assert {f"{p}_score", f"{p}_raw_score", f"{p}_alarm", f"{p}_inference"} <= set(infos[-1])
    assert f"{p}_episode" in infos[-1] and math.isfinite(infos[-1][f"{p}_score"])
    env.close()


# ---- a fitted monitor's threshold belongs to the data it was fitted on
FITTED = {"pca_kmeans": {"n_components": 3, "n_clusters": 2}, "rnd": {"epochs": 2}, "ace": {"scale": 0.01},
          "pfd": {"sigma": 0.5, "reduce": "normalized"}, "learned": {"epochs": 2}}


@pytest.mark.parametrize("name", list(FITTED))
def test_a_record_of_a_fitted_monitor_is_refused_for_a_fit_on_other_data(smolvla, reference, name, tmp_path):
    from dataclasses import replace

    from pfd_gym.calibration import CalibrationRecord

    policy, batch = smolvla

    def fitted(ref):
        m = make_monitor(name, policy, **FITTED[name])
        if getattr(m, "needs_failure_labels", False):
            return m.fit([replace(r, success=i % 2 == 0) for i, r in enumerate(ref.rollouts)])
        return m.fit(ref)

    first = fitted(reference)
    assert len(first.settings()["fitted_on"]) == 24
    path = CalibrationRecord.from_scores(range(1, 20), 0.05, first.settings()).save(tmp_path / "c.json")
    # the same set read back from disk: the same digest, the record holds
    CalibrationRecord.load(path, monitor=fitted(ReferenceSet.load(reference.save(tmp_path / "ref.pt"))))
    other = _record(policy, batch, seed=5)  # other recorded inputs, the same sizes
    with pytest.raises(ValueError, match=f"made with a {name} fitted on other data"):
        CalibrationRecord.load(path, monitor=fitted(other))
    # a record written before the digest existed is checked as before
    old = dict(first.settings())
    del old["fitted_on"]
    old_path = CalibrationRecord.from_scores(range(1, 20), 0.05, old).save(tmp_path / "old.json")
    CalibrationRecord.load(old_path, monitor=fitted(other))


def test_the_data_digest_sees_inputs_outcomes_and_tasks_and_not_the_objects(smolvla, reference):
    from dataclasses import replace

    from pfd_gym.monitors.base import data_digest

    rollouts = list(reference.rollouts)
    d = data_digest(reference)
    assert d == data_digest(rollouts) == data_digest([replace(r) for r in rollouts])
    assert d != data_digest(rollouts[::-1])
    assert d != data_digest([replace(rollouts[0], success=False), *rollouts[1:]])
    assert d != data_digest([replace(rollouts[0], meta={"task": "drawer-open-v3"}), *rollouts[1:]])
    first = rollouts[0].inferences[0]
    image = first.batch["observation.image"].clone()
    image.view(-1)[0] += 1e-6  # one pixel, by the smallest step
    changed = replace(rollouts[0], inferences=[replace(first, batch={**first.batch, "observation.image": image}),
                                                *rollouts[0].inferences[1:]])
    assert d != data_digest([changed, *rollouts[1:]])
