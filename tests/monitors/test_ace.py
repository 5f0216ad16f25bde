"""ACE: the entropy by hand, the cell rule of FIPER / UQ-VLA, and fit() on a real tiny SmolVLA."""

import math

import numpy as np
import pytest
import torch
from sklearn.exceptions import NotFittedError

from pfd_gym.monitors import ACE, ReferenceSet, score_rollouts
from pfd_gym.monitors import InputRecorder as Recorder
from pfd_gym.scoring import ace_cell_size, action_conditional_entropy


def _points(*steps):
    """(K, B=1, H, 3) from H lists of K x-coordinates (y = z = 0)."""
    xs = np.array(steps, dtype=float).T  # (K, H)
    pts = np.zeros((xs.shape[0], 1, xs.shape[1], 3))
    pts[..., 0] = xs[:, None, :]
    return pts


CELL = [1.0, 1.0, 1.0]


# ---- the entropy of one horizon step, by hand
def test_ace_is_zero_bits_when_all_samples_agree():
    points = np.full((5, 1, 3, 3), 0.2)
    assert action_conditional_entropy(points, [0.1, 0.1, 0.1]).tolist() == [0.0]


def test_five_points_in_five_cells_give_log2_5_bits():
    points = _points([0.0, 1.0, 2.0, 3.0, 4.0])
    assert action_conditional_entropy(points, CELL)[0] == pytest.approx(math.log2(5))  # 2.321928...


def test_a_two_three_split_gives_the_binary_entropy_of_0_4():
    points = _points([0.0, 0.1, 2.0, 2.1, 2.2])
    h = -(0.4 * math.log2(0.4) + 0.6 * math.log2(0.6))  # 0.970950...
    assert action_conditional_entropy(points, CELL)[0] == pytest.approx(h)
    assert h == pytest.approx(0.9709505944546686)


def test_ace_is_log2_m_for_m_equally_filled_cells():
    # K = 4 points in 4 distinct cells (x = 0.5 .. 3.5 with cell 1): 2 bits; in 2 cells twice each: 1 bit
    four = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0]])[:, None, None, :]
    two = np.array([[0.0, 0, 0], [0.1, 0, 0], [1.5, 0, 0], [1.6, 0, 0]])[:, None, None, :]
    assert action_conditional_entropy(four + 0.5, CELL)[0] == pytest.approx(2.0)
    assert action_conditional_entropy(two, CELL)[0] == pytest.approx(1.0)
    # the mean over horizon steps: one step of 2 bits and one of 0 bits -> 1 bit
    both = np.concatenate([four + 0.5, np.zeros_like(four)], axis=2)
    assert action_conditional_entropy(both, CELL)[0] == pytest.approx(1.0)


def test_ace_is_the_mean_over_horizon_steps():
    # step 1: 5 cells (log2 5 bits), step 2: one cell (0 bits), step 3: 2 + 3 (0.971 bits)
    points = _points([0, 1, 2, 3, 4], [0.5] * 5, [0.0, 0.1, 2.0, 2.1, 2.2])
    expected = (math.log2(5) + 0.0 + 0.9709505944546686) / 3
    assert action_conditional_entropy(points, CELL)[0] == pytest.approx(expected)


def test_the_grid_starts_one_percent_of_the_spread_below_the_minimum():
    # FIPER's buffer: x = 0 and 0.995 with cell 1.  The grid starts at -0.00995, so 0.995 lies
    # at 1.00495 from it: two cells (1 bit).  A grid starting at the minimum would give one (0 bits).
    points = _points([0.0, 0.995])
    assert action_conditional_entropy(points, CELL)[0] == pytest.approx(1.0)
    # cells along every axis: the same two points apart in y instead of x
    pts = np.zeros((2, 1, 1, 3))
    pts[1, 0, 0, 1] = 0.995
    assert action_conditional_entropy(pts, CELL)[0] == pytest.approx(1.0)


