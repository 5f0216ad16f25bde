"""PFD on real pi0 / pi0.5 forward passes (lerobot's own classes, shrunken at build time).

The policies come from ``pfd_gym.policies.tiny_pi``: lerobot's ``PI0Policy`` /
``PI05Policy`` with a 4-layer Gemma pair and a 2-layer SigLIP (the sizes are
patched in only while the model is constructed) and lerobot's own processors
with a local tokenizer.  Every forward below is lerobot's code.
"""

import pytest
import torch
import torch.nn.functional as F
from conftest import assert_same_weights, explicitly_perturbed_chunks, hook_count, snapshot
from torch import nn

from pfd_gym import PFD
from pfd_gym.monitors.sampling import Sampling
from pfd_gym.policies.tiny_pi import make_tiny_pi_policy, make_tiny_pi_processors, tiny_pi_config

KINDS = ["pi0", "pi05"]
B = 2
LM = "model.paligemma_with_expert.paligemma.model.language_model"


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """The matrices here are tiny: on a shared 2-core machine a second BLAS thread costs 10x the compute."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module", params=KINDS)
def pi(request):
    """(policy, pre-processed batch of 2, noise) for a small random-weight pi0 or pi0.5."""
    kind = request.param
    config = tiny_pi_config(kind)
    torch.manual_seed(0)
    policy = make_tiny_pi_policy(config).eval()
    pre, _ = make_tiny_pi_processors(config)
    g = torch.Generator().manual_seed(1)
    obs = {
        "observation.image": torch.rand(B, 3, 32, 32, generator=g),
        "observation.state": torch.rand(B, 4, generator=g) * 2 - 1,
        "task": ["open the drawer", "push the puck to the goal"],
    }
    batch = {k: v for k, v in pre(obs).items() if k.startswith("observation") or k == "task"}
    noise = torch.randn(B, config.chunk_size, config.max_action_dim, generator=g)
    return policy, batch, noise


def _language_model(policy):
    return policy.get_submodule(LM)


def _expected_targets(policy):
    """docs/method.md item 2: every language-model layer's down_proj but the first."""
    return [f"{LM}.layers.{i}.mlp.down_proj" for i in range(1, len(_language_model(policy).layers))]


def test_the_build_is_small_and_real(pi):
    policy, batch, _ = pi
    assert type(policy).__name__ in ("PI0Policy", "PI05Policy")
    assert sum(p.numel() for p in policy.parameters()) < 1_000_000
    tokens = batch["observation.language.tokens"]
    assert tokens.shape[0] == B and tokens.max() < _language_model(policy).embed_tokens.num_embeddings
    assert len(_expected_targets(policy)) == 3


def test_hooks_fire_exactly_on_the_preset_targets(pi):
    """Every nn.Linear of the language model: was its output changed, by how many hooks, in which pass."""
    policy, batch, noise = pi
    K = 4
    calls = []

    def watch(name):
        def pre_hook(module, args):
            x = args[0]
            others = len(module._forward_hooks)  # hooks present now: PFD's, if any

            def after(mod, a, out):  # registered last, so it sees the output after PFD's hook
                handle.remove()
                ref = F.linear(x, mod.weight, mod.bias)
                rows = out.shape[0]
                per_copy = [not torch.equal(o, r) for o, r in zip(out.split(B), ref.split(B))]
                calls.append((name, rows, others, per_copy))

            handle = module.register_forward_hook(after)

        return pre_hook

    linears = {n: m for n, m in _language_model(policy).named_modules() if isinstance(m, nn.Linear)}
    handles = [m.register_forward_pre_hook(watch(f"{LM}.{n}")) for n, m in linears.items()]
    try:
        PFD(policy, sigma=0.5, num_variants=K).predict(dict(batch), noise=noise)
    finally:
        for h in handles:
            h.remove()

    targets = _expected_targets(policy)
    names = [f"{LM}.{n}" for n in linears]
    # The language model runs on the prefix only (the expert denoises on its KV cache): once per pass,
    # variant 0 alone at batch B, then the K-1 perturbed variants together.
    assert sorted(c[0] for c in calls) == sorted(names * 2)
    for name in names:
        (base_rows, base_hooks, base_changed), (rows, hooks, changed) = [c[1:] for c in calls if c[0] == name]
        assert (base_rows, rows) == (B, (K - 1) * B)
        assert base_hooks == 0 and not any(base_changed)
        if name in targets:
            assert hooks == 1 and all(changed), name
        else:
            assert hooks == 0 and not any(changed), name


@pytest.mark.parametrize("mode", ["batched", "sequential"])
def test_executed_chunk_is_the_unmonitored_chunk_bit_for_bit(pi, mode):
    policy, batch, noise = pi
    expected = policy.predict_action_chunk(dict(batch), noise=noise)
    chunk, u = PFD(policy, sigma=0.6, num_variants=5, mode=mode).predict(dict(batch), noise=noise)
    assert chunk.shape == expected.shape == (B, 10, 4) and u.shape == (B,)
    assert torch.equal(chunk, expected)


def _untouched(policy, before, hooks):
    assert_same_weights(policy, before)
    assert hook_count(policy) == hooks
    assert "embed_prefix" not in vars(policy.model) and "prepare_state" not in vars(policy)


