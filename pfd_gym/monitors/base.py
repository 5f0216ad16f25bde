"""The interface every monitor of pfd-gym implements."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import torch
from torch import nn

from ..perturb.adapters import adapter_for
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

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode."""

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