def test_the_entropy_does_not_change_under_a_per_axis_affine_map():
    # Binning normalised or unnormalised actions gives the same score (cell and grid scale with
    # the axis), which is why UQ-VLA bins the policy's normalised actions.
    rng = np.random.default_rng(0)
    reference = rng.normal(size=(200, 3))
    points = rng.normal(size=(5, 4, 10, 3)) * 0.3
    mean, std = np.array([0.1, -2.0, 5.0]), np.array([0.3, 2.5, 0.07])
    plain = action_conditional_entropy(points, ace_cell_size(reference))
    mapped = action_conditional_entropy(points * std + mean, ace_cell_size(reference * std + mean))
    np.testing.assert_array_equal(plain, mapped)
    assert len(np.unique(plain)) > 1


# ---- the cell rule (FIPER's ENTROPYEval._execute_preprocessing)
def test_the_cell_is_the_fraction_of_the_pooled_reference_range_per_axis():
    # x spans 1.0 .. 3.0 (range 2), y spans -0.25 .. 0.25 (range 0.5), z never moves (range 0 ->
    # the largest range, 2).  Cell = 0.03 x range: 0.06, 0.015, 0.06.
    reference = np.array([
        [[1.0, 0.0, 7.0], [2.0, -0.25, 7.0]],
        [[3.0, 0.25, 7.0], [1.5, 0.1, 7.0]],
    ])  # (2 predictions, 2 steps, 3 axes): pooled over everything but the last axis
    np.testing.assert_allclose(ace_cell_size(reference), [0.06, 0.015, 0.06])
    np.testing.assert_allclose(ace_cell_size(reference, cell_fraction=0.5), [1.0, 0.25, 1.0])
    np.testing.assert_allclose(ace_cell_size(torch.tensor(reference)), [0.06, 0.015, 0.06])


def test_the_cell_rule_refuses_a_reference_that_never_moves():
    with pytest.raises(ValueError, match="do not vary along any axis"):
        ace_cell_size(np.ones((4, 3)))
    with pytest.raises(ValueError, match="cell_fraction"):
        ace_cell_size(np.eye(3), cell_fraction=0.0)


# ---- ACE on a policy: what is binned, learned state, errors
def test_delta_actions_are_binned_as_commands_unless_integrate(smolvla):
    policy, batch = smolvla
    stats = {"mean": [1.0, 0.0, 0.0, 0.0], "std": [2.0, 1.0, 1.0, 1.0]}
    chunks = torch.zeros(2, 2, 3, 4)
    chunks[1, :, :, 0] = 1.0  # sample 1: normalised x-delta 1 at every step -> 3 unnormalised
    commands = ACE(policy, num_samples=2, positions="delta", scale=0.01, action_stats=stats)
    integrated = ACE(policy, num_samples=2, positions="delta", scale=0.01, action_stats=stats, integrate=True)
    c = commands.points(chunks, batch)
    assert c.shape == (2, 2, 3, 3)
    assert c[0, :, :, 0].eq(1.0).all() and c[1, :, :, 0].eq(3.0).all()
    p = integrated.points(chunks, batch)
    start = batch["observation.state"][:, 0]
    expected = start[:, None] + 0.01 * 3.0 * torch.arange(1, 4)[None]  # running sum of 3 per step
    torch.testing.assert_close(p[1, :, :, 0], expected)
    assert commands.integrate is False and integrated.integrate is True
    assert commands.settings()["integrate"] is False and integrated.settings()["integrate"] is True


def test_ace_has_no_learned_state_before_fit_and_refuses_to_score(smolvla):
    policy, batch = smolvla
    ace = ACE(policy, num_samples=3)
    assert not hasattr(ace, "cell_size_") and not hasattr(ace, "reference_range_")
    assert not [k for k in vars(ace) if k.endswith("_") and not k.startswith("_")]
    with pytest.raises(NotFittedError, match="not fitted"):
        ace.predict(dict(batch))
    assert "cell_size_" not in ace.settings() and "cell_size" not in ace.settings()


