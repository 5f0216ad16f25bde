"""How a monitor calls a lerobot policy for action chunks.

Each policy family differs in three ways that matter here: which method
computes a chunk without touching the action queue, whether (and with what
shape) it takes generation noise, and whether work before the perturbed layers
can be shared by all variants.  Chunk calls go through the policy's *class*,
so that a wrapper that has patched the instance's methods is not re-entered.
"""

from __future__ import annotations

import inspect
from contextlib import ExitStack, contextmanager, nullcontext

import torch
from torch import nn

from .threads import patched_in_thread


def batch_size(batch: dict) -> int:
    """The leading size shared by every tensor of a policy batch."""
    sizes = {k: v.shape[0] for k, v in batch.items() if isinstance(v, torch.Tensor) and v.ndim > 0}
    if not sizes:
        raise ValueError("the batch holds no tensor; pass the pre-processed policy batch (dict of tensors)")
    if len(set(sizes.values())) != 1:
        raise ValueError(f"batch tensors disagree on the batch size: {sizes}")
    return next(iter(sizes.values()))


def repeat_batch(batch: dict, times: int) -> dict:
    """K copies of a batch along dim 0, variant-major (copy k holds rows k*B .. k*B+B-1)."""
    out = {}
    for key, value in batch.items():
        if isinstance(value, torch.Tensor) and value.ndim > 0:
            out[key] = value.repeat(times, *([1] * (value.ndim - 1)))
        elif isinstance(value, list | tuple) and value and all(isinstance(v, str) for v in value):
            out[key] = type(value)(list(value) * times)
        else:
            out[key] = value
    return out


class PolicyAdapter:
    """Calls for a generic lerobot-style policy with ``predict_action_chunk``."""

    #: module-name prefixes that run after the fan-out point (see ``shared_prefix``)
    fanout_prefixes: tuple[str, ...] = ()
    #: the policy method that computes one chunk; a wrapper intercepts it on the instance
    chunk_method: str = "predict_action_chunk"

    def __init__(self, policy: nn.Module):
        if not hasattr(type(policy), "predict_action_chunk"):
            raise TypeError(
                f"{type(policy).__name__} has no predict_action_chunk(batch); pfd-gym monitors lerobot-style "
                f"policies that return action chunks of shape (B, H, d)"
            )
        self.policy = policy

    @property
    def stochastic(self) -> bool:
        return "noise" in inspect.signature(type(self.policy).predict_action_chunk).parameters

    def noise_shape(self, batch: int) -> tuple[int, ...] | None:
        if not self.stochastic:
            return None
        config = self.policy.config
        return (batch, config.chunk_size, config.max_action_dim)

    def sample_noise(self, batch: int, device) -> torch.Tensor | None:
        """One z0 drawn exactly as the policy would draw it (same global RNG stream)."""
        shape = self.noise_shape(batch)
        if shape is None:
            return None
        model = getattr(self.policy, "model", None)
        if hasattr(model, "sample_noise"):
            return model.sample_noise(shape, device)
        return torch.randn(shape, device=device)

    def prepare(self, batch: dict) -> dict:
        """What ``predict_action_chunk`` does to a batch before the chunk computation."""
        return batch

    def chunk(self, batch: dict, noise: torch.Tensor | None) -> torch.Tensor:
        fn = type(self.policy).predict_action_chunk
        return fn(self.policy, batch, noise=noise) if noise is not None else fn(self.policy, batch)

    def can_share_prefix(self, targets: list[str]) -> bool:
        """Whether every target runs after the fan-out point (no targets: always, where there is one)."""
        return bool(self.fanout_prefixes) and all(t.startswith(self.fanout_prefixes) for t in targets)

    def shared_prefix(self, copies: int, cache: dict):
        """Context in which the unperturbed prefix runs once per batch and is repeated ``copies`` times."""
        return nullcontext()


