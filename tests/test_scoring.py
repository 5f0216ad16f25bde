import numpy as np
import pytest
import torch

from pfd_gym.scoring import RunningWindow, chunk_variance, sliding_window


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
