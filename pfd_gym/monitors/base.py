"""The interface every monitor of pfd-gym implements."""

from __future__ import annotations

import hashlib
import weakref
from abc import ABC, abstractmethod
from typing import Any

import numpy as np
import torch
from sklearn.base import BaseEstimator
from sklearn.exceptions import NotFittedError
from sklearn.utils.validation import check_is_fitted
from torch import nn

from ..perturb.adapters import batch_size
from ..perturb.policy_types import adapter_for, policy_type
from ..scoring import REDUCTIONS, action_spread, check_option, check_position_dims, chunk_variance

# per module: (what its state dict was when hashed, the hash); weak, so a freed module's entry goes with it
_FINGERPRINTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def weights_fingerprint(module: nn.Module) -> str:
    """A short hash of every tensor of ``module``'s state dict: names, dtypes, shapes and bytes.

    Two checkpoints differ in it unless their weights are bitwise equal.  It
    is cached per module until a tensor is replaced or written in place
    (torch's version counters); tensors on the meta device hash their shapes.
    """
    state = module.state_dict(keep_vars=True)
    key = tuple((name, t.data_ptr(), t._version) for name, t in state.items())
    cached = _FINGERPRINTS.get(module)
    if cached is not None and cached[0] == key:
        return cached[1]
    digest = hashlib.blake2b(digest_size=12)
    for name, t in state.items():
        digest.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        if t.device.type != "meta":
            digest.update(t.detach().reshape(-1).contiguous().view(torch.uint8).cpu().numpy().tobytes())
    value = digest.hexdigest()
    _FINGERPRINTS[module] = (key, value)
    return value


def data_digest(data) -> str:
    """A short hash of what a monitor was fitted on: recorded rollouts (every input, outcome, seed and meta)
    or arrays (embeddings, labels); equal data, equal digest, on any machine."""
    digest = hashlib.blake2b(digest_size=12)

    def feed(value) -> None:
        if hasattr(value, "rollouts"):  # a ReferenceSet
            value = value.rollouts
        if hasattr(value, "inferences"):  # a RecordedRollout
            feed([value.inferences, value.success, value.seed, value.meta])
        elif hasattr(value, "batch") and hasattr(value, "noise"):  # a RecordedInference
            feed([value.batch, value.noise])
        elif isinstance(value, torch.Tensor | np.ndarray):
            t = torch.as_tensor(np.ascontiguousarray(value)) if isinstance(value, np.ndarray) else value
            t = t.detach().cpu().contiguous()
            digest.update(f"tensor|{t.dtype}|{tuple(t.shape)}|".encode())
            digest.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
        elif isinstance(value, dict):
            digest.update(f"dict|{len(value)}|".encode())
            for k in sorted(value, key=str):
                feed(str(k))
                feed(value[k])
        elif isinstance(value, list | tuple):
            digest.update(f"list|{len(value)}|".encode())
            for v in value:
                feed(v)
        else:
            digest.update(f"{type(value).__name__}|{value!r}|".encode())

    feed(data)
    return digest.hexdigest()


def describe_policy(policy: nn.Module) -> dict[str, Any]:
    """What a calibration record says about the policy it was made with."""
    config = getattr(policy, "config", None)
    return {
        "type": policy_type(policy),
        "class": type(policy).__name__,
        "num_parameters": int(sum(p.numel() for p in policy.parameters())),
        "pretrained_path": str(getattr(config, "pretrained_path", None) or "") or None,
        "weights": weights_fingerprint(policy),
    }


