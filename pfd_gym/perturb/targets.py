"""Which ``nn.Linear`` layers of a policy get perturbed (DESIGN.md section 2, item 2).

A preset per lerobot policy type names the MLP down-projection (or its
analogue) of every transformer layer of the vision-language part except the
first; glob patterns over module names select anything else.
"""

from __future__ import annotations

import difflib
import fnmatch
import re
from dataclasses import dataclass

from torch import nn


@dataclass(frozen=True)
class TargetPreset:
    """Where PFD perturbs one policy family, and how its layers lay out a batch."""

    pattern: str  # glob over module names
    skip_first: bool = True  # leave the layer with the lowest index unperturbed
    sigma: float = 0.1  # default perturbation scale; choose it on in-distribution data
    # (glob over module names, batch axis) for the layers whose inputs do not put the batch on axis 0;
    # it holds for any target of the policy, preset or not
    layouts: tuple[tuple[str, int], ...] = ()

    def batch_dim(self, name: str) -> int:
        """The batch (and variant) axis of module ``name``'s input and output."""
        for pattern, dim in self.layouts:
            if fnmatch.fnmatchcase(name, pattern):
                return dim
        return 0


PRESETS: dict[str, TargetPreset] = {
    "smolvla": TargetPreset("model.vlm_with_expert.vlm.model.text_model.layers.*.mlp.down_proj", sigma=0.1),
    "pi0": TargetPreset(
        "model.paligemma_with_expert.paligemma.model.language_model.layers.*.mlp.down_proj", sigma=0.6
    ),
    "pi05": TargetPreset(
        "model.paligemma_with_expert.paligemma.model.language_model.layers.*.mlp.down_proj", sigma=0.6
    ),
    # ACT's transformers (encoder, decoder, VAE encoder) are sequence-first: (S, B, D) inside their layers.
    "act": TargetPreset(
        "model.encoder.layers.*.linear2",
        sigma=0.05,
        layouts=(("model.encoder.*", 1), ("model.decoder.*", 1), ("model.vae_encoder.*", 1)),
    ),
}


def policy_type(policy: nn.Module) -> str | None:
    """The lerobot policy type (``config.type`` or the class's ``name``), if any."""
    config = getattr(policy, "config", None)
    kind = getattr(config, "type", None) or getattr(policy, "name", None)
    return kind if isinstance(kind, str) else None


def preset_for(policy: nn.Module) -> TargetPreset:
    kind = policy_type(policy)
    if kind not in PRESETS:
        raise ValueError(
            f"no target preset for policy type {kind!r} ({type(policy).__name__}); presets exist for "
            f"{sorted(PRESETS)}. Pass targets=[glob patterns over module names] instead, e.g. "
            f"targets=['model.encoder.layers.*.mlp.fc2']"
        )
    return PRESETS[kind]


def linear_names(module: nn.Module) -> list[str]:
    return [name for name, m in module.named_modules() if isinstance(m, nn.Linear)]


_INDEX = re.compile(r"\.(\d+)\.")


def _layer_index(name: str) -> int:
    match = _INDEX.search(name)
    return int(match.group(1)) if match else -1


def _no_match_error(what: str, candidates: list[str]) -> ValueError:
    close = difflib.get_close_matches(what, candidates, n=5, cutoff=0.3)
    shown = candidates if len(candidates) <= 60 else candidates[:60] + [f"... and {len(candidates) - 60} more"]
    hint = f" Closest: {close}." if close else ""
    return ValueError(
        f"target pattern {what!r} matches no nn.Linear module.{hint} "
        f"Candidates ({len(candidates)}):\n  " + "\n  ".join(shown)
    )


def resolve_targets(module: nn.Module, targets="auto") -> list[str]:
    """Names of the ``nn.Linear`` modules to perturb, in module order.

    ``targets`` is ``"auto"`` (the preset of the lerobot policy type), one glob
    pattern, or a list of them.  Raises ``ValueError`` listing the candidate
    ``nn.Linear`` names when a pattern matches nothing.
    """
    candidates = linear_names(module)
    if isinstance(targets, str) and targets == "auto":
        preset = preset_for(module)
        names = fnmatch.filter(candidates, preset.pattern)
        if not names:
            raise _no_match_error(preset.pattern, candidates)
        if preset.skip_first:
            first = min(_layer_index(n) for n in names)
            names = [n for n in names if _layer_index(n) != first]
        if not names:
            raise ValueError(f"preset {preset.pattern!r} matches only the first layer; nothing is left to perturb")
        return names
    patterns = [targets] if isinstance(targets, str) else list(targets)
    if not patterns:
        raise ValueError("targets is empty: pass 'auto' or at least one glob pattern")
    selected: set[str] = set()
    for pattern in patterns:
        hits = fnmatch.filter(candidates, pattern)
        if not hits:
            raise _no_match_error(pattern, candidates)
        selected.update(hits)
    return [n for n in candidates if n in selected]
