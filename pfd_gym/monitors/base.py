"""The interface every monitor of pfd-gym implements."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import torch
from torch import nn

from ..perturb.adapters import adapter_for, batch_size
from ..perturb.targets import policy_type


def describe_policy(policy: nn.Module) -> dict[str, Any]:
    """What a calibration record says about the policy it was made with."""
    config = getattr(policy, "config", None)
    return {
        "type": policy_type(policy),
        "class": type(policy).__name__,
        "num_parameters": int(sum(p.numel() for p in policy.parameters())),
        "pretrained_path": str(getattr(config, "pretrained_path", None) or "") or None,
    }


class Monitor(ABC):
    """A runtime failure monitor of one policy.

    ``reset()`` at the start of an episode; ``predict(batch)`` returns the
    executed chunk (B, H, d) -- what the unmonitored policy would have
    returned -- and the raw score u_t (B,); ``fit(reference)`` for monitors
    that learn from successful reference rollouts.  Learned state lives in
    attributes ending with ``_``, as in scikit-learn.
    """

    name: str = "monitor"
    #: settings that do not change the score distribution (ignored when a calibration is checked)
    calibration_exempt: tuple[str, ...] = ("seed", "mode")
    requires_reference: bool = False

    def __init__(self, policy: nn.Module):
        self.policy = policy
        self.adapter = adapter_for(policy)
        self.episodes_: list[int] | None = None
        self._next_episode = 0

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
            self.episodes_ = None
        if self.episodes_ is None:
            self.episodes_ = [-1] * (num_entries or 1)
            self._resize_entries(len(self.episodes_))
            entries = None
        indices = list(range(len(self.episodes_))) if entries is None else [int(i) for i in entries]
        if seed is None or isinstance(seed, int):
            seeds = [None if seed is None else seed + j for j in range(len(indices))]
        else:
            seeds = list(seed)
            if len(seeds) != len(indices):
                raise ValueError(f"{len(seeds)} seeds for {len(indices)} entries")
        for i, s in zip(indices, seeds):
            if not 0 <= i < len(self.episodes_):
                raise IndexError(f"entry {i} out of range for {len(self.episodes_)} entries")
            episode = self._next_episode if s is None else int(s)
            self._next_episode = max(self._next_episode, episode) + 1
            self.episodes_[i] = episode
            self._start_entry(i, episode)

    @property
    def episode_(self) -> int | None:
        """The episode number of entry 0 (``None`` before the first reset)."""
        return self.episodes_[0] if self.episodes_ else None

    def _resize_entries(self, num_entries: int) -> None:
        """Drop per-entry state before ``num_entries`` entries start afresh."""

    def _start_entry(self, index: int, episode: int) -> None:
        """Draw what entry ``index`` keeps for the whole of episode ``episode``."""

    def _check_entries(self, batch: dict) -> int:
        """Start episode 0 if needed; return the batch size after checking it fits the entries."""
        if self.episodes_ is None:
            self.reset()
        B = batch_size(batch)
        E = len(self.episodes_)
        if E not in (1, B):
            raise ValueError(
                f"the monitor holds episodes for {E} entries but the batch has {B}; "
                f"call reset(num_entries={B}) (one episode per batch entry) or reset(num_entries=1)"
            )
        return B

    @torch.no_grad()
    def predict(self, batch: dict, noise: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(executed chunk (B, H, d), raw score u_t (B,)) for a pre-processed policy batch."""
        self.policy.eval()
        return self.predict_prepared(self.adapter.prepare(batch), noise)

    @abstractmethod
    def predict_prepared(self, batch: dict, noise: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """As :meth:`predict`, for a batch the policy has already prepared (the wrapper's entry point)."""

    def fit(self, reference) -> "Monitor":
        return self

    def _params(self) -> dict[str, Any]:
        return {}

    def settings(self) -> dict[str, Any]:
        """JSON-serialisable settings, as stored in a calibration record."""
        return {
            "name": self.name,
            "policy_type": policy_type(self.policy),
            **self._params(),
            "calibration_exempt": list(self.calibration_exempt),
        }

    def __repr__(self) -> str:
        params = ", ".join(f"{k}={v!r}" for k, v in self._params().items() if k != "targets")
        return f"{type(self).__name__}({params})"
