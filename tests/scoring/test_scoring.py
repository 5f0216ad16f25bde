import math

import numpy as np
import pytest
import torch

from pfd_gym.scoring import AGGREGATES, REDUCTIONS, RunningWindow, action_spread, chunk_variance, nanmax, sliding_window


def test_chunk_variance_is_population_variance_averaged_over_horizon_and_dims():
    # K=2 variants, B=1, H=2, d=1: variances per (h, j) are 1 and 4 -> mean 2.5
    chunks = np.array([[[[0.0], [0.0]]], [[[2.0], [4.0]]]])
    assert chunks.shape == (2, 1, 2, 1)
    np.testing.assert_allclose(chunk_variance(chunks), [2.5])


def test_chunk_variance_divides_by_k_not_k_minus_1():
    chunks = np.array([1.0, 2.0, 3.0]).reshape(3, 1, 1, 1)
    np.testing.assert_allclose(chunk_variance(chunks), [2.0 / 3.0])


def test_chunk_variance_torch_matches_numpy_and_keeps_type():
    rng = np.random.default_rng(0)
    chunks = rng.normal(size=(5, 3, 4, 2))
    out = chunk_variance(torch.from_numpy(chunks))
    assert isinstance(out, torch.Tensor) and out.shape == (3,)
    np.testing.assert_allclose(out.numpy(), chunk_variance(chunks))


def test_chunk_variance_rejects_wrong_rank():
    with pytest.raises(ValueError, match=r"\(K, B, H, d\)"):
        chunk_variance(np.zeros((5, 4, 2)))


def test_sliding_window_zero_pads_the_start():
    u = np.array([5.0, 5.0, 5.0, 5.0, 5.0, 10.0])
    # U_1 = 5/5, U_2 = 10/5, ..., U_5 = 25/5, U_6 = (5*4 + 10)/5
    np.testing.assert_allclose(sliding_window(u, window=5), [1, 2, 3, 4, 5, 6])


def test_sliding_window_window_one_is_identity_and_torch_agrees():
    u = np.array([0.3, 0.1, 0.7])
    np.testing.assert_allclose(sliding_window(u, 1), u)
    out = sliding_window(torch.tensor([1.0, 2.0, 3.0, 4.0]), window=2)
    assert isinstance(out, torch.Tensor)
    torch.testing.assert_close(out, torch.tensor([0.5, 1.5, 2.5, 3.5]))


def test_running_window_agrees_with_sliding_window():
    u = np.random.default_rng(1).random(12)
    w = RunningWindow(5)
    online = [w.push(x) for x in u]
    np.testing.assert_allclose(online, sliding_window(u, 5))
    assert w.max == pytest.approx(max(online))
    w.reset()
    assert w.trace == [] and np.isnan(w.max)


# ---------------------------------------------------------------- options beyond the paper (what u_t reduces, how U_t aggregates)
def _two_dim_chunks():
    # K=2, B=1, H=2, d=2; variant 1 differs by 2, 4 (h=0) and 0, 2 (h=1): Var_k = 1, 4 / 0, 1
    chunks = np.zeros((2, 1, 2, 2))
    chunks[1, 0] = [[2.0, 4.0], [0.0, 2.0]]
    return chunks


def test_reductions_against_hand_computed_values():
    chunks = _two_dim_chunks()
    np.testing.assert_allclose(chunk_variance(chunks), [(1 + 4 + 0 + 1) / 4])
    np.testing.assert_allclose(chunk_variance(chunks, "mean"), chunk_variance(chunks))
    np.testing.assert_allclose(chunk_variance(chunks, "normalized", spread=[1.0, 4.0]), [(1 + 1 + 0 + 0.25) / 4])
    np.testing.assert_allclose(chunk_variance(chunks, "position", position_dims=[0]), [(1 + 0) / 2])
    np.testing.assert_allclose(chunk_variance(chunks, "position", position_dims=(1,)), [(4 + 1) / 2])
    np.testing.assert_allclose(chunk_variance(chunks, "position", position_dims=[0, 1]), chunk_variance(chunks))


@pytest.mark.parametrize("reduce", REDUCTIONS)
def test_every_reduction_torch_matches_numpy(reduce):
    chunks = np.random.default_rng(2).normal(size=(5, 3, 4, 4))
    kwargs = {"spread": [0.5, 1.0, 2.0, 4.0], "position_dims": (0, 1, 2)}
    out = chunk_variance(torch.from_numpy(chunks), reduce, **kwargs)
    assert isinstance(out, torch.Tensor) and out.shape == (3,)
    np.testing.assert_allclose(out.numpy(), chunk_variance(chunks, reduce, **kwargs))


def test_normalized_variance_ignores_a_per_dimension_affine_map_of_the_actions():
    rng = np.random.default_rng(3)
    chunks = rng.normal(size=(5, 2, 6, 4))
    reference = rng.normal(size=(50, 6, 4))
    scale, offset = np.array([0.01, 3.0, 1.0, 100.0]), np.array([5.0, -1.0, 0.0, 2.0])
    before = chunk_variance(chunks, "normalized", spread=action_spread(reference))
    after = chunk_variance(chunks * scale + offset, "normalized", spread=action_spread(reference * scale + offset))
    np.testing.assert_allclose(after, before)
    # the raw mean is dominated by the widest dim
    assert not np.allclose(chunk_variance(chunks * scale + offset), chunk_variance(chunks))


