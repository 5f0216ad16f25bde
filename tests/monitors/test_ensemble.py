"""The ensemble monitor: the executed chunk is the policy's own, u is the members' variance by hand."""

import pytest
import torch
from conftest import assert_same_weights, snapshot

from pfd_gym.monitors import Ensemble, make_monitor
from pfd_gym.policies import make_policy_from_config, tiny_act_config, tiny_smolvla_config


@pytest.fixture(scope="module")
def members():
    torch.manual_seed(1)
    return [make_policy_from_config(tiny_smolvla_config()) for _ in range(3)]


def test_the_executed_chunk_is_the_policys_and_u_the_variance_of_all_chunks_by_hand(smolvla, members):
    policy, batch = smolvla
    noise = torch.randn(2, 10, policy.config.max_action_dim, generator=torch.Generator().manual_seed(0))
    expected = policy.predict_action_chunk(dict(batch), noise=noise)
    before = [snapshot(m) for m in members]
    chunk, u = Ensemble(policy, members).predict(dict(batch), noise=noise)
    assert torch.equal(chunk, expected)
    chunks = [expected] + [m.predict_action_chunk(dict(batch), noise=noise) for m in members]  # (B, H, d) each
    B, H, d = expected.shape
    for b in range(B):
        total = 0.0
        for h in range(H):
            for j in range(d):
                values = [float(c[b, h, j]) for c in chunks]
                mean = sum(values) / len(values)
                total += sum((v - mean) ** 2 for v in values) / len(values)
        assert float(u[b]) == pytest.approx(total / (H * d), rel=1e-5)
    for m, b in zip(members, before):
        assert_same_weights(m, b)


def test_its_settings_name_the_members_weights(smolvla, members):
    policy, _ = smolvla
    a, b = make_monitor("ensemble", policy, members=members[:2]), make_monitor("ensemble", policy, members=members[1:])
    assert a.settings()["members"] != b.settings()["members"] and len(a.settings()["members"]) == 2
    assert "members=2 x SmolVLAPolicy" in repr(a)


def test_members_that_cannot_be_compared_are_refused(smolvla, members):
    policy, _ = smolvla
    with pytest.raises(ValueError, match="at least one member"):
        Ensemble(policy, [])
    with pytest.raises(ValueError, match="the monitored policy itself"):
        Ensemble(policy, [policy])
    with pytest.raises(ValueError, match="is a ACTPolicy"):
        Ensemble(policy, [make_policy_from_config(tiny_act_config())])
    with pytest.raises(ValueError, match=r"needs its members.*members=\[\.\.\.\]"):
        make_monitor("ensemble", policy)  # by name alone, as the Gymnasium wrapper's monitor="ensemble"
