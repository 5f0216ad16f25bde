"""Which ``nn.Linear`` layers of a policy get perturbed (docs/method.md, item 2).

The preset of each lerobot policy type (`policy_types.POLICY_TYPES`) names
the MLP down-projection (or its analogue) of every transformer layer of the
vision-language part except the first; glob patterns over module names
select anything else.
"""

from __future__ import annotations

import difflib
import fnmatch
import re

from torch import nn

from .policy_types import require_known_type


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
        preset = require_known_type(module)
        names = fnmatch.filter(candidates, preset.targets)
        if not names:
            raise _no_match_error(preset.targets, candidates)
        if preset.skip_first:
            first = min(_layer_index(n) for n in names)
            names = [n for n in names if _layer_index(n) != first]
        if not names:
            raise ValueError(f"preset {preset.targets!r} matches only the first layer; nothing is left to perturb")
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
