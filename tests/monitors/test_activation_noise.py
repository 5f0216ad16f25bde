"""Activation noise (the second perturbation family): PFD's protocol with Gaussian noise on the targets' outputs."""

import numpy as np
import pytest
import torch
from conftest import _observation, _policy_batch, assert_same_weights, hook_count, raising_inside, snapshot

from pfd_gym.monitors import MONITORS, ActivationNoise, AsyncMonitor, NotFittedError, make_monitor
from pfd_gym.perturb import episode_generator, resolve_targets
from pfd_gym.policies import make_processors
from pfd_gym.scoring import chunk_variance


def _noise(policy, batch_size=2, seed=0):
    cfg = policy.config
    return torch.randn(batch_size, cfg.chunk_size, cfg.max_action_dim, generator=torch.Generator().manual_seed(seed))


def _untouched(policy):
    return hook_count(policy) == 0 and "embed_prefix" not in vars(policy.model) and "_get_action_chunk" not in vars(policy)


# ---- the documented protocol (docs/method.md, "Activation noise"), written out independently of the package
def row_seeds_by_hand(seed, episode, batch):
    """This inference's seed of every row, for the first inference of the episode, one entry for the batch."""
    g = episode_generator(seed, episode)
    return [int(torch.randint(0, 2**62, (1,), generator=g)) for _ in range(batch)]


def eps_by_hand(shape, row_seed, target, call, variant):
    state = np.random.SeedSequence([row_seed, target, call, variant]).generate_state(1, dtype=np.uint64)[0]
    return torch.randn(shape, generator=torch.Generator().manual_seed(int(state >> 1)))


def noisy_by_hand(h, sigma, eps):
    """h (N, d) of one row plus sigma times its per-token RMS times eps."""
    return h + sigma * h.pow(2).mean(-1, keepdim=True).sqrt() * eps


def hand_made_variant_chunks(policy, monitor, batch, noise, seeds):
    """Variant k's chunk from the plain policy with a hook on each target that adds the documented noise.

    Each variant runs alone at batch B, through ``predict_action_chunk``: no monitor code is involved.
    """
    chunks = [policy.predict_action_chunk(dict(batch), **({"noise": noise} if noise is not None else {}))]
    for k in range(1, monitor.num_variants):
        handles = []
        for index, name in enumerate(monitor.target_names):
            dim = monitor.batch_dims[name]

            def hook(module, args, out, index=index, dim=dim, calls=[0]):
                out = out.movedim(dim, 0).clone()
                for b in range(out.shape[0]):
                    eps = eps_by_hand(out[b].shape, seeds[b], index, calls[0], k)
                    out[b] = noisy_by_hand(out[b], monitor.sigma, eps)
                calls[0] += 1
                return out.movedim(0, dim)

            handles.append(policy.get_submodule(name).register_forward_hook(hook))
        try:
            chunks.append(policy.predict_action_chunk(dict(batch), **({"noise": noise} if noise is not None else {})))
        finally:
            for h in handles:
                h.remove()
    return torch.stack(chunks)


@pytest.mark.parametrize("mode", ["batched", "sequential"])
@pytest.mark.parametrize("size", [1, 2])
def test_executed_chunk_is_the_unmonitored_chunk_bit_for_bit(smolvla, act, mode, size):
    for policy, batch, noise in ((*smolvla, _noise(smolvla[0], size)), (*act, None)):
        batch = {k: v[:size] for k, v in batch.items()}
        expected = policy.predict_action_chunk(dict(batch), **({"noise": noise} if noise is not None else {}))
        chunk, u = ActivationNoise(policy, sigma=0.5, mode=mode).predict(dict(batch), noise=noise)
        assert chunk.shape == expected.shape and u.shape == (size,)
        assert torch.equal(chunk, expected)
        assert (u > 0).all()


