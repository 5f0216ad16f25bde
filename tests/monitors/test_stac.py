"""STAC: the MMD formula against a hand computation, and the monitor against the Sampling samples it scores."""

import itertools
import math

import numpy as np
import pytest
import torch
from conftest import _observation, _policy_batch, tiny_smolvla_and_preprocessor

from pfd_gym.monitors import STAC, Sampling, make_monitor
from pfd_gym.scoring import temporal_mmd


def mmd_by_hand(x, y, gamma):
    """Biased MMD^2 with k(a, b) = exp(-gamma |a - b|^2), by explicit double sums over python lists."""
    def k(a, b):
        return math.exp(-gamma * sum((p - q) ** 2 for p, q in zip(a, b)))

    def mean(u, v):
        return sum(k(a, b) for a, b in itertools.product(u, v)) / (len(u) * len(v))

    return mean(x, x) + mean(y, y) - 2 * mean(x, y)


def test_temporal_mmd_is_the_mmd_of_the_overlapping_steps_by_hand():
    g = torch.Generator().manual_seed(0)
    prev, cur = torch.randn(3, 4, 2, generator=g), torch.randn(3, 4, 2, generator=g) + 0.5
    shift = 1
    x = [prev[i, shift:].flatten().tolist() for i in range(3)]  # steps 1..3 of the previous chunk
    y = [cur[i, : 4 - shift].flatten().tolist() for i in range(3)]  # steps 0..2 of the current one
    assert float(temporal_mmd(prev, cur, shift, gamma=0.3)) == pytest.approx(mmd_by_hand(x, y, 0.3), abs=1e-12)
    pooled = x + y
    sq = [sum((p - q) ** 2 for p, q in zip(a, b)) for a, b in itertools.product(pooled, pooled)]
    gamma = 1 / (2 * float(np.median([s for s in sq if s > 0])))
    assert float(temporal_mmd(prev, cur, shift)) == pytest.approx(mmd_by_hand(x, y, gamma), abs=1e-12)
    # only the kept dims count: dim 1 alone
    x1 = [prev[i, shift:, 1].tolist() for i in range(3)]
    y1 = [cur[i, : 4 - shift, 1].tolist() for i in range(3)]
    assert float(temporal_mmd(prev, cur, shift, gamma=0.3, dims=[1])) == pytest.approx(mmd_by_hand(x1, y1, 0.3))


def test_temporal_mmd_refuses_chunks_that_do_not_overlap():
    a = torch.zeros(2, 4, 1)
    with pytest.raises(ValueError, match="shift must be in"):
        temporal_mmd(a, a, shift=4)
    assert float(temporal_mmd(a, a, shift=2)) == 0.0  # all points equal: no bandwidth, no discrepancy


def _batches(n, seed=0):
    policy, pre = tiny_smolvla_and_preprocessor()
    return policy, [_policy_batch(pre, _observation(1, seed=seed + t)) for t in range(n)]


@pytest.fixture(scope="module")
def episode():
    policy, batches = _batches(3)
    shape = STAC(policy, shift=5).adapter.noise_shape(1)  # (1, H, max action dim)
    noises = [torch.randn(shape, generator=torch.Generator().manual_seed(t)) for t in range(3)]
    return policy, batches, noises


def test_the_executed_chunk_is_samplings_and_u_is_the_mmd_of_its_samples(episode):
    policy, batches, noises = episode
    stac, sampling = STAC(policy, num_samples=4, seed=7, shift=5), Sampling(policy, num_samples=4, seed=7)
    stac.reset(seed=3), sampling.reset(seed=3)
    previous = None
    for batch, noise in zip(batches, noises):
        samples = sampling.sample_chunks(batch, noise)  # (K, 1, H, d), sample 0 the policy's own chunk
        chunk, u = stac.predict(batch, noise)
        torch.testing.assert_close(chunk, samples[0], rtol=0, atol=0)
        want = 0.0 if previous is None else float(temporal_mmd(previous, samples[:, 0].double(), 5, dims=(0, 1, 2)))
        assert float(u[0]) == pytest.approx(want, rel=1e-6)
        previous = samples[:, 0].double()
    assert float(u[0]) > 0


def test_a_recorded_episode_scored_in_one_batch_equals_scoring_it_one_by_one(episode):
    policy, batches, noises = episode
    one = make_monitor("stac", policy, num_variants=4, shift=5)
    one.reset(seed=1, num_entries=1)
    by_one = [float(one.predict(b, z)[1][0]) for b, z in zip(batches, noises)]
    together = make_monitor("stac", policy, num_variants=4, shift=5)
    together.reset(seed=1, num_entries=1)
    batch = {k: torch.cat([b[k] for b in batches]) if torch.is_tensor(batches[0][k]) else
             sum((list(b[k]) for b in batches), []) for k in batches[0]}
    u = together.predict(batch, torch.cat(noises))[1]
    assert by_one[0] == 0.0 and u[0] == 0.0
    np.testing.assert_allclose(u.numpy(), by_one, rtol=1e-4)


def test_vector_entries_keep_their_own_previous_inference(episode):
    policy, batches, noises = episode
    stac = STAC(policy, num_samples=3, shift=5)
    stac.reset(seed=0, num_entries=2)
    pair = {k: torch.cat([batches[0][k], batches[1][k]]) if torch.is_tensor(batches[0][k]) else
            list(batches[0][k]) + list(batches[1][k]) for k in batches[0]}
    noise = torch.cat([noises[0], noises[1]])
    assert stac.predict(pair, noise)[1].tolist() == [0.0, 0.0]
    assert (stac.predict(pair, noise)[1] > 0).all()
    stac.reset(seed=5, entries=[1])  # entry 1 starts a new episode: nothing to compare with
    u = stac.predict(pair, noise)[1]
    assert u[0] > 0 and u[1] == 0.0


def test_bad_settings_are_refused_with_what_to_do(episode, act):
    policy = episode[0]
    with pytest.raises(ValueError, match="1 <= shift < chunk_size"):
        STAC(policy)  # the tiny policy executes its whole chunk of 10
    with pytest.raises(ValueError, match="gamma"):
        STAC(policy, shift=5, gamma="silverman")
    with pytest.raises(ValueError, match="deterministic"):
        STAC(act[0], shift=5)