def test_action_spread_is_the_pooled_variance_per_dim_and_a_constant_dim_takes_the_largest():
    actions = np.array([[[0.0, 1.0, 7.0]], [[2.0, 1.0, 7.0]], [[4.0, 4.0, 7.0]]])  # (3 inferences, H=1, d=3)
    np.testing.assert_allclose(action_spread(actions), [8 / 3, 2.0, 8 / 3])
    np.testing.assert_allclose(action_spread(torch.from_numpy(actions)), action_spread(actions))
    with pytest.raises(ValueError, match="do not vary"):
        action_spread(np.ones((4, 2, 3)))
    with pytest.raises(ValueError, match="finite"):
        action_spread(np.array([[0.0, np.nan], [1.0, 2.0]]))


def test_bad_reduce_values_are_refused_with_the_valid_ones():
    chunks = _two_dim_chunks()
    with pytest.raises(ValueError, match=r"reduce must be one of 'mean', 'normalized', 'position'; got 'sum'"):
        chunk_variance(chunks, "sum")
    with pytest.raises(ValueError, match="needs spread"):
        chunk_variance(chunks, "normalized")
    for spread in ([1.0], [1.0, 0.0], [1.0, np.inf]):
        with pytest.raises(ValueError, match="spread must be 2 positive finite numbers"):
            chunk_variance(chunks, "normalized", spread=spread)
    for dims in ([2], [0, 0], [], [-1]):
        with pytest.raises(ValueError, match="position_dims must be distinct indices"):
            chunk_variance(chunks, "position", position_dims=dims)


def test_aggregations_against_hand_computed_values():
    u = np.array([4.0, 1.0, 1.0, 6.0, 0.0])
    # T_w = 3: sums of the last (up to) 3 are 4, 5, 6, 8, 7
    np.testing.assert_allclose(sliding_window(u, 3, "padded_mean"), [4 / 3, 5 / 3, 2, 8 / 3, 7 / 3])
    np.testing.assert_allclose(sliding_window(u, 3, "mean"), [4, 5 / 2, 2, 8 / 3, 7 / 3])
    np.testing.assert_allclose(sliding_window(u, 3, "max"), [4, 4, 4, 6, 6])
    # the running mean ignores T_w: sums of everything so far are 4, 5, 6, 12, 12
    np.testing.assert_allclose(sliding_window(u, 3, "running_mean"), [4, 5 / 2, 2, 3, 12 / 5])
    np.testing.assert_allclose(sliding_window(u, 3), sliding_window(u, 3, "padded_mean"))
    # CUSUM ignores T_w too: on u >= 0 the running sum; below zero it restarts from 0
    np.testing.assert_allclose(sliding_window(u, 3, "cusum"), [4, 5, 6, 12, 12])
    x = np.array([0.5, -2.0, 1.0, -0.25, 3.0, -5.0])
    np.testing.assert_allclose(sliding_window(x, 3, "cusum"), [0.5, 0, 1, 0.75, 3.75, 0])


@pytest.mark.parametrize("aggregate", AGGREGATES)
@pytest.mark.parametrize("window", [1, 2, 5, 9])
def test_every_aggregation_online_equals_offline_and_torch(aggregate, window):
    u = np.random.default_rng(window).random(13) - 0.4  # some below zero, where CUSUM restarts
    offline = sliding_window(u, window, aggregate)
    w = RunningWindow(window, aggregate)
    online = [w.push(x) for x in u]
    np.testing.assert_allclose(online, offline, rtol=1e-12)
    np.testing.assert_allclose(sliding_window(torch.from_numpy(u), window, aggregate).numpy(), offline, rtol=1e-12)
    assert w.max == pytest.approx(float(np.max(offline)))
    assert len(sliding_window(np.zeros(0), window, aggregate)) == 0
    assert len(sliding_window(torch.zeros(0), window, aggregate)) == 0
    if window == 1 and aggregate not in ("running_mean", "cusum"):  # one step: every windowed aggregation is the raw score
        np.testing.assert_allclose(offline, u)


def test_max_pooling_peaks_at_the_largest_raw_score_whatever_the_window():
    u = np.random.default_rng(4).random(20)
    for window in (1, 3, 5, 20):
        assert sliding_window(u, window, "max").max() == u.max()


def test_bad_aggregate_values_are_refused_with_the_valid_ones():
    message = r"aggregate must be one of 'padded_mean', 'mean', 'max', 'running_mean', 'cusum'; got 'median'"
    with pytest.raises(ValueError, match=message):
        sliding_window(np.ones(3), 2, "median")
    with pytest.raises(ValueError, match=message):
        RunningWindow(2, "median")


@pytest.mark.parametrize(
    ("aggregate", "expected"),
    [
        # u = 1, 3, NaN (unscored), 5 with T_w = 2: U at the NaN is NaN; the next window holds NaN and 5
        ("padded_mean", [0.5, 2.0, math.nan, 2.5]),  # scored values / T_w
        ("mean", [1.0, 2.0, math.nan, 5.0]),  # scored values / their count
        ("max", [1.0, 3.0, math.nan, 5.0]),
        ("running_mean", [1.0, 2.0, math.nan, 3.0]),  # (1 + 3 + 5) / 3
        ("cusum", [1.0, 4.0, math.nan, 9.0]),  # goes on from 4
    ],
)
def test_an_unscored_inference_is_nan_and_left_out_of_the_later_windows(aggregate, expected):
    raw = np.array([1.0, 3.0, math.nan, 5.0])
    window = RunningWindow(2, aggregate)
    online = [window.push(u) for u in raw]
    np.testing.assert_array_equal(online, expected)
    np.testing.assert_array_equal(sliding_window(raw, 2, aggregate), expected)
    assert window.max == max(x for x in expected if not math.isnan(x))
    assert math.isnan(nanmax([math.nan])) and math.isnan(RunningWindow(2).max)
