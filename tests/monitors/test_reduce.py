"""PFD's and Sampling's ``reduce`` option (which action dimensions u_t compares, and how scaled), on the tiny SmolVLA."""

import numpy as np
import pytest
import torch

from pfd_gym import PFD
from pfd_gym.calibration import CalibrationRecord, settings_for
from pfd_gym.monitors import ACE, NotFittedError, ReferenceSet, Sampling, make_monitor, score_rollouts
from pfd_gym.monitors import InputRecorder as Recorder
from pfd_gym.scoring import action_spread, chunk_variance


def _noise(policy, batch_size=2, seed=0):
    cfg = policy.config
    return torch.randn(batch_size, cfg.chunk_size, cfg.max_action_dim, generator=torch.Generator().manual_seed(seed))


@pytest.fixture(scope="module")
def recorded(smolvla):
    """Two recorded rollouts of 3 inferences, and the chunks the policy executed in them."""
    policy, batch = smolvla
    torch.manual_seed(0)
    recorder, rollouts, executed = Recorder(policy), [], []
    for r in range(2):
        recorder.reset(seed=r)
        for t in range(3):
            b = {k: v[:1] for k, v in batch.items()}
            b["observation.image"] = (b["observation.image"] + 0.05 * t).clamp(0, 1)
            executed.append(recorder.predict(b)[0])
        rollouts.append(recorder.finish(success=True))
    return ReferenceSet(rollouts), torch.cat(executed)


@pytest.mark.parametrize("cls", [PFD, Sampling])
def test_the_default_is_the_papers_mean_over_horizon_and_dims(smolvla, cls):
    policy, batch = smolvla
    noise = _noise(policy)
    monitor = cls(policy, seed=1)
    assert monitor.reduce == "mean" and not monitor.requires_reference
    monitor.reset(seed=3, num_entries=2)
    _, u = monitor.predict(dict(batch), noise=noise)
    monitor.reset(seed=3, num_entries=2)
    chunks = monitor.variant_chunks(dict(batch), noise) if cls is PFD else monitor.sample_chunks(dict(batch), noise)
    torch.testing.assert_close(u, chunk_variance(chunks.float()), rtol=0, atol=0)


@pytest.mark.parametrize("cls", [PFD, Sampling])
def test_position_keeps_the_position_dims_only(smolvla, cls):
    policy, batch = smolvla
    noise = _noise(policy)
    monitor = cls(policy, seed=1, reduce="position", position_dims=(0, 2))
    assert not monitor.requires_reference  # nothing to learn
    monitor.reset(seed=3, num_entries=2)
    _, u = monitor.predict(dict(batch), noise=noise)
    monitor.reset(seed=3, num_entries=2)
    chunks = monitor.variant_chunks(dict(batch), noise) if cls is PFD else monitor.sample_chunks(dict(batch), noise)
    by_hand = chunks.double().var(dim=0, correction=0)[..., [0, 2]].mean(dim=(-2, -1))
    torch.testing.assert_close(u.double(), by_hand, rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize("cls", [PFD, Sampling])
def test_normalized_learns_the_executed_chunks_spread_and_divides_by_it(smolvla, recorded, cls):
    policy, batch = smolvla
    reference, executed = recorded
    noise = _noise(policy)
    monitor = cls(policy, seed=1, reduce="normalized")
    assert monitor.requires_reference and not hasattr(monitor, "action_spread_")
    with pytest.raises(NotFittedError, match=r"call fit\(reference\)"):
        monitor.predict(dict(batch), noise=noise)
    assert monitor.fit(reference) is monitor
    np.testing.assert_allclose(monitor.action_spread_, action_spread(executed), rtol=1e-6)
    assert monitor.action_spread_.shape == (4,)
    monitor.reset(seed=3, num_entries=2)
    _, u = monitor.predict(dict(batch), noise=noise)
    monitor.reset(seed=3, num_entries=2)
    chunks = monitor.variant_chunks(dict(batch), noise) if cls is PFD else monitor.sample_chunks(dict(batch), noise)
    by_hand = (chunks.double().var(dim=0, correction=0) / torch.as_tensor(monitor.action_spread_)).mean(dim=(-2, -1))
    torch.testing.assert_close(u.double(), by_hand, rtol=1e-6, atol=1e-12)
    # the learned state travels as any fitted state does, and belongs to these weights
    again = cls(policy, seed=1, reduce="normalized").load_fitted_state(monitor.fitted_state())
    np.testing.assert_array_equal(again.action_spread_, monitor.action_spread_)
    np.testing.assert_array_equal(score_rollouts(again, reference.rollouts)[0],
                                  score_rollouts(monitor, reference.rollouts)[0])


def test_only_normalized_needs_a_reference_set_and_ace_always_does(smolvla):
    policy, _ = smolvla
    assert not PFD.needs_reference({}) and not PFD.needs_reference({"reduce": "position"})
    assert PFD.needs_reference({"reduce": "normalized"}) and Sampling.needs_reference({"reduce": "normalized"})
    assert ACE.needs_reference({}) and ACE(policy).requires_reference
    assert PFD.requires_reference is False and Sampling.requires_reference is False  # the classes' own default
    assert PFD(policy, reduce="mean").fit(None).__sklearn_is_fitted__()  # nothing to learn, nothing read


def test_reduce_reaches_the_monitors_settings_and_the_factory(smolvla):
    policy, _ = smolvla
    settings = make_monitor("pfd", policy, sigma=0.1, reduce="position", position_dims=[0, 1]).settings()
    assert settings["reduce"] == "position" and settings["position_dims"] == [0, 1]
    assert make_monitor("sampling", policy, reduce="normalized").reduce == "normalized"
    record = CalibrationRecord.from_scores(range(1, 20), 0.05, settings_for(PFD(policy, sigma=0.1), 5))
    with pytest.raises(ValueError, match="reduce: calibrated 'mean', now 'position'"):
        record.check(settings_for(PFD(policy, sigma=0.1, reduce="position"), 5))


@pytest.mark.parametrize("cls", [PFD, Sampling])
def test_bad_reduce_or_position_dims_are_refused_with_the_valid_ones(smolvla, cls):
    policy, batch = smolvla
    with pytest.raises(ValueError, match=r"reduce must be one of 'mean', 'normalized', 'position'; got 'max'"):
        cls(policy, reduce="max")
    with pytest.raises(ValueError, match="position_dims must be distinct indices"):
        cls(policy, reduce="position", position_dims=[0, 0])
    monitor = cls(policy, reduce="position", position_dims=[0, 7])  # the action has 4 dims
    with pytest.raises(ValueError, match="of the 4 action dims"):
        monitor.predict(dict(batch), noise=_noise(policy))
