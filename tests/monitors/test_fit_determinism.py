"""Fitted embedding monitors (RND, PCA-KMeans) learn the same state whatever the CPU thread count.

Each fit runs in a subprocess of its own, started with ``OMP_NUM_THREADS``
(and MKL's and OpenBLAS's) at 1 in one and 2 in the other, and
``torch.set_num_threads`` to match; the fitted parameters and the scores of
fixed test embeddings must be bitwise equal.
"""

import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from torch import nn

from pfd_gym.monitors import RND

# fits RND and PCA-KMeans on fixed random embeddings and saves what they learned and their scores
WORKER = r"""
import sys

import numpy as np
import torch

threads, out = int(sys.argv[1]), sys.argv[2]
torch.set_num_threads(threads)
from torch import nn

from pfd_gym.monitors import RND, PCAKMeans


class Policy(nn.Module):  # the least a monitor accepts; only fit_embeddings and score_embeddings run
    def __init__(self):
        super().__init__()
        self.head = nn.Linear(32, 4)

    def predict_action_chunk(self, batch):
        raise NotImplementedError


assert torch.get_num_threads() == threads
policy = Policy()
rng = np.random.default_rng(0)
train = rng.normal(size=(600, 32)).astype(np.float32)
test = (rng.normal(size=(200, 32)) * 2 + 0.5).astype(np.float32)
arrays = {}
rnd = RND(policy, epochs=20, seed=0, embedding_module="head").fit_embeddings(train)
assert torch.get_num_threads() == threads
arrays["rnd.mean_"], arrays["rnd.std_"] = rnd.mean_.numpy(), rnd.std_.numpy()
for name, module in (("target_", rnd.target_), ("predictor_", rnd.predictor_)):
    for key, value in module.state_dict().items():
        arrays[f"rnd.{name}.{key}"] = value.numpy()
arrays["rnd.score"] = rnd.score_embeddings(test)
pk = PCAKMeans(policy, n_components=8, n_clusters=8, seed=0, embedding_module="head").fit_embeddings(train)
for key in ("components_", "mean_", "explained_variance_", "singular_values_"):
    arrays[f"pca.{key}"] = getattr(pk.pca_, key)
arrays["kmeans.cluster_centers_"] = pk.kmeans_.cluster_centers_
arrays["kmeans.labels_"] = pk.kmeans_.labels_
arrays["pca_kmeans.score"] = pk.score_embeddings(test)
np.savez(out, **arrays)
"""

THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def _start(threads: int, out) -> subprocess.Popen:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", **{k: str(threads) for k in THREAD_VARS}}
    return subprocess.Popen([sys.executable, "-c", WORKER, str(threads), str(out)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_fitted_state_and_scores_do_not_depend_on_the_thread_count(tmp_path):
    outs = {n: tmp_path / f"threads_{n}.npz" for n in (1, 2)}
    workers = {n: _start(n, out) for n, out in outs.items()}
    for n, worker in workers.items():
        log, _ = worker.communicate(timeout=300)
        assert worker.returncode == 0, f"the worker with {n} thread(s) failed:\n{log}"
    one, two = (np.load(outs[n]) for n in (1, 2))
    assert sorted(one.files) == sorted(two.files)
    differ = {k: float(np.abs(one[k].astype(np.float64) - two[k]).max())
              for k in one.files if one[k].dtype != two[k].dtype or not np.array_equal(one[k], two[k])}
    assert not differ, f"fitted state or scores differ between 1 and 2 threads (max abs difference): {differ}"


# ---- in-process properties of RND's fit
class _Policy(nn.Module):
    def __init__(self):
        super().__init__()
        self.head = nn.Linear(8, 4)

    def predict_action_chunk(self, batch):
        raise NotImplementedError


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    return _Policy()


def _rnd(policy) -> RND:
    return RND(policy, target_sizes=(16, 8), predictor_sizes=(16, 8), epochs=2, embedding_module="head")


def _embeddings(rows=64, dims=8, seed=0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(rows, dims)).astype(np.float32)


def test_rnd_fit_restores_threads_and_leaves_the_random_stream_alone(policy):
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        state = torch.get_rng_state()
        rnd = _rnd(policy).fit_embeddings(_embeddings())
        assert torch.get_num_threads() == 2
        assert torch.equal(torch.get_rng_state(), state)
        assert rnd.mean_.dtype == rnd.std_.dtype == torch.float64
        assert all(p.dtype == torch.float64 for p in (*rnd.target_.parameters(), *rnd.predictor_.parameters()))
        assert rnd.score_embeddings(_embeddings(seed=1)).dtype == np.float64
    finally:
        torch.set_num_threads(before)


def test_rnd_fit_restores_threads_after_an_exception(policy, monkeypatch):
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        def broken(*args, **kwargs):
            raise RuntimeError("no optimiser")

        monkeypatch.setattr(torch.optim, "Adam", broken)
        with pytest.raises(RuntimeError, match="no optimiser"):
            _rnd(policy).fit_embeddings(_embeddings())
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_rnd_state_fitted_in_float32_still_loads_and_scores_in_float32(policy):
    """A fitted state saved before fits were float64 scores as it did then."""
    rnd = _rnd(policy).fit_embeddings(_embeddings())
    state = rnd.fitted_state()
    old = {**state, "mean_": state["mean_"].float(), "std_": state["std_"].float(),
           "target_": state["target_"].float(), "predictor_": state["predictor_"].float()}
    loaded = _rnd(policy).load_fitted_state(old)
    e = _embeddings(seed=1)
    x = (torch.as_tensor(e) - old["mean_"]) / old["std_"]
    with torch.no_grad():
        expected = (old["predictor_"](x) - old["target_"](x)).norm(dim=1).numpy()
    scores = loaded.score_embeddings(e)
    assert scores.dtype == np.float32
    np.testing.assert_array_equal(scores, expected)