class Monitor(BaseEstimator, ABC):
    """A runtime failure monitor of one policy.

    ``reset()`` at the start of an episode; ``predict(batch)`` returns the
    executed chunk (B, H, d) -- what the unmonitored policy would have
    returned -- and the raw score u_t (B,); ``fit(reference)`` for monitors
    that learn from successful reference rollouts.  As in scikit-learn, the
    parameters are the ``__init__`` arguments, stored under their own names
    (``get_params()``), and what ``fit`` learns lives in attributes ending
    with ``_`` that do not exist before it; per-episode state is private.
    """

    name: str = "monitor"
    #: settings that do not change the score distribution (ignored when a calibration is checked)
    calibration_exempt: tuple[str, ...] = ("seed", "mode")
    #: whether every monitor of the class needs ``fit(reference)``; an instance whose parameters make it
    #: need one (PFD and Sampling with ``reduce="normalized"``) sets its own, and :meth:`needs_reference`
    #: answers for parameters before a monitor is built
    requires_reference: bool = False
    #: raised when a fit with the same settings learns another state (RND 2: float64 on one thread), so
    #: that stores of fitted states (pfd-bench's ``fits/``) do not hand back one of the earlier kind
    fit_version: int = 1

    @classmethod
    def needs_reference(cls, params: dict[str, Any] | None = None) -> bool:
        """Whether a monitor built with ``params`` (its ``__init__`` keywords) must be fitted on a reference set."""
        return cls.requires_reference

    def __init__(self, policy: nn.Module):
        self.policy = policy
        self.adapter = adapter_for(policy)
        self._episodes: list[int] | None = None
        self._next_episode = 0

    @staticmethod
    def _is_fitted_name(name: str) -> bool:
        return name.endswith("_") and not name.startswith("_")

    def __sklearn_is_fitted__(self) -> bool:
        # A monitor without a reference set needs no fit.
        return not self.requires_reference or any(self._is_fitted_name(k) for k in vars(self))

    def check_is_fitted(self) -> None:
        """Raise scikit-learn's ``NotFittedError`` (a ``ValueError``) before ``fit(reference)``."""
        check_is_fitted(
            self,
            msg=f"{type(self).__name__} is not fitted: call fit(reference) with successful in-distribution "
            f"reference rollouts first (pfd_gym.monitors.ReferenceSet)",
        )

    # ---- episodes: one per batch entry (sub-env), each seeded by its number
    def reset(self, seed=None, *, entries=None, num_entries: int | None = None) -> None:
        """Start new episodes (new perturbation factors or noise streams).

        ``seed`` (int) names the episode, so ``reset(seed=s)`` always gives
        the same draws; without it the next episode number is used.  For a
        batch of independent episodes (a vector env), ``num_entries`` sets how
        many batch entries keep their own episode and ``entries`` resets only
        those indices; entry j of a reset gets episode ``seed + j`` (or
        ``seed[j]`` for a list), as Gymnasium seeds sub-envs.
        """
        if num_entries is not None:
            if num_entries < 1:
                raise ValueError(f"num_entries must be >= 1, got {num_entries}")
            if entries is not None:
                raise ValueError("pass num_entries without entries to resize the set of entries")
            self._episodes = None
        if self._episodes is None:
            self._episodes = [-1] * (num_entries or 1)
            self._resize_entries(len(self._episodes))
            entries = None
        indices = list(range(len(self._episodes))) if entries is None else [int(i) for i in entries]
        if seed is None or isinstance(seed, int):
            seeds = [None if seed is None else seed + j for j in range(len(indices))]
        else:
            seeds = list(seed)
            if len(seeds) != len(indices):
                raise ValueError(f"{len(seeds)} seeds for {len(indices)} entries")
        for i, s in zip(indices, seeds):
            if not 0 <= i < len(self._episodes):
                raise IndexError(f"entry {i} out of range for {len(self._episodes)} entries")
            episode = self._next_episode if s is None else int(s)
            self._next_episode = max(self._next_episode, episode) + 1
            self._episodes[i] = episode
            self._start_entry(i, episode)

    @property
    def episodes(self) -> list[int] | None:
        """The episode number of every entry (``None`` before the first reset)."""
        return None if self._episodes is None else list(self._episodes)

    @property
    def episode(self) -> int | None:
        """The episode number of entry 0 (``None`` before the first reset)."""
        return self._episodes[0] if self._episodes else None

    def _resize_entries(self, num_entries: int) -> None:
        """Drop per-entry state before ``num_entries`` entries start afresh."""

    def _start_entry(self, index: int, episode: int) -> None:
        """Draw what entry ``index`` keeps for the whole of episode ``episode``."""

    def _row_entries(self, batch_rows: int) -> list[int]:
        """The entry each row of a checked batch belongs to: row b to entry b (one episode per entry), or
        every row to entry 0 (one episode: the rows are its consecutive inferences, in order)."""
        return list(range(batch_rows)) if len(self._episodes) == batch_rows else [0] * batch_rows

    def _check_entries(self, batch: dict) -> int:
        """Start episode 0 if needed; return the batch size after checking it fits the entries."""
        if self._episodes is None:
            self.reset()
        B = batch_size(batch)
        E = len(self._episodes)
        if E not in (1, B):
            raise ValueError(
                f"the monitor holds episodes for {E} entries but the batch has {B}; "
                f"call reset(num_entries={B}) (one episode per batch entry) or reset(num_entries=1)"
            )
        return B

    def _entry_noise(self, batch: dict, noise: torch.Tensor | None) -> tuple[int, torch.Tensor]:
        """(B, z0 (B, H, D)): ``noise`` checked against the batch, or drawn as the unmonitored policy draws it."""
        B = self._check_entries(batch)
        if noise is None:
            noise = self.adapter.sample_noise(B, next(self.policy.parameters()).device)
        elif noise.shape[0] != B:
            raise ValueError(f"noise has batch size {noise.shape[0]} but the batch has {B}; pass one z0 per entry")
        return B, noise

    @torch.no_grad()
    def predict(self, batch: dict, noise: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(executed chunk (B, H, d), raw score u_t (B,)) for a pre-processed policy batch."""
        self.policy.eval()
        return self.predict_prepared(self.adapter.prepare(batch), noise)

    @abstractmethod
    def predict_prepared(self, batch: dict, noise: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """As :meth:`predict`, for a batch the policy has already prepared (the wrapper's entry point)."""

    #: whether :meth:`predict_split` returns the executed chunk before the rest of the score's work
    defers_score: bool = False

    def predict_split(self, batch: dict, noise: torch.Tensor | None = None):
        """(executed chunk (B, H, d), a callable returning u_t (B,)) for a prepared batch.

        Monitors that can act before they score (PFD, Sampling: ``defers_score``)
        compute only the executed chunk here and leave the rest to the callable,
        which `AsyncMonitor` runs in a worker thread.  This default computes
        everything now.
        """
        chunk, u = self.predict_prepared(batch, noise)
        return chunk, lambda: u

    def scoring_modules(self) -> list[nn.Module]:
        """The modules whose passes compute the score: where `AsyncMonitor`'s worker pauses for the caller."""
        return [self.policy]

    def fit(self, reference) -> "Monitor":
        return self

    def _fitted_on_policy(self, data=None) -> None:
        """Called at the end of ``fit``: remember which weights, and which data, the learned state belongs to."""
        self.policy_weights_ = weights_fingerprint(self.policy)
        if data is not None:
            self.fitted_on_ = data_digest(data)

    def fitted_state(self) -> dict[str, Any]:
        """What ``fit`` learned (the attributes ending with ``_``), to store and load elsewhere."""
        self.check_is_fitted()
        return {k: v for k, v in vars(self).items() if self._is_fitted_name(k)}

    def load_fitted_state(self, state: dict[str, Any]) -> "Monitor":
        """Set what another ``fit`` of the same monitor learned; refused for other weights."""
        fitted_on = state.get("policy_weights_")
        current = weights_fingerprint(self.policy)
        if fitted_on != current:
            raise ValueError(
                f"this {type(self).__name__} state was fitted on a policy with other weights (fingerprint "
                f"{fitted_on}, this policy {current}); fit it again on this checkpoint's reference rollouts"
            )
        for key, value in state.items():
            if not self._is_fitted_name(key):
                raise ValueError(f"{key!r} is not fitted state (fitted attributes end with '_')")
            setattr(self, key, value)
        return self

    def settings(self) -> dict[str, Any]:
        """JSON-serialisable settings, as stored in a calibration record.

        The parameters (``get_params()`` less the policy), the policy's type
        and a fingerprint of its weights: a threshold belongs to one
        checkpoint; for a fitted monitor also ``fitted_on``, the digest of the
        reference (or labelled) set it was fitted on (`data_digest`).
        """
        params = {k: _jsonable(v) for k, v in self.get_params(deep=False).items() if k != "policy"}
        fitted = {"fitted_on": self.fitted_on_} if hasattr(self, "fitted_on_") else {}
        return {
            "name": self.name,
            "policy_type": policy_type(self.policy),
            "weights": weights_fingerprint(self.policy),
            **params,
            **fitted,  # a fitted monitor's threshold belongs to the data it learned from
            "calibration_exempt": list(self.calibration_exempt),
        }

    def __repr__(self, N_CHAR_MAX: int = 700) -> str:
        params = ", ".join(f"{k}={v!r}" for k, v in self.get_params(deep=False).items() if k != "policy")
        return f"{type(self).__name__}({type(self.policy).__name__}, {params})"


class VarianceMonitor(Monitor):
    """A monitor whose u_t is the variance of K chunks (PFD, Sampling), with the ``reduce`` option.

    ``reduce`` says what the variance is averaged over
    (`pfd_gym.scoring.chunk_variance`): ``"mean"`` (the paper: every horizon
    step and action dim), ``"normalized"`` (each dim divided by the reference
    set's action variance on it, learned by ``fit(reference)`` as
    ``action_spread_``) or ``"position"`` (the dims ``position_dims`` only).
    Only ``"normalized"`` needs a reference set.
    """

    def _set_reduce(self, reduce: str, position_dims) -> None:
        self.reduce = check_option("reduce", reduce, REDUCTIONS)
        self.position_dims = check_position_dims(position_dims)
        if reduce == "normalized":
            self.requires_reference = True

    @classmethod
    def needs_reference(cls, params: dict[str, Any] | None = None) -> bool:
        return cls.requires_reference or (params or {}).get("reduce", "mean") == "normalized"

    def fit(self, reference) -> "VarianceMonitor":
        """With ``reduce="normalized"``, learn ``action_spread_``; otherwise there is nothing to learn.

        The spread is the per-dimension variance of the executed chunks over
        every inference and horizon step of the reference set
        (`pfd_gym.scoring.action_spread`): the base policy's chunk on each
        recorded batch and noise z0, as the `InputRecorder` computed it, in the
        space the score is computed in.
        """
        if self.reduce != "normalized":
            return self
        self.policy.eval()
        with torch.no_grad():
            parts = [self.adapter.chunk(dict(b), z).double().cpu() for b, z in reference.batches()]
        if not parts:
            raise ValueError("the reference set holds no inference")
        self.action_spread_ = action_spread(torch.cat([p.reshape(-1, p.shape[-1]) for p in parts]))
        self._fitted_on_policy(reference)
        return self

    def _check_ready(self) -> None:
        # before the K passes run, and in the caller's thread rather than an asynchronous worker
        if self.requires_reference:
            self.check_is_fitted()

    def variance_score(self, chunks: torch.Tensor) -> torch.Tensor:
        """u_t (B,) of K chunks (K, B, H, d) under this monitor's ``reduce``."""
        return chunk_variance(chunks.float(), self.reduce, getattr(self, "action_spread_", None), self.position_dims)

    def score(self, chunks: torch.Tensor, batch: dict) -> torch.Tensor:
        """u_t (B,) of the K chunks (K, B, H, d) of ``batch``; subclasses may score them otherwise (ACE)."""
        return self.variance_score(chunks)

    @torch.no_grad()
    def predict_prepared(self, batch: dict, noise: torch.Tensor | None = None):
        """Run all K chunks; return (chunk 0, the executed one, (B, H, d); u_t (B,))."""
        chunk, score = self.predict_split(batch, noise)
        return chunk, score()

    @torch.no_grad()
    def predict_split(self, batch: dict, noise: torch.Tensor | None = None):
        """(chunk 0 (B, H, d), a callable that runs the other K - 1 and returns u_t (B,)).

        Chunk 0 is computed here, as the unmonitored policy computes it; the
        callable may run in another thread while the chunk executes (that is
        what `AsyncMonitor` does).  What the other chunks draw is drawn here,
        in call order, so the score is the same wherever it runs; the
        synchronous :meth:`predict` calls the same two pieces one after the
        other, so both give the same u_t.
        """
        self._check_ready()
        first, rest = self._split(batch, noise)

        def score() -> torch.Tensor:
            return self.score(torch.cat([first, rest()]), batch)

        return first[0], score

    def _split(self, batch: dict, noise: torch.Tensor | None):
        """(chunk 0 as (1, B, H, d), a callable returning the other K - 1 chunks (K - 1, B, H, d))."""
        raise NotImplementedError


def _jsonable(value):
    if isinstance(value, tuple | list):
        return [_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    describe = getattr(value, "describe", None)
    if callable(describe):
        return describe()
    if callable(value):
        return getattr(value, "__qualname__", type(value).__name__)
    if hasattr(value, "tolist"):
        return value.tolist()
    return value


__all__ = ["Monitor", "NotFittedError", "VarianceMonitor", "describe_policy", "weights_fingerprint"]