@pytest.mark.parametrize("fixture", ["smolvla", "act"])
def test_batched_equals_sequential(fixture, request):
    """The noise of a variant does not depend on which variants share its pass."""
    policy, batch = request.getfixturevalue(fixture)
    noise = _noise(policy) if fixture == "smolvla" else None
    out = {}
    for mode, exact in (("batched", True), ("batched", False), ("sequential", True)):
        monitor = ActivationNoise(policy, sigma=0.3, mode=mode, seed=4, exact_base=exact)
        out[mode, exact] = monitor.variant_chunks(dict(monitor.adapter.prepare(batch)), noise)
    assert (out["sequential", True][1:] - out["sequential", True][0]).abs().max() > 1e-4  # well above the tolerance
    for key in [("batched", True), ("batched", False)]:
        torch.testing.assert_close(out[key], out["sequential", True], rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(chunk_variance(out[key]), chunk_variance(out["sequential", True]))


def test_reproducible_per_seed_and_episode_fresh_noise_at_each_inference(smolvla):
    policy, batch = smolvla
    noise = _noise(policy)

    def scores(seed, episode, n=2):
        monitor = ActivationNoise(policy, sigma=0.5, seed=seed)
        monitor.reset(episode)
        return [monitor.predict(dict(batch), noise=noise)[1] for _ in range(n)]

    first, second = scores(0, 3)
    again = scores(0, 3)
    assert torch.equal(first, again[0]) and torch.equal(second, again[1])  # the same episode replays exactly
    assert not torch.allclose(first, second)  # the same inputs at the next inference: other noise
    assert not torch.allclose(first, scores(1, 3)[0])
    assert not torch.allclose(first, scores(0, 4)[0])
    # a reset to the same episode starts its noise stream again
    monitor = ActivationNoise(policy, sigma=0.5, seed=0)
    monitor.reset(3)
    monitor.predict(dict(batch), noise=noise)
    monitor.reset(3)
    assert torch.equal(monitor.predict(dict(batch), noise=noise)[1], first)


@pytest.mark.parametrize("fixture", ["smolvla", "act"])
def test_sigma_zero_gives_zero(fixture, request):
    policy, batch = request.getfixturevalue(fixture)
    noise = _noise(policy) if fixture == "smolvla" else None
    for mode in ("batched", "sequential"):
        _, u = ActivationNoise(policy, sigma=0.0, mode=mode).predict(dict(batch), noise=noise)
        # sigma = 0: every variant is the base model, but computed at another batch size than the executed chunk
        # (variants stacked in the batch), and some CPUs' matmul kernels round by shape (CI saw u = 1e-15)
        assert torch.allclose(u, torch.zeros_like(u), rtol=0, atol=1e-10)


@pytest.mark.parametrize("mode", ["batched", "sequential"])
def test_the_added_term_on_one_layer_is_sigma_times_the_token_rms_times_eps(smolvla, mode):
    """Hand check on one target: the hook adds sigma * rms(h) * eps to its output h, with eps drawn as documented,
    in the perturbed variants only."""
    policy, batch = smolvla
    name = "model.vlm_with_expert.vlm.model.text_model.layers.2.mlp.down_proj"
    sigma, K, seed, episode = 0.2, 3, 5, 11
    monitor = ActivationNoise(policy, sigma=sigma, num_variants=K, targets=[name], seed=seed, mode=mode)
    monitor.reset(episode)
    raw, final = [], []
    # registered before the monitor's hook, so it sees h; the MLP returns the down-projection's output as hooked
    # (cloned: SmolVLA adds the residual to it in place)
    h1 = policy.get_submodule(name).register_forward_hook(lambda m, a, o: raw.append(o.detach().clone()))
    h2 = policy.get_submodule(name.rsplit(".", 1)[0]).register_forward_hook(
        lambda m, a, o: final.append(o.detach().clone()))
    try:
        monitor.variant_chunks(dict(monitor.adapter.prepare(batch)), _noise(policy))
    finally:
        h1.remove()
        h2.remove()
    B = 2
    seeds = row_seeds_by_hand(seed, episode, B)
    # one call of the layer per pass: variant 0 alone, then the perturbed variants (together or one by one)
    raw, final = torch.cat(raw), torch.cat(final)
    assert raw.shape[0] == K * B
    assert torch.equal(final[:B], raw[:B])  # variant 0 untouched
    ratios = []
    for k in range(1, K):
        for b in range(B):
            h, noisy = raw[k * B + b], final[k * B + b]
            eps = eps_by_hand(h.shape, seeds[b], 0, 0, k)
            rms = h.pow(2).mean(-1, keepdim=True).sqrt()
            torch.testing.assert_close(noisy - h, sigma * rms * eps, rtol=1e-4, atol=1e-5)
            ratios.append(((noisy - h).pow(2).mean(-1).sqrt() / rms.squeeze(-1)).mean().item())
    # per token, the noise's RMS is sigma times the activation's (up to the chi distribution of d = 128 draws)
    assert all(abs(r / sigma - 1) < 0.1 for r in ratios), ratios


@pytest.mark.parametrize("fixture", ["smolvla", "act"])
def test_variants_equal_a_plain_policy_with_the_documented_noise_on_the_targets_only(fixture, request):
    """Every target, every variant: the monitor's chunks are those of the policy with noise added by hand to
    the targets' outputs and nowhere else."""
    policy, batch = request.getfixturevalue(fixture)
    noise = _noise(policy) if fixture == "smolvla" else None
    monitor = ActivationNoise(policy, sigma=0.3, num_variants=4, seed=2)
    assert monitor.target_names == resolve_targets(policy)
    monitor.reset(7)
    chunks = monitor.variant_chunks(dict(monitor.adapter.prepare(batch)), noise)
    expected = hand_made_variant_chunks(policy, monitor, batch, noise, row_seeds_by_hand(2, 7, 2))
    assert (chunks[1:] - chunks[0]).abs().max() > 1e-3
    torch.testing.assert_close(chunks, expected, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("mode", ["batched", "sequential"])
def test_weights_and_hooks_untouched_after_success_and_after_an_exception(smolvla, mode):
    policy, batch = smolvla
    before, hooks = snapshot(policy), hook_count(policy)
    monitor = ActivationNoise(policy, sigma=0.5, mode=mode)
    monitor.predict(dict(batch), noise=_noise(policy))
    assert_same_weights(policy, before)
    assert hook_count(policy) == hooks and "embed_prefix" not in vars(policy.model)

    with raising_inside(policy):
        monitor.predict(dict(batch), noise=_noise(policy))
    assert_same_weights(policy, before)
    assert hook_count(policy) == hooks and "embed_prefix" not in vars(policy.model)
    # and the next inference is scored as usual
    assert (monitor.predict(dict(batch), noise=_noise(policy))[1] > 0).all()


def test_async_scores_equal_sync_scores(smolvla):
    policy, _ = smolvla
    pre, _ = make_processors(policy.config)
    inputs = [(policy._prepare_batch(_policy_batch(pre, _observation(2, seed=10 + t))), _noise(policy, seed=t))
              for t in range(3)]
    sync = ActivationNoise(policy, sigma=0.5, seed=3)
    sync.reset(seed=7)
    expected = [sync.predict_prepared(dict(b), z) for b, z in inputs]
    unmonitored = [policy.predict_action_chunk(dict(b), noise=z) for b, z in inputs]
    with AsyncMonitor(ActivationNoise(policy, sigma=0.5, seed=3)) as monitor:
        monitor.reset(seed=7)
        out = [monitor.predict_prepared(dict(b), z) for b, z in inputs]  # several in flight at once
        for (chunk, pending), (_, u), base in zip(out, expected, unmonitored):
            assert torch.equal(chunk, base)
            assert torch.equal(pending.result(), u)
    assert not monitor.running and _untouched(policy)


def test_per_entry_episodes_match_single_stream_episodes(smolvla):
    policy, batch = smolvla
    noise = _noise(policy)
    monitor = ActivationNoise(policy, sigma=0.5, seed=2)
    monitor.reset(seed=10, num_entries=2)
    u = monitor.predict(dict(batch), noise=noise)[1]
    for i in range(2):
        single = ActivationNoise(policy, sigma=0.5, seed=2)
        single.reset(seed=10 + i)
        one = {k: v[i : i + 1] for k, v in batch.items()}
        torch.testing.assert_close(single.predict(one, noise=noise[i : i + 1])[1], u[i : i + 1])


def test_inferences_of_one_episode_scored_as_one_batch_score_as_one_by_one(smolvla):
    """What `score_rollouts` relies on: with one entry the rows draw their seeds in order from its stream, so
    inference t gets the t-th draw however the episode's inferences are batched."""
    policy, batch = smolvla
    noise = _noise(policy)
    monitor = ActivationNoise(policy, sigma=0.5, seed=1)
    monitor.reset(seed=6, num_entries=1)
    together = monitor.predict(dict(batch), noise=noise)[1]
    monitor.reset(seed=6, num_entries=1)
    one_by_one = torch.cat([
        monitor.predict({k: v[i : i + 1] for k, v in batch.items()}, noise=noise[i : i + 1])[1] for i in range(2)
    ])
    torch.testing.assert_close(together, one_by_one)


def test_reduce_is_pfds_option(smolvla):
    policy, batch = smolvla
    noise = _noise(policy)
    chunks = ActivationNoise(policy, sigma=0.5, seed=1).variant_chunks(dict(policy._prepare_batch(batch)), noise)
    _, u = ActivationNoise(policy, sigma=0.5, seed=1, reduce="position").predict(dict(batch), noise=noise)
    torch.testing.assert_close(u, chunk_variance(chunks, "position"))
    with pytest.raises(NotFittedError):
        ActivationNoise(policy, reduce="normalized").predict(dict(batch), noise=noise)
    with pytest.raises(ValueError, match="reduce must be one of"):
        ActivationNoise(policy, reduce="l2")


def test_factory_settings_and_errors(smolvla, act):
    policy, batch = smolvla
    assert MONITORS["activation_noise"] is ActivationNoise
    monitor = make_monitor("activation_noise", policy, num_variants=3, sigma=0.2)
    assert monitor.num_variants == 3 and monitor.extra_bytes == 0
    settings = monitor.settings()
    assert settings["name"] == "activation_noise" and settings["sigma"] == 0.2
    assert settings["targets"] == resolve_targets(policy)
    assert make_monitor("activation_noise", policy).sigma == 0.1  # the documented default
    with pytest.raises(ValueError, match="num_variants"):
        ActivationNoise(policy, num_variants=1)
    with pytest.raises(ValueError, match="sigma"):
        ActivationNoise(policy, sigma=-1)
    with pytest.raises(ValueError, match="mode"):
        ActivationNoise(policy, mode="parallel")
    with pytest.raises(ValueError, match="matches no nn.Linear"):
        ActivationNoise(policy, targets=["no.such.layer"])
    # ACT's encoder is sequence-first: forcing batch axis 0 must raise, not noise the wrong rows
    act_policy, act_batch = act
    with pytest.raises(RuntimeError, match="activation-noise target.*pass batch_dim=1"):
        ActivationNoise(act_policy, sigma=0.3, num_variants=3, batch_dim=0).predict(dict(act_batch))
    assert hook_count(act_policy) == 0