class SmolVLAAdapter(PolicyAdapter):
    """SmolVLA: chunks from ``_get_action_chunk``; the prefix embedding is shared.

    ``select_action`` and ``predict_action_chunk`` both go through
    ``_get_action_chunk``; calling it on the class avoids re-entering a wrapper
    that intercepts it on the instance.  ``embed_prefix`` (vision encoder,
    language embedding, state projection) runs before every perturbed layer of
    the VLM text model, so with targets there it runs once at batch B and its
    outputs are repeated for every variant of a pass; the rest runs at batch
    (variants in the pass) * B.
    """

    fanout_prefixes = ("model.vlm_with_expert.vlm.model.text_model.", "model.vlm_with_expert.lm_expert.")
    chunk_method = "_get_action_chunk"

    @property
    def stochastic(self) -> bool:
        return True

    def prepare(self, batch: dict) -> dict:
        return self.policy._prepare_batch(batch)

    def chunk(self, batch: dict, noise: torch.Tensor | None) -> torch.Tensor:
        return type(self.policy)._get_action_chunk(self.policy, batch, noise)

    @contextmanager
    def shared_prefix(self, copies: int, cache: dict):
        """The first pass computes ``embed_prefix`` and keeps it in ``cache``; later passes reuse it.

        The patch acts in the current thread only (`pfd_gym.perturb.threads`).
        """

        def make(original):
            def embed_prefix_shared(*args, **kwargs):
                if "prefix" not in cache:
                    cache["prefix"] = original(*args, **kwargs)
                if copies == 1:
                    return cache["prefix"]
                return tuple(t.repeat(copies, *([1] * (t.ndim - 1))) for t in cache["prefix"])

            return embed_prefix_shared

        with patched_in_thread(self.policy.model, "embed_prefix", make):
            yield


class PiAdapter(PolicyAdapter):
    """pi0 / pi0.5: ``predict_action_chunk(batch, noise=...)`` forwards noise to ``sample_actions``.

    ``sample_actions`` embeds the prefix first (``PI0Pytorch.embed_prefix`` /
    ``PI05Pytorch.embed_prefix``: every camera through SigLIP and the
    projector, the language tokens through the embedding table); the PaliGemma
    language model then runs once on that prefix to fill the KV cache, and the
    action expert runs once per denoising step on the cache.  Every perturbed
    layer of the preset (the language model's ``down_proj``) runs after
    ``embed_prefix``, so with targets there it runs once at batch B for all
    variants and its outputs are repeated for each copy of a pass.  pi0's
    expert also reads the state at every denoising step (``embed_suffix``), so
    ``prepare_state`` is repeated alongside; pi0.5 carries the state in its
    language tokens and has no ``prepare_state``.
    """

    fanout_prefixes = (
        "model.paligemma_with_expert.paligemma.model.language_model.",
        "model.paligemma_with_expert.gemma_expert.",
        "model.state_proj",
        "model.action_in_proj",
        "model.action_out_proj",
        "model.action_time_mlp_",  # pi0
        "model.time_mlp_",  # pi0.5
    )

    @property
    def stochastic(self) -> bool:
        return True

    @contextmanager
    def shared_prefix(self, copies: int, cache: dict):
        """The first pass computes ``embed_prefix`` and keeps it in ``cache``; later passes reuse it."""

        def repeat(t: torch.Tensor) -> torch.Tensor:
            return t if copies == 1 else t.repeat(copies, *([1] * (t.ndim - 1)))

        def make_embed(original):
            def embed_prefix_shared(*args, **kwargs):
                if "prefix" not in cache:
                    cache["prefix"] = original(*args, **kwargs)
                return tuple(repeat(t) for t in cache["prefix"])

            return embed_prefix_shared

        # Each patch acts in the current thread only (pfd_gym.perturb.threads).
        with ExitStack() as stack:
            stack.enter_context(patched_in_thread(self.policy.model, "embed_prefix", make_embed))
            if hasattr(type(self.policy), "prepare_state"):  # pi0 only
                stack.enter_context(
                    patched_in_thread(self.policy, "prepare_state", lambda original: lambda b: repeat(original(b)))
                )
            yield
