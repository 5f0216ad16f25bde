"""Activation noise: K variants of a policy by Gaussian noise on hidden activations (docs/method.md)."""

from __future__ import annotations

import torch
from torch import nn

from ..perturb.activation import DEFAULT_SIGMA, draw_row_seeds, noised
from ..perturb.lowrank import episode_generator
from ..scoring import POSITION_DIMS
from .perturbed_variants import MODES, PerturbedVariants

__all__ = ["MODES", "ActivationNoise"]


class ActivationNoise(PerturbedVariants):
    """PFD's protocol with the second perturbation family: noise on the targets' outputs instead of their weights.

    Variant 0 is the base policy; in variant k >= 1 the output h of every
    target layer becomes ``h + sigma * rms(h) * eps_k``, with ``rms(h)`` the
    root mean square of h over its features, per token, and ``eps_k`` i.i.d.
    N(0, 1), drawn afresh at every inference from generators seeded by (seed,
    episode) (`pfd_gym.perturb.activation`).  Everything else is PFD's: the
    targets (the policy type's preset or glob patterns), K, one generation
    noise z0 shared by all variants, u_t the population variance of their
    chunks (with PFD's ``reduce`` option), the batched / sequential passes
    and the asynchronous monitor.

    Args:
        policy: a lerobot policy (SmolVLA, pi0, pi0.5, ACT, ...) or any module
            with ``predict_action_chunk(batch) -> (B, H, d)``.
        sigma: the noise's RMS relative to each token's activation RMS
            (``None``: ``DEFAULT_SIGMA`` = 0.1, not tuned on data).  Not the
            same scale as PFD's sigma.
        num_variants: K, including the unperturbed variant 0.
        targets: ``"auto"`` (PFD's preset of the policy type) or glob
            pattern(s) over ``nn.Linear`` module names; ``target_names`` holds
            what they resolve to.
        seed: the noise of episode e comes from (seed, e); reproducible.
        mode: ``"batched"`` (variants along the batch axis) or
            ``"sequential"`` (K passes); both draw the same noise.
        exact_base: in batched mode, run variant 0 as its own pass at batch B,
            so that the executed chunk is bit for bit the unmonitored one (see
            :class:`~pfd_gym.PFD`).
        batch_dim: batch axis inside the target layers (``None``: per layer,
            from the policy type's layouts); checked at every call.
        reduce: what u_t averages, as for :class:`~pfd_gym.PFD` (``"mean"``,
            ``"normalized"``, which needs ``fit(reference)``, or ``"position"``).
        position_dims: the action dims ``reduce="position"`` keeps.

    Example (``policy`` and ``batch`` as for :class:`~pfd_gym.PFD`):
        >>> import torch
        >>> monitor = ActivationNoise(policy, sigma=0.1, num_variants=5, seed=0)
        >>> monitor.reset(seed=0)
        >>> noise = torch.randn(1, policy.config.chunk_size, policy.config.max_action_dim)
        >>> chunk, u = monitor.predict(batch, noise=noise)
        >>> torch.equal(chunk, policy.predict_action_chunk(batch, noise=noise))  # what the robot executes
        True
        >>> u.shape, bool(u[0] > 0)
        (torch.Size([1]), True)
    """

    name = "activation_noise"

    def __init__(
        self,
        policy: nn.Module,
        sigma: float | None = None,
        num_variants: int = 5,
        targets="auto",
        seed: int = 0,
        mode: str = "batched",
        batch_dim: int | None = None,
        exact_base: bool = True,
        reduce: str = "mean",
        position_dims=POSITION_DIMS,
    ):
        super().__init__(policy)
        self._set_reduce(reduce, position_dims)
        self._set_variants(DEFAULT_SIGMA if sigma is None else sigma, num_variants, targets, seed, mode, batch_dim,
                           exact_base)
        self._generators: list[torch.Generator] = []

    def _resize_entries(self, num_entries: int) -> None:
        self._generators = [None] * num_entries

    def _start_entry(self, index: int, episode: int) -> None:
        self._generators[index] = episode_generator(self.seed, episode)

    @property
    def extra_bytes(self) -> int:
        """Bytes held between inferences: none (the noise is drawn inside each pass and dropped)."""
        return 0

    def _variant_context(self, batch_size: int):
        row_seeds = draw_row_seeds(self._generators, batch_size)  # this inference's, drawn in call order

        def context(variants: range):
            return noised(self.policy, self.target_names, self.sigma, row_seeds, variants,
                          batch_dim=self.batch_dims, rows=len(variants) * batch_size)

        return context
