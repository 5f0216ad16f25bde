"""Embedding-based baselines: PCA-KMeans (Sirius-Fleet / SAFE) and RND (FIPER's RND-OE).

Both read e_t, the final-layer action-token embedding averaged over the
chunk, taken by a forward pre-hook: the input of the action output
projection (SmolVLA, pi0, pi0.5: the action expert's last hidden states at
the final denoising step; ACT: the decoder output before ``action_head``).
Both are fitted on successful reference rollouts only.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import numpy as np
import torch
from sklearn.cluster import KMeans
from sklearn.decomposition import PCA
from threadpoolctl import threadpool_limits
from torch import nn

from ..perturb.policy_types import known_type, policy_type
from .base import Monitor
from .passes import capture_input

# one fit at a time pins the thread count, so that concurrent fits cannot restore each other's setting
_ONE_THREAD_LOCK = threading.RLock()


@contextmanager
def one_thread() -> Iterator[None]:
    """Run a fit on one CPU thread (torch's intra-op threads, OpenMP, BLAS), restoring the caller's counts.

    A reduction split over threads sums in an order that depends on their
    number, so a fit on one thread learns the same state whatever the
    machine's thread count.  The counts come back also after an exception.
    """
    with _ONE_THREAD_LOCK:
        threads = torch.get_num_threads()
        try:
            with threadpool_limits(limits=1):
                torch.set_num_threads(1)
                yield
        finally:
            torch.set_num_threads(threads)


class EmbeddingMonitor(Monitor):
    """A monitor whose score is a function of e_t; subclasses fit and score embeddings."""

    requires_reference = True

    def __init__(self, policy: nn.Module, embedding_module: str | None = None):
        super().__init__(policy)
        info = known_type(policy)
        name = embedding_module or (info.embedding_module if info else None)
        if name is None:
            raise ValueError(
                f"no embedding preset for policy type {policy_type(policy)!r}; pass embedding_module=<name of the "
                f"module whose input is the action-token embedding (B, H, D)>"
            )
        modules = dict(policy.named_modules())
        if name not in modules:
            raise ValueError(f"embedding_module {name!r} is not a module of the policy")
        self.embedding_module = name
        self._module = modules[name]

    @torch.no_grad()
    def embed(self, batch: dict, noise: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(the policy's chunk, e_t (B, D)) from one unmonitored pass."""
        B, noise = self._entry_noise(batch, noise)
        store: dict = {}
        with capture_input(self._module, store):
            chunk = self.adapter.chunk(dict(batch), noise)
        tokens = store["input"].float()
        if tokens.ndim != 3 or tokens.shape[0] != B:
            raise RuntimeError(
                f"{self.embedding_module} got an input of shape {tuple(tokens.shape)}; expected (B={B}, H, D)"
            )
        return chunk, tokens.mean(dim=1)

    def reference_embeddings(self, reference) -> np.ndarray:
        rows = [self.embed(batch, noise)[1].cpu().numpy() for batch, noise in reference.batches()]
        if not rows:
            raise ValueError("the reference set holds no inference")
        return np.concatenate(rows)

    @torch.no_grad()
    def predict_prepared(self, batch: dict, noise: torch.Tensor | None = None):
        chunk, e = self.embed(batch, noise)
        return chunk, torch.as_tensor(self.score_embeddings(e.cpu().numpy()), dtype=torch.float32)

    def fit(self, reference) -> "EmbeddingMonitor":
        """Fit on the reference set's embeddings; the fitted state belongs to its recorded inputs."""
        self._learn(self.reference_embeddings(reference))
        self._fitted_on_policy(reference)  # the recorded inputs, not their embeddings (a machine's last bits)
        return self

    def fit_embeddings(self, e: np.ndarray) -> "EmbeddingMonitor":
        """Fit on embeddings (N, D) already computed (pfd-bench reads them from its files)."""
        self._learn(e)
        self._fitted_on_policy(e)
        return self

    def _learn(self, e: np.ndarray) -> None:
        raise NotImplementedError(f"{type(self).__name__} does not fit on bare embeddings")

    def score_embeddings(self, e: np.ndarray) -> np.ndarray:
        raise NotImplementedError


class PCAKMeans(EmbeddingMonitor):
    """Distance of e_t to the nearest KMeans centroid in a PCA space of the reference embeddings.

    Example (``policy``, ``batch`` and ``reference`` as for :class:`~pfd_gym.monitors.ACE`):
        >>> monitor = PCAKMeans(policy, n_components=2, n_clusters=2).fit(reference)
        >>> sorted(k for k in vars(monitor) if k.endswith("_") and not k.startswith("_"))
        ['fitted_on_', 'kmeans_', 'pca_', 'policy_weights_']
        >>> chunk, u = monitor.predict(batch)
        >>> bool(u[0] >= 0)
        True
    """

    name = "pca_kmeans"
    fit_version = 2  # fitted on one thread

    def __init__(self, policy: nn.Module, n_components: int = 8, n_clusters: int = 8, seed: int = 0,
                 embedding_module: str | None = None):
        super().__init__(policy, embedding_module)
        self.n_components = int(n_components)
        self.n_clusters = int(n_clusters)
        self.seed = int(seed)

    def _learn(self, e: np.ndarray) -> None:
        if len(e) < self.n_clusters:
            raise ValueError(f"{len(e)} reference embeddings are fewer than n_clusters={self.n_clusters}")
        with one_thread():  # PCA's LAPACK and KMeans' OpenMP loops give thread-count-dependent last bits
            self.pca_ = PCA(n_components=min(self.n_components, *e.shape), random_state=self.seed).fit(e)
            self.kmeans_ = KMeans(n_clusters=self.n_clusters, n_init=10, random_state=self.seed).fit(
                self.pca_.transform(e))

    def score_embeddings(self, e: np.ndarray) -> np.ndarray:
        self.check_is_fitted()
        return self.kmeans_.transform(self.pca_.transform(e)).min(axis=1)


def mlp(sizes: Sequence[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class RND(EmbeddingMonitor):
    """Random network distillation: error of a trained predictor against a frozen random target.

    Sizes are configurable; FIPER's target is d-1024-2048-4096-512, the
    defaults here are smaller for CPU use.  Embeddings are standardised with
    the reference mean and std; training is seeded, in float64 on one CPU
    thread, so the fitted state does not depend on the machine's thread
    count.  Scores are computed in the dtype of the fitted state (float64;
    float32 for a state saved before fits were float64).
    """

    name = "rnd"
    fit_version = 2  # float64 on one thread

    def __init__(self, policy: nn.Module, target_sizes: Sequence[int] = (256, 256, 64),
                 predictor_sizes: Sequence[int] = (256, 256, 64), epochs: int = 300, lr: float = 1e-3,
                 batch_size: int = 256, seed: int = 0, embedding_module: str | None = None):
        super().__init__(policy, embedding_module)
        if target_sizes[-1] != predictor_sizes[-1]:
            raise ValueError("target and predictor must end in the same output size")
        self.target_sizes = tuple(int(s) for s in target_sizes)
        self.predictor_sizes = tuple(int(s) for s in predictor_sizes)
        self.epochs, self.lr, self.batch_size, self.seed = int(epochs), float(lr), int(batch_size), int(seed)

    def _learn(self, e: np.ndarray) -> None:
        with one_thread():
            self._fit(torch.as_tensor(e, dtype=torch.float64))

    def _fit(self, x: torch.Tensor) -> None:
        g = torch.Generator().manual_seed(self.seed)
        self.mean_, self.std_ = x.mean(0), x.std(0, correction=0).clamp_min(1e-6)
        x = (x - self.mean_) / self.std_
        with torch.random.fork_rng(devices=[]):  # leaves the caller's random stream alone
            torch.manual_seed(self.seed)
            # initialised as float32 layers (the same draws as before fits were float64), then cast
            self.target_ = mlp([x.shape[1], *self.target_sizes]).to(x.dtype).requires_grad_(False)
            self.predictor_ = mlp([x.shape[1], *self.predictor_sizes]).to(x.dtype)
        optimiser = torch.optim.Adam(self.predictor_.parameters(), lr=self.lr)
        with torch.enable_grad():
            for _ in range(self.epochs):
                order = torch.randperm(len(x), generator=g)
                for start in range(0, len(x), self.batch_size):
                    rows = x[order[start : start + self.batch_size]]
                    loss = (self.predictor_(rows) - self.target_(rows)).pow(2).sum(1).mean()
                    optimiser.zero_grad()
                    loss.backward()
                    optimiser.step()
        self.predictor_.requires_grad_(False)

    @torch.no_grad()
    def score_embeddings(self, e: np.ndarray) -> np.ndarray:
        self.check_is_fitted()
        dtype = next(self.predictor_.parameters()).dtype  # float32 for a state saved before fits were float64
        x = (torch.as_tensor(e, dtype=dtype) - self.mean_.to(dtype)) / self.std_.to(dtype)
        return (self.predictor_(x) - self.target_(x)).norm(dim=1).numpy()
