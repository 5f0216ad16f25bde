"""A learned cross-task failure detector in SAFE's protocol (Gu et al. 2025): it needs failure labels.

A small MLP on the policy's final embedding e_t (the input of the action output projection,
averaged over the chunk, as PCA-KMeans and RND read it) and, optionally, the inference index,
trained to tell the inferences of failed rollouts from those of successful ones (every inference
of a rollout takes the rollout's label, class-balanced binary cross-entropy). SAFE evaluates such
a detector on tasks it was not trained on; here the split is part of the monitor:
``heldout_tasks`` names the tasks (``RecordedRollout.meta["task"]``) that ``fit`` must never
train on, and ``fit`` trains on the other rollouts it is given and records them in
``train_tasks_``. Unlike every other monitor here, it needs failed rollouts to fit.

The fit runs in float64 on one CPU thread (as RND's), so its state does not depend on the
machine's thread count. u_t is the predicted probability that the rollout fails.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from .embedding import EmbeddingMonitor, mlp, one_thread


class LearnedDetector(EmbeddingMonitor):
    """u_t = P(failure | e_t[, inference index]) from an MLP trained on labelled rollouts of other tasks.

    ``fit(rollouts)`` takes recorded rollouts with ``success`` set (both outcomes present among the
    rollouts it trains on) and ``meta["task"]`` set when ``heldout_tasks`` is given; rollouts of a
    held-out task are left out of training, never looked at.
    """

    name = "learned"
    requires_reference = True
    #: the one monitor whose fit needs failed rollouts
    needs_failure_labels = True

    def __init__(self, policy: nn.Module, hidden: Sequence[int] = (64,), epochs: int = 300, lr: float = 1e-2,
                 weight_decay: float = 1e-4, use_index: bool = True, heldout_tasks: Sequence[str] = (),
                 seed: int = 0, embedding_module: str | None = None):
        super().__init__(policy, embedding_module)
        self.hidden = tuple(int(h) for h in hidden)
        self.epochs, self.lr, self.weight_decay = int(epochs), float(lr), float(weight_decay)
        self.use_index = bool(use_index)
        self.heldout_tasks = tuple(str(t) for t in heldout_tasks)
        self.seed = int(seed)
        self._index: list[int] = []

    # ---- episodes: the inference index of each entry
    def _resize_entries(self, num_entries: int) -> None:
        self._index = [0] * num_entries

    def _start_entry(self, index: int, episode: int) -> None:
        self._index[index] = 0

    def features(self, e: np.ndarray, index: np.ndarray) -> np.ndarray:
        """The model's inputs of inferences with embeddings ``e`` (N, D) at inference indices ``index`` (N,)."""
        e = np.asarray(e, dtype=np.float64)
        return np.concatenate([e, np.log1p(index)[:, None]], axis=1) if self.use_index else e

    # ---- fit
    def training_rollouts(self, rollouts) -> list:
        """The rollouts ``fit`` trains on: every one whose task is not held out (checked, see the module)."""
        rollouts = list(getattr(rollouts, "rollouts", rollouts))
        if self.heldout_tasks:
            untagged = [i for i, r in enumerate(rollouts) if "task" not in r.meta]
            if untagged:
                raise ValueError(f"rollouts {untagged} have no meta['task'], so the held-out split "
                                 f"{list(self.heldout_tasks)} cannot be kept; record them with their task")
        return [r for r in rollouts if r.meta.get("task") not in self.heldout_tasks]

    def fit(self, rollouts) -> "LearnedDetector":
        train = self.training_rollouts(rollouts)
        unlabelled = [i for i, r in enumerate(train) if r.success is None]
        if unlabelled:
            raise ValueError(f"the learned detector needs each rollout's outcome; rollouts {unlabelled} have none")
        embeddings = [np.concatenate([self.embed(b, z)[1].cpu().numpy() for b, z in r.batches()]) for r in train]
        tasks = [str(r.meta["task"]) for r in train if "task" in r.meta]
        self._fit_embedded(embeddings, [bool(r.success) for r in train], tasks)
        self._fitted_on_policy(train)  # the recorded inputs it trained on, not their embeddings
        return self

    def fit_embedded(self, embeddings, successes, tasks=(), extra=None) -> "LearnedDetector":
        """Fit on rollouts already embedded: one (T, D) array of e_t per rollout and its outcome.

        What ``fit`` does after embedding, for callers that hold the embeddings (`pfd_gym.bench`
        reads them from its embedding files); ``tasks`` are the rollouts' tasks, recorded in
        ``train_tasks_``, and none may be held out. ``extra``: per rollout a (T, k) array of
        further inputs per inference (e.g. another monitor's log u_t), appended to `features`; a
        detector fitted with them scores only through `score_features` (``predict`` has no such
        inputs to give it).
        """
        self._fit_embedded(embeddings, successes, tasks, extra)
        self._fitted_on_policy([list(embeddings), list(successes), list(map(str, tasks)), extra])
        return self

    def _fit_embedded(self, embeddings, successes, tasks, extra=None) -> None:
        if len(embeddings) != len(successes):
            raise ValueError(f"{len(embeddings)} embedded rollouts but {len(successes)} outcomes")
        leaked = sorted(set(map(str, tasks)) & set(self.heldout_tasks))
        if leaked:
            raise ValueError(f"rollouts of the held-out tasks {leaked} were given to fit_embedded; leave them out")
        outcomes = {bool(s) for s in successes}
        if outcomes != {True, False}:
            raise ValueError(
                "the learned detector needs failed and successful rollouts to train on (outside the held-out "
                f"tasks), got only {'successes' if True in outcomes else 'failures' if outcomes else 'nothing'}"
            )
        rows = [self.features(e, np.arange(len(e), dtype=np.float64)) for e in embeddings]
        self.extra_inputs_ = 0
        if extra is not None:
            extra = [np.asarray(x, dtype=np.float64).reshape(len(e), -1) for x, e in zip(extra, embeddings)]
            self.extra_inputs_ = int(extra[0].shape[1]) if extra else 0
            rows = [np.concatenate([r, x], axis=1) for r, x in zip(rows, extra)]
        labels = [np.full(len(e), 0.0 if ok else 1.0) for e, ok in zip(embeddings, successes)]
        x, y = torch.as_tensor(np.concatenate(rows)), torch.as_tensor(np.concatenate(labels))
        with one_thread():
            self._fit(x, y)
        self.train_tasks_ = sorted(set(map(str, tasks)))

    def _fit(self, x: torch.Tensor, y: torch.Tensor) -> None:
        self.mean_, self.std_ = x.mean(0), x.std(0, correction=0).clamp_min(1e-6)
        x = (x - self.mean_) / self.std_
        with torch.random.fork_rng(devices=[]):  # leaves the caller's random stream alone
            torch.manual_seed(self.seed)
            self.model_ = mlp([x.shape[1], *self.hidden, 1]).to(torch.float64)
        positive = float(y.sum())
        loss_fn = nn.BCEWithLogitsLoss(pos_weight=torch.tensor((len(y) - positive) / positive, dtype=torch.float64))
        optimiser = torch.optim.Adam(self.model_.parameters(), lr=self.lr, weight_decay=self.weight_decay)
        with torch.enable_grad():
            for _ in range(self.epochs):  # full batch: a few thousand inferences
                loss = loss_fn(self.model_(x).squeeze(1), y)
                optimiser.zero_grad()
                loss.backward()
                optimiser.step()
        self.model_.requires_grad_(False)

    # ---- score
    @torch.no_grad()
    def predict_prepared(self, batch: dict, noise: torch.Tensor | None = None):
        if getattr(self, "extra_inputs_", 0):
            raise ValueError(f"this detector was fitted with {self.extra_inputs_} extra inputs per inference, "
                             "which predict cannot give it; score with score_features(features(e, index) + extra)")
        chunk, e = self.embed(batch, noise)
        index = []
        for entry in self._row_entries(e.shape[0]):
            index.append(self._index[entry])
            self._index[entry] += 1
        index = np.asarray(index, dtype=np.float64)
        return chunk, torch.as_tensor(self.score_features(self.features(e.cpu().numpy(), index)), dtype=torch.float32)

    @torch.no_grad()
    def score_features(self, features: np.ndarray) -> np.ndarray:
        self.check_is_fitted()
        x = (torch.as_tensor(features, dtype=torch.float64) - self.mean_) / self.std_
        return torch.sigmoid(self.model_(x).squeeze(1)).numpy()
