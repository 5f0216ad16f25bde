"""The deep-ensemble reference: independently trained policies' chunks under the same noise.

PFD stands in for a posterior over the policy's weights with random low-rank perturbations; a deep
ensemble (the same architecture and data, other seeds) is the usual epistemic reference. u_t is the
variance score of the K = 1 + len(members) chunks, computed as PFD's (`pfd_gym.scoring.chunk_variance`,
the same ``reduce``): chunk 0 is the monitored policy's own, on the noise z0 it draws as it would
unmonitored (so the executed chunk is unchanged), and every member computes its chunk from the same
prepared batch and the same z0. The members are only read: eval mode, no hooks, no gradient.

Cost: one full chunk computation per member per inference (no shared prefix: each member has its own
vision and language weights), and each member's weights in memory.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from ..perturb.policy_types import adapter_for
from ..scoring import POSITION_DIMS
from .base import VarianceMonitor, weights_fingerprint


class Ensemble(VarianceMonitor):
    """u_t = the variance score of the policy's chunk and its ``members``' chunks under the same z0.

    ``members`` are other trained instances of the policy's class (same chunk length and action
    dimension), e.g. ``load_policy(...)``'s ``.policy`` of checkpoints trained with other seeds.

    Example (``policy`` and ``batch`` as for :class:`~pfd_gym.PFD`; random members stand in for
    trained ones):
        >>> from pfd_gym.policies import make_policy_from_config, tiny_smolvla_config
        >>> others = [make_policy_from_config(tiny_smolvla_config()) for _ in range(2)]  # lerobot says what it builds
        Reducing ...
        >>> ensemble = Ensemble(policy, others)
        >>> chunk, u = ensemble.predict(batch)
        >>> chunk.shape[0], bool(u[0] > 0)
        (1, True)
    """

    name = "ensemble"

    def __init__(self, policy: nn.Module, members: Sequence[nn.Module], reduce: str = "mean",
                 position_dims=POSITION_DIMS):
        super().__init__(policy)
        members = tuple(members)
        if not members:
            raise ValueError("an ensemble needs at least one member besides the monitored policy")
        for i, m in enumerate(members):
            if type(m) is not type(policy):
                raise ValueError(f"member {i} is a {type(m).__name__}, the policy a {type(policy).__name__}; "
                                 f"an ensemble's members are other trainings of the same policy")
            if m is policy:
                raise ValueError(f"member {i} is the monitored policy itself; pass the other trainings only")
            for key in ("chunk_size", "max_action_dim"):
                a, b = getattr(policy.config, key, None), getattr(m.config, key, None)
                if a != b:
                    raise ValueError(f"member {i} has {key} {b}, the policy {a}: their chunks cannot be compared")
        self.members = members
        self._set_reduce(reduce, position_dims)
        self._adapters = [adapter_for(m) for m in members]

    def settings(self) -> dict[str, Any]:
        out = super().settings()
        out["members"] = [weights_fingerprint(m) for m in self.members]  # a threshold belongs to these weights
        return out

    def __repr__(self, N_CHAR_MAX: int = 700) -> str:
        return (f"Ensemble({type(self.policy).__name__}, members={len(self.members)} x "
                f"{type(self.members[0]).__name__}, position_dims={self.position_dims!r}, reduce={self.reduce!r})")

    def _split(self, batch: dict, noise: torch.Tensor | None):
        B, noise = self._entry_noise(batch, noise)
        first = self.adapter.chunk(dict(batch), noise)[None]

        def rest() -> torch.Tensor:
            chunks = []
            for member, adapter in zip(self.members, self._adapters):
                member.eval()
                chunks.append(adapter.chunk(dict(batch), noise).to(first.dtype))
            return torch.stack(chunks)

        return first, rest

    #: chunk 0 (the executed one) is computed before the members'
    defers_score = True

    def scoring_modules(self) -> list[nn.Module]:
        return [self.policy, *self.members]  # the worker's passes are the members'

