"""Recorded rollouts: the policy inputs of every inference, to fit and score monitors offline.

A rollout runs once with the base policy while an :class:`InputRecorder` keeps each
inference's prepared policy batch and its generation noise z0; any monitor
then scores the very same inputs (``score_rollouts``), as the paper's
real-robot protocol does.  A :class:`ReferenceSet` of successful
in-distribution rollouts fits the monitors that need one.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from .base import Monitor


def _row(batch: dict, i: int) -> dict:
    out = {}
    for key, value in batch.items():
        if isinstance(value, torch.Tensor) and value.ndim > 0:
            out[key] = value[i : i + 1].detach().cpu().clone()
        elif isinstance(value, list | tuple):
            out[key] = list(value[i : i + 1])
        else:
            out[key] = value
    return out


def _cat(batches: Sequence[dict]) -> dict:
    out = {}
    for key, value in batches[0].items():
        if isinstance(value, torch.Tensor) and value.ndim > 0:
            out[key] = torch.cat([b[key] for b in batches])
        elif isinstance(value, list):
            out[key] = [v for b in batches for v in b[key]]
        else:
            out[key] = value
    return out


@dataclass
class RecordedInference:
    """One inference: the prepared policy batch (batch size 1) and its noise z0 (or None)."""

    batch: dict
    noise: torch.Tensor | None


@dataclass
class RecordedRollout:
    """The inferences of one episode, its outcome and where it came from."""

    inferences: list[RecordedInference]
    success: bool | None = None
    seed: int | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def batches(self, max_batch: int = 32) -> Iterator[tuple[dict, torch.Tensor | None]]:
        """The inferences concatenated into batches of at most ``max_batch`` rows."""
        for start in range(0, len(self.inferences), max_batch):
            part = self.inferences[start : start + max_batch]
            noise = None if part[0].noise is None else torch.cat([p.noise for p in part])
            yield _cat([p.batch for p in part]), noise


@dataclass
class ReferenceSet:
    """Recorded rollouts (a reference set: successful in-distribution ones only)."""

    rollouts: list[RecordedRollout]

    def __post_init__(self):
        failed = [i for i, r in enumerate(self.rollouts) if r.success is False]
        if failed:
            raise ValueError(f"a reference set holds successful rollouts only; rollouts {failed} failed")

    def __len__(self) -> int:
        return len(self.rollouts)

    def batches(self, max_batch: int = 32):
        for rollout in self.rollouts:
            yield from rollout.batches(max_batch)

    def save(self, path: str | Path) -> Path:
        return save_rollouts(self.rollouts, path)

    @classmethod
    def load(cls, path: str | Path) -> "ReferenceSet":
        return cls(load_rollouts(path))


def save_rollouts(rollouts: Sequence[RecordedRollout], path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save([r.__dict__ | {"inferences": [i.__dict__ for i in r.inferences]} for r in rollouts], path)
    return path


def load_rollouts(path: str | Path) -> list[RecordedRollout]:
    # Our own files: tensors, lists and plain dicts (weights_only keeps torch.load safe).
    raw = torch.load(path, weights_only=True)
    return [
        RecordedRollout(**{**r, "inferences": [RecordedInference(**i) for i in r["inferences"]]}) for r in raw
    ]


class InputRecorder(Monitor):
    """A pass-through monitor that keeps each inference's inputs (batch and noise z0); its score is always 0.

    Use it in place of a monitor (``PFDMonitorWrapper(env, policy, InputRecorder(policy))``)
    and collect each finished episode with :meth:`finish`; score the kept inputs with any monitor later
    (:func:`score_rollouts`).  Formerly ``Recorder``.
    """

    name = "record"  # the prefix of its info keys and its name in settings: unchanged by the rename

    def __init__(self, policy: nn.Module):
        super().__init__(policy)
        self._current: list[list[RecordedInference]] = []

    def _resize_entries(self, num_entries: int) -> None:
        self._current = []

    def _start_entry(self, index: int, episode: int) -> None:
        if index == len(self._current):
            self._current.append([])
        else:
            self._current[index] = []

    @torch.no_grad()
    def predict_prepared(self, batch: dict, noise: torch.Tensor | None = None):
        B, noise = self._entry_noise(batch, noise)
        chunk = self.adapter.chunk(dict(batch), noise)
        for i in range(B):
            entry = i if len(self._current) == B else 0
            z = None if noise is None else noise[i : i + 1].detach().cpu().clone()
            self._current[entry].append(RecordedInference(_row(batch, i), z))
        return chunk, torch.zeros(B)

    def finish(self, index: int = 0, success: bool | None = None, seed: int | None = None, **meta) -> RecordedRollout:
        """The recorded episode of entry ``index``."""
        episode = self._episodes[index] if seed is None and self._episodes else seed
        return RecordedRollout(list(self._current[index]), success=success, seed=episode, meta=meta)


@torch.no_grad()
def score_rollouts(monitor: Monitor, rollouts: Sequence[RecordedRollout], max_batch: int = 32) -> list[np.ndarray]:
    """Raw scores u_t of every recorded inference, one array per rollout.

    Each rollout is one episode for the monitor (``reset(seed=rollout.seed)``,
    so PFD draws that episode's factors); its inferences are scored in
    batches, which gives the same numbers as scoring them one by one.
    """
    out = []
    for j, rollout in enumerate(rollouts):
        monitor.reset(seed=rollout.seed if rollout.seed is not None else j, num_entries=1)
        scores = []
        for batch, noise in rollout.batches(max_batch):
            scores.append(monitor.predict_prepared(batch, noise)[1].detach().float().cpu().numpy())
        out.append(np.concatenate(scores) if scores else np.zeros(0))
    return out


def __getattr__(name: str):
    if name == "Recorder":  # the former name, kept for one release
        warnings.warn("pfd_gym.monitors.reference.Recorder is renamed InputRecorder; the old name is removed in 0.3.0",
                      DeprecationWarning, stacklevel=2)
        return InputRecorder
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
