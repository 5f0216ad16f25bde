"""The Sampling baseline: K chunks of the unperturbed policy under independent noise."""

from __future__ import annotations

import torch
from torch import nn

from ..perturb.lowrank import episode_generator
from ..scoring import POSITION_DIMS
from .base import VarianceMonitor
from .passes import Pass, split_passes

MODES = ("batched", "sequential")


class Sampling(VarianceMonitor):
    """u_t = the variance score of K chunks drawn with independent noise z_k.

    Sample 0 uses the policy's own z0 (drawn as the unmonitored policy would),
    so the executed chunk is the unmonitored one; samples 1..K-1 take their
    noise from a private generator seeded per episode, so that monitoring
    leaves the global random stream -- and every later action -- as it was.
    Meaningless for a deterministic policy, which is refused.  ``reduce`` and
    ``position_dims`` choose what u_t averages, as for :class:`~pfd_gym.PFD`.

    Example (``policy`` and ``batch`` as for :class:`~pfd_gym.PFD`):
        >>> sampling = Sampling(policy, num_samples=5, seed=0)
        >>> chunk, u = sampling.predict(batch)
        >>> chunk.shape[0], u.shape
        (1, torch.Size([1]))
    """

    name = "sampling"

    def __init__(self, policy: nn.Module, num_samples: int = 5, seed: int = 0, mode: str = "batched",
                 reduce: str = "mean", position_dims=POSITION_DIMS):
        super().__init__(policy)
        if not self.adapter.stochastic:
            raise ValueError(
                f"Sampling needs a stochastic policy (flow matching or diffusion); {type(policy).__name__} is "
                f"deterministic, so every sample would be the same chunk. Use PFD for it instead."
            )
        if num_samples < 2:
            raise ValueError(f"num_samples must be >= 2, got {num_samples}")
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        self.num_samples = int(num_samples)
        self.seed = int(seed)
        self.mode = mode
        self._set_reduce(reduce, position_dims)
        self._generators: list[torch.Generator] = []

    def _resize_entries(self, num_entries: int) -> None:
        self._generators = []

    def _start_entry(self, index: int, episode: int) -> None:
        g = episode_generator(self.seed, episode)
        if index == len(self._generators):
            self._generators.append(g)
        else:
            self._generators[index] = g

    def extra_noise(self, z0: torch.Tensor) -> torch.Tensor:
        """Noise of samples 1..K-1, (K-1, B, H, D), from the entries' private generators."""
        rows = []
        for entry in self._row_entries(z0.shape[0]):
            g = self._generators[entry]
            rows.append(torch.randn((self.num_samples - 1, *z0.shape[1:]), generator=g, device="cpu"))
        return torch.stack(rows, dim=1).to(device=z0.device, dtype=z0.dtype)

    def sample_chunks(self, batch: dict, noise: torch.Tensor | None = None) -> torch.Tensor:
        """The K samples' chunks, (K, B, H, d); sample 0 on ``noise`` (or the policy's own z0)."""
        first, rest = self._split(batch, noise)
        return torch.cat([first, rest()])

    def _split(self, batch: dict, noise: torch.Tensor | None):
        B, noise = self._entry_noise(batch, noise)
        extra = self.extra_noise(noise)  # drawn here, in call order, whichever thread runs the samples
        K = self.num_samples
        if self.mode == "sequential":
            passes = [Pass(1, noise)] + [Pass(1, extra[k]) for k in range(K - 1)]
        else:
            passes = [Pass(1, noise), Pass(K - 1, extra.reshape(-1, *noise.shape[1:]))]
        return split_passes(self.adapter, batch, passes, share_prefix=self.adapter.can_share_prefix([]))

    #: sample 0 (the executed chunk) always runs alone, before the other samples
    defers_score = True
