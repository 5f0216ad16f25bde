import pytest
import torch
from conftest import assert_same_weights, explicitly_perturbed_chunks, hook_count, raising_inside, snapshot

from pfd_gym import PFD
from pfd_gym.memory import allocated_bytes, cpu_allocator_available
from pfd_gym.perturb import resolve_targets
from pfd_gym.scoring import chunk_variance


def _noise(policy, batch_size=2, seed=0):
    cfg = policy.config
    return torch.randn(batch_size, cfg.chunk_size, cfg.max_action_dim, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("mode", ["batched", "sequential"])
@pytest.mark.parametrize("size", [1, 2])
def test_executed_chunk_is_the_unmonitored_chunk_bit_for_bit(smolvla, mode, size):
    policy, batch = smolvla
    batch = {k: v[:size] for k, v in batch.items()}
    noise = _noise(policy, batch_size=size)
    expected = policy.predict_action_chunk(dict(batch), noise=noise)
    chunk, u = PFD(policy, sigma=0.5, mode=mode).predict(dict(batch), noise=noise)
    assert chunk.shape == expected.shape == (size, 10, 4) and u.shape == (size,)
    assert torch.equal(chunk, expected)


def test_all_variants_in_one_pass_match_up_to_rounding(smolvla):
    policy, batch = smolvla
    noise = _noise(policy)
    exact = PFD(policy, sigma=0.5).variant_chunks(dict(batch), noise)
    one_pass = PFD(policy, sigma=0.5, exact_base=False).variant_chunks(dict(batch), noise)
    torch.testing.assert_close(one_pass, exact, rtol=1e-5, atol=1e-6)


def test_executed_chunk_without_noise_follows_the_global_rng(smolvla):
    """With no noise given, z0 is drawn as the policy draws it: same seed, same chunk."""
    policy, batch = smolvla
    torch.manual_seed(3)
    expected = policy.predict_action_chunk(dict(batch))
    torch.manual_seed(3)
    chunk, _ = PFD(policy, sigma=0.5).predict(dict(batch))
    assert torch.equal(chunk, expected)


def test_sigma_zero_gives_zero_and_positive_sigma_gives_positive(smolvla):
    policy, batch = smolvla
    noise = _noise(policy)
    _, u0 = PFD(policy, sigma=0.0).predict(dict(batch), noise=noise)
    # sigma = 0: every variant is the base model, but computed at another batch size than the executed chunk
    # (variants stacked in the batch), and some CPUs' matmul kernels round by shape (CI saw u = 1e-15)
    assert torch.allclose(u0, torch.zeros_like(u0), rtol=0, atol=1e-10)
    _, u = PFD(policy, sigma=0.5).predict(dict(batch), noise=noise)
    assert (u > 0).all()


def test_same_seed_same_score_other_seed_or_episode_other_score(smolvla):
    policy, batch = smolvla
    noise = _noise(policy)

    def score(seed, episode=None):
        pfd = PFD(policy, sigma=0.5, seed=seed)
        pfd.reset(episode)
        return pfd.predict(dict(batch), noise=noise)[1]

    assert torch.equal(score(0), score(0))
    assert not torch.allclose(score(0), score(1))
    assert not torch.allclose(score(0, episode=0), score(0, episode=1))


def test_factors_stay_fixed_within_an_episode_and_change_at_reset(smolvla):
    policy, batch = smolvla
    noise = _noise(policy)
    pfd = PFD(policy, sigma=0.5)
    pfd.reset()
    first = pfd.predict(dict(batch), noise=noise)[1]
    assert torch.equal(first, pfd.predict(dict(batch), noise=noise)[1])
    pfd.reset()
    assert not torch.allclose(first, pfd.predict(dict(batch), noise=noise)[1])
    assert pfd.episode == 1


@pytest.mark.parametrize("fixture", ["smolvla", "act"])
def test_batched_equals_sequential(fixture, request):
    policy, batch = request.getfixturevalue(fixture)
    noise = _noise(policy) if fixture == "smolvla" else None
    out = {}
    for mode, exact in (("batched", True), ("batched", False), ("sequential", True)):
        pfd = PFD(policy, sigma=0.3, mode=mode, seed=4, exact_base=exact)
        out[mode, exact] = pfd.variant_chunks(dict(pfd.adapter.prepare(batch)), noise)
    for key in [("batched", True), ("batched", False)]:
        torch.testing.assert_close(out[key], out["sequential", True], rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(chunk_variance(out[key]), chunk_variance(out["sequential", True]))


def test_act_is_monitored_deterministically(act):
    policy, batch = act
    expected = policy.predict_action_chunk(dict(batch))
    pfd = PFD(policy, sigma=0.05)
    assert not pfd.adapter.stochastic and set(pfd.batch_dims.values()) == {1}
    chunk, u = pfd.predict(dict(batch))
    assert torch.equal(chunk, expected) and (u > 0).all()
    assert torch.equal(u, pfd.predict(dict(batch))[1])


@pytest.mark.parametrize("mode", ["batched", "sequential"])
def test_weights_and_hooks_untouched_after_success_and_after_an_exception(smolvla, mode):
    policy, batch = smolvla
    before, hooks = snapshot(policy), hook_count(policy)
    pfd = PFD(policy, sigma=0.5, mode=mode)
    pfd.predict(dict(batch), noise=_noise(policy))
    assert_same_weights(policy, before)
    assert hook_count(policy) == hooks and "embed_prefix" not in vars(policy.model)

    with raising_inside(policy):
        pfd.predict(dict(batch), noise=_noise(policy))
    assert_same_weights(policy, before)
    assert hook_count(policy) == hooks and "embed_prefix" not in vars(policy.model)


@pytest.mark.skipif(not cpu_allocator_available(), reason="needs glibc's mallinfo2")
@pytest.mark.parametrize("entries", [1, 3])
def test_memory_held_is_one_copy_of_the_factors(smolvla, entries):
    """Measured with the allocator: what a monitor holds after reset and predict is its factors, once."""
    policy, batch = smolvla
    batch = {k: v[:1] if isinstance(v, torch.Tensor) else v[:1] for k, v in batch.items()}
    expected = 0
    for name in resolve_targets(policy):
        d_out, d_in = policy.get_submodule(name).weight.shape
        r = min(64, d_out, d_in)
        expected += 4 * entries * r * (d_out + d_in) * 4  # K-1 = 4 variants, float32
    many = {k: (v.repeat(entries, *[1] * (v.ndim - 1)) if isinstance(v, torch.Tensor) else v * entries)
            for k, v in batch.items()}
    warm = PFD(policy, sigma=0.5)
    warm.reset(num_entries=entries)
    warm.predict(dict(many), noise=_noise(policy, entries))  # first-call allocations at this batch size
    del warm
    before = allocated_bytes()
    pfd = PFD(policy, sigma=0.5, rank=64, num_variants=5)
    pfd.reset(num_entries=entries)
    pfd.predict(dict(many), noise=_noise(policy, entries))
    held = allocated_bytes() - before
    assert pfd.extra_bytes == expected
    assert abs(held - expected) < 0.1 * expected, (held, expected)


def test_bad_arguments_get_clear_errors(smolvla):
    policy, batch = smolvla
    with pytest.raises(ValueError, match="num_variants"):
        PFD(policy, num_variants=1)
    with pytest.raises(ValueError, match="mode"):
        PFD(policy, mode="parallel")


def test_per_entry_episodes_match_single_stream_episodes(smolvla):
    """Entry i of a batch with its own episode scores as a batch of one in that episode."""
    policy, batch = smolvla
    noise = _noise(policy)
    pfd = PFD(policy, sigma=0.5, seed=2)
    pfd.reset(seed=10, num_entries=2)  # entries get episodes 10 and 11
    assert pfd.episodes == [10, 11]
    u = pfd.predict(dict(batch), noise=noise)[1]
    for i in range(2):
        single = PFD(policy, sigma=0.5, seed=2)
        single.reset(seed=10 + i)
        one = {k: (v[i : i + 1] if isinstance(v, torch.Tensor) else v[i : i + 1]) for k, v in batch.items()}
        torch.testing.assert_close(single.predict(one, noise=noise[i : i + 1])[1], u[i : i + 1])
    # resetting one entry leaves the other's factors alone
    pfd.reset(entries=[1])
    assert pfd.episodes[0] == 10 and pfd.episodes[1] == 12
    u2 = pfd.predict(dict(batch), noise=noise)[1]
    assert u2[0] == u[0] and u2[1] != u[1]
    with pytest.raises(ValueError, match="reset\\(num_entries=2\\)"):
        pfd.reset(num_entries=3)
        pfd.predict(dict(batch), noise=noise)


@pytest.mark.parametrize("num_variants", [3, 5])
@pytest.mark.parametrize("fixture", ["smolvla", "act"])
@pytest.mark.parametrize("targets", ["auto", "explicit"])
def test_hooked_variants_equal_explicit_weight_perturbations(fixture, targets, num_variants, request):
    """W0 + sigma / sqrt(d_in) * A_k @ B_k.T formed explicitly gives the hooked variant's chunk, for every
    preset, whether the targets come from the preset or are the same names given as a list."""
    policy, batch = request.getfixturevalue(fixture)
    noise = _noise(policy) if fixture == "smolvla" else None
    spec = "auto" if targets == "auto" else list(resolve_targets(policy))
    sigma = 0.5 if fixture == "smolvla" else 0.3
    for mode in ("batched", "sequential"):
        pfd = PFD(policy, sigma=sigma, num_variants=num_variants, targets=spec, seed=7, mode=mode)
        pfd.reset(seed=3)
        hooked = pfd.variant_chunks(dict(pfd.adapter.prepare(batch)), noise)
        explicit = explicitly_perturbed_chunks(policy, pfd, batch, noise)
        assert (hooked[1:] - hooked[0]).abs().max() > 1e-3  # the perturbation does something
        torch.testing.assert_close(hooked, explicit, rtol=1e-4, atol=1e-5)


def test_a_batch_axis_that_does_not_hold_the_variants_is_refused(act):
    """ACT's encoder is sequence-first: forcing batch axis 0 must raise, not perturb the wrong rows."""
    policy, batch = act
    pfd = PFD(policy, sigma=0.3, num_variants=3, targets=list(resolve_targets(policy)), batch_dim=0)
    with pytest.raises(RuntimeError, match="pass batch_dim=1"):
        pfd.predict(dict(batch))
