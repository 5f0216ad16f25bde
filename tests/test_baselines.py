import math

import numpy as np
import pytest
import torch

from pfd_gym import PFD, PFDMonitorWrapper
from pfd_gym.evaluation import calibrate_and_evaluate, max_scores, windowed
from pfd_gym.metrics import summarize
from pfd_gym.monitors import ACE, RND, PCAKMeans, Recorder, ReferenceSet, Sampling, score_rollouts

from test_wrapper import BlinkEnv, run_episode  # noqa: F401  (a non-manipulation env)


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
def test_sampling_is_zero_for_identical_noise_and_positive_otherwise(smolvla):
    policy, batch = smolvla
    noise = _noise(policy)
    sampling = Sampling(policy, num_samples=4, mode="sequential")
    sampling.extra_noise = lambda z0: z0[None].repeat(3, 1, 1, 1)
    assert torch.equal(sampling.predict(dict(batch), noise=noise)[1], torch.zeros(2))
    _, u = Sampling(policy, num_samples=4).predict(dict(batch), noise=noise)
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


def test_embedding_monitors_fit_on_a_reference_set(smolvla, reference):
    policy, batch = smolvla
    for monitor in (PCAKMeans(policy, n_components=3, n_clusters=2), RND(policy, epochs=5)):
        monitor.fit(reference)
        _, u = monitor.predict(dict(batch), noise=_noise(policy))
        assert u.shape == (2,) and torch.isfinite(u).all()


# ---- every monitor: executed chunk unchanged, same downstream functions, the wrapper's prefix
def _monitors(policy, reference):
    return [
        PFD(policy, sigma=0.5),
        Sampling(policy, num_samples=5),
        ACE(policy, num_samples=5).fit(reference),
        PCAKMeans(policy, n_components=3, n_clusters=2).fit(reference),
        RND(policy, epochs=2).fit(reference),
    ]


def test_every_monitor_executes_the_unmonitored_chunk(smolvla, reference):
    policy, batch = smolvla
    noise = _noise(policy)
    expected = policy.predict_action_chunk(dict(batch), noise=noise)
    for monitor in _monitors(policy, reference):
        chunk, u = monitor.predict(dict(batch), noise=noise)
        assert torch.equal(chunk, expected), monitor.name
        assert u.shape == (2,) and torch.isfinite(u).all(), monitor.name


def test_every_monitor_goes_through_the_same_window_threshold_and_metrics(smolvla, reference):
    policy, _ = smolvla
    for monitor in _monitors(policy, reference):
        raw = score_rollouts(monitor, reference.rollouts)
        cal = raw * 10  # 20 calibration rollouts (enough for alpha = 0.05)
        out = calibrate_and_evaluate(cal, raw, [False, True], alpha=0.05, window=5)
        # N = 20 -> k = ceil(21 * 0.95) = 20: the largest calibration U_max
        threshold = float(np.sort(max_scores(windowed(cal, 5)))[19])
        np.testing.assert_equal(out, summarize(windowed(raw, 5), [False, True], threshold))


def test_the_wrapper_takes_any_monitor_with_its_prefix(smolvla, reference):
    policy, _ = smolvla
    from pfd_gym.policies import make_processors

    pre, _ = make_processors(policy.config)
    for monitor in _monitors(policy, reference):
        env = PFDMonitorWrapper(BlinkEnv(length=3), policy, monitor, threshold=1e9)
        infos, _, _ = run_episode(env, policy, pre)
        p = monitor.name
        assert {f"{p}_score", f"{p}_raw_score", f"{p}_alarm", f"{p}_inference"} <= set(infos[-1])
        assert f"{p}_episode" in infos[-1] and math.isfinite(infos[-1][f"{p}_score"])
        env.close()
