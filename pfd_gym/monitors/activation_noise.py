"""Activation noise: K variants of a policy by Gaussian noise on hidden activations (docs/method.md)."""

from __future__ import annotations

import torch
from torch import nn

from ..perturb.activation import DEFAULT_SIGMA, draw_row_seeds, noised
from ..perturb.lowrank import episode_generator
from ..perturb.policy_types import known_type
from ..perturb.targets import resolve_targets
from ..scoring import POSITION_DIMS
from .base import VarianceMonitor
from .passes import Pass, repeat_noise, split_passes, variant_groups

MODES = ("batched", "sequential")


class ActivationNoise(VarianceMonitor):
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
    calibration_exempt = ("seed", "mode", "exact_base", "batch_dim")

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
        if num_variants < 2:
            raise ValueError(f"num_variants must be >= 2 (variant 0 plus at least one perturbed), got {num_variants}")
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        sigma = DEFAULT_SIGMA if sigma is None else sigma
        if sigma < 0:
            raise ValueError(f"sigma must be >= 0, got {sigma}")
        self.sigma = float(sigma)
        self.num_variants = int(num_variants)
        self.targets = targets
        self.seed = int(seed)
        self.mode = mode
        self.batch_dim = batch_dim
        self.exact_base = bool(exact_base)
        #: the nn.Linear modules whose outputs get noise, resolved from ``targets``
        self.target_names = resolve_targets(policy, targets)
        preset = known_type(policy)
        self.batch_dims = {
            name: int(batch_dim) if batch_dim is not None else (preset.batch_dim(name) if preset else 0)
            for name in self.target_names
        }
        self._generators: list[torch.Generator] = []

    def settings(self):
        # The resolved names, so that "auto" and the same names given explicitly calibrate alike.
        return {**super().settings(), "targets": list(self.target_names)}

    def _resize_entries(self, num_entries: int) -> None:
        self._generators = [None] * num_entries

    def _start_entry(self, index: int, episode: int) -> None:
        self._generators[index] = episode_generator(self.seed, episode)

    @property
    def extra_bytes(self) -> int:
        """Bytes held between inferences: none (the noise is drawn inside each pass and dropped)."""
        return 0

    @property
    def defers_score(self) -> bool:
        """Whether :meth:`predict_split` returns the chunk before the perturbed variants run."""
        return self.mode == "sequential" or self.exact_base

    @torch.no_grad()
    def predict_prepared(self, batch: dict, noise: torch.Tensor | None = None):
        """Run all K variants; return (variant 0's chunk (B, H, d), u_t (B,))."""
        chunk, score = self.predict_split(batch, noise)
        return chunk, score()

    @torch.no_grad()
    def predict_split(self, batch: dict, noise: torch.Tensor | None = None):
        """(variant 0's chunk (B, H, d), a callable that runs the noisy variants and returns u_t (B,)).

        As `PFD.predict_split`: the callable may run in another thread
        (`AsyncMonitor`); this inference's noise seeds are drawn here, in call
        order, so the score is the same wherever it runs.
        """
        self._check_ready()
        first, rest = self._split_variants(batch, noise)

        def score() -> torch.Tensor:
            return self.variance_score(torch.cat([first, rest()]))

        return first[0], score

    @torch.no_grad()
    def variant_chunks(self, batch: dict, noise: torch.Tensor | None = None) -> torch.Tensor:
        """The K variants' chunks, shape (K, B, H, d), all on the same generation noise (one inference)."""
        first, rest = self._split_variants(batch, noise)
        return torch.cat([first, rest()])

    def _split_variants(self, batch: dict, noise: torch.Tensor | None):
        B = self._check_entries(batch)
        if noise is None:
            noise = self.adapter.sample_noise(B, next(self.policy.parameters()).device)
        elif noise.shape[0] != B:
            raise ValueError(f"noise has batch size {noise.shape[0]} but the batch has {B}; pass one z0 per entry")
        row_seeds = draw_row_seeds(self._generators, B)
        passes = [
            Pass(
                copies=len(v),
                noise=repeat_noise(noise, len(v)),
                context=lambda v=v: noised(
                    self.policy, self.target_names, self.sigma, row_seeds, v,
                    batch_dim=self.batch_dims, rows=len(v) * B,
                ),
            )
            for v in variant_groups(self.num_variants, self.mode, self.exact_base)
        ]
        return split_passes(self.adapter, batch, passes, self.adapter.can_share_prefix(self.target_names))