def test_ace_checks_its_arguments(smolvla):
    policy, _ = smolvla
    with pytest.raises(ValueError, match="integrate=True applies to positions='delta'"):
        ACE(policy, positions="absolute", integrate=True)
    with pytest.raises(ValueError, match="needs scale"):
        ACE(policy, positions="delta")
    with pytest.raises(ValueError, match="cell_fraction"):
        ACE(policy, cell_fraction=-1)


# ---- fit() on a real tiny SmolVLA: the score varies where the old rule said 0
@pytest.fixture
def one_thread():
    """One torch thread: the small passes below run several times faster than on a shared, busy CPU."""
    saved = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(saved)


def _moving_hand_reference(policy, batch, rollouts=2, steps=4, step=0.15):
    """Recorded rollouts in which the hand (state dims 0..2) crosses a workspace, as in a real episode."""
    recorder = Recorder(policy)
    g = torch.Generator().manual_seed(0)
    direction = torch.tensor([1.0, -1.0, 0.5, 0.0])
    one = {k: v[:1] for k, v in batch.items()}
    torch.manual_seed(0)
    out = []
    for r in range(rollouts):
        recorder.reset(seed=r)
        for t in range(steps):
            b = dict(one)
            b["observation.state"] = one["observation.state"] + step * (steps * r + t) * direction
            b["observation.image"] = (one["observation.image"] + 0.01 * torch.randn(
                one["observation.image"].shape, generator=g)).clamp(0, 1)
            recorder.predict(b)
        out.append(recorder.finish(success=True))
    return ReferenceSet(out)


def test_fit_on_a_tiny_smolvla_gives_a_score_that_varies(smolvla, one_thread):
    """The old rule (positions reached by the running sum of the deltas) against FIPER / UQ-VLA's.

    The hand crosses about 1.2 units of workspace over the reference set while the K = 5 samples
    of one inference end about 0.06 apart: positions vary over the reference set ~20 times more
    than within one inference, delta commands only ~3 times.  The tiny policy has random weights
    and spreads its samples over a third of its action range at every step (smolvla_mw4 a few
    percent), so at the default cell_fraction 0.03 every inference would sit at log2 5 bits;
    cell_fraction = 0.2, for both rules, puts its per-step spread at about two cells, where
    smolvla_mw4's is at 0.03.  There the old rule gives 0 bits on every inference.
    """
    policy, batch = smolvla
    reference = _moving_hand_reference(policy, batch)
    kwargs = dict(num_samples=5, positions="delta", scale=0.01, cell_fraction=0.2)
    new = ACE(policy, **kwargs).fit(reference)
    old = ACE(policy, integrate=True, **kwargs).fit(reference)

    for ace in (new, old):  # the learned state: the cell is the fraction of the range it learned
        assert ace.cell_size_.shape == (3,) and (ace.cell_size_ > 0).all()
        np.testing.assert_allclose(ace.cell_size_, 0.2 * ace.reference_range_)
    assert (old.reference_range_ > 0.5).all()  # the running sum spans the workspace

    u_new = np.concatenate(score_rollouts(new, reference.rollouts))
    u_old = np.concatenate(score_rollouts(old, reference.rollouts))
    assert u_new.shape == u_old.shape == (8,)
    zeros_new, zeros_old = np.mean(u_new == 0), np.mean(u_old == 0)
    assert zeros_old >= 0.8, f"the old rule gave {zeros_old:.2f} exact zeros"
    assert zeros_new <= zeros_old - 0.6, f"{zeros_new:.2f} exact zeros against the old rule's {zeros_old:.2f}"
    assert len(np.unique(np.round(u_new, 9))) >= 3 and u_new.std() > 0.05  # it varies
    assert ((u_new >= 0) & (u_new <= math.log2(5) + 1e-9)).all()