@pytest.mark.parametrize("mode", ["batched", "sequential"])
def test_weights_and_hooks_untouched_after_predict_and_after_an_exception(pi, mode):
    policy, batch, noise = pi
    before, hooks = snapshot(policy), hook_count(policy)
    pfd = PFD(policy, sigma=0.6, num_variants=5, mode=mode)
    pfd.predict(dict(batch), noise=noise)
    _untouched(policy, before, hooks)

    def explode(*args):
        raise RuntimeError("boom inside the action expert")

    handle = policy.model.action_out_proj.register_forward_hook(explode)
    try:
        with pytest.raises(RuntimeError, match="boom"):
            pfd.predict(dict(batch), noise=noise)
    finally:
        handle.remove()
    _untouched(policy, before, hooks)


def test_sigma_zero_gives_zero_and_positive_sigma_gives_positive(pi):
    policy, batch, noise = pi
    _, u0 = PFD(policy, sigma=0.0, num_variants=5).predict(dict(batch), noise=noise)
    # sigma = 0: every variant is the base model, but computed at another batch size than the executed chunk
    # (variants stacked in the batch), and some CPUs' matmul kernels round by shape (CI saw u = 1e-15)
    assert torch.allclose(u0, torch.zeros_like(u0), rtol=0, atol=1e-10)
    _, u = PFD(policy, sigma=0.6, num_variants=5).predict(dict(batch), noise=noise)
    assert (u > 0).all()


def test_batched_equals_sequential(pi):
    policy, batch, noise = pi
    out = {
        (mode, exact): PFD(policy, sigma=0.6, num_variants=5, seed=3, mode=mode, exact_base=exact).variant_chunks(
            dict(batch), noise
        )
        for mode, exact in (("batched", True), ("batched", False), ("sequential", True))
    }
    assert out["batched", True].shape == (5, B, 10, 4)
    for key in [("batched", True), ("batched", False)]:  # K-1 variants in one pass, then all K in one pass
        torch.testing.assert_close(out[key], out["sequential", True], rtol=1e-5, atol=1e-6)


def _vision_calls(policy):
    rows = []
    handle = policy.model.paligemma_with_expert.paligemma.model.vision_tower.register_forward_hook(
        lambda mod, args, out: rows.append(args[0].shape[0])
    )
    return rows, handle


@pytest.mark.parametrize("mode", ["batched", "sequential"])
def test_the_vision_tower_runs_once_per_predict(pi, mode):
    policy, batch, noise = pi
    pfd = PFD(policy, sigma=0.6, num_variants=5, mode=mode)
    assert pfd.adapter.can_share_prefix(_expected_targets(policy))
    rows, handle = _vision_calls(policy)
    try:
        pfd.predict(dict(batch), noise=noise)
    finally:
        handle.remove()
    assert rows == [B]


def test_shared_prefix_chunks_equal_unshared_chunks(pi):
    """Without a fan-out point (``fanout_prefixes = ()``) the batch is repeated and SigLIP runs per pass."""
    policy, batch, noise = pi
    shared = PFD(policy, sigma=0.6, num_variants=5, seed=1)
    unshared = PFD(policy, sigma=0.6, num_variants=5, seed=1)
    unshared.adapter.fanout_prefixes = ()
    rows, handle = _vision_calls(policy)
    try:
        with_sharing = shared.variant_chunks(dict(batch), noise)
        calls_shared = list(rows)
        rows.clear()
        without = unshared.variant_chunks(dict(batch), noise)
    finally:
        handle.remove()
    assert calls_shared == [B] and rows == [B, 4 * B]
    assert torch.equal(with_sharing[0], without[0])  # variant 0: the same unmonitored computation
    torch.testing.assert_close(with_sharing, without, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(with_sharing[1], with_sharing[0])


def test_sampling_shares_the_prefix_too(pi):
    """Sampling's K noises on one shared prefix: same scores as with the batch repeated."""
    policy, batch, noise = pi
    expected = policy.predict_action_chunk(dict(batch), noise=noise)
    shared, unshared = Sampling(policy, num_samples=4, seed=2), Sampling(policy, num_samples=4, seed=2)
    unshared.adapter.fanout_prefixes = ()
    rows, handle = _vision_calls(policy)
    try:
        chunk, u = shared.predict(dict(batch), noise=noise)
    finally:
        handle.remove()
    _, u_unshared = unshared.predict(dict(batch), noise=noise)
    assert rows == [B] and torch.equal(chunk, expected) and (u > 0).all()
    torch.testing.assert_close(u, u_unshared, rtol=1e-4, atol=1e-8)


@pytest.mark.parametrize("targets", ["auto", "explicit"])
def test_hooked_variants_equal_explicit_weight_perturbations(pi, targets):
    """W0 + sigma / sqrt(d_in) * A_k @ B_k.T formed explicitly in a copy of the policy gives each variant's chunk."""
    policy, batch, noise = pi
    spec = "auto" if targets == "auto" else _expected_targets(policy)
    pfd = PFD(policy, sigma=0.6, num_variants=3, targets=spec, seed=5)
    pfd.reset(seed=2)
    hooked = pfd.variant_chunks(dict(pfd.adapter.prepare(batch)), noise)
    explicit = explicitly_perturbed_chunks(policy, pfd, batch, noise)
    assert (hooked[1:] - hooked[0]).abs().max() > 1e-4
    torch.testing.assert_close(hooked, explicit, rtol=1e-4, atol=1e-5)
