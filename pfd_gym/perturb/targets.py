"""Which ``nn.Linear`` layers of a policy get perturbed (docs/method.md, item 2).

The preset of each lerobot policy type (`policy_types.POLICY_TYPES`) names
the MLP down-projection (or its analogue) of every transformer layer of the
vision-language part except the first; the type's named target sets
(``"expert"``, ``"vision"``, ``"all"`` for SmolVLA and pi0 / pi0.5,
``"decoder"``, ``"all"`` for ACT) name other parts the same way; glob
patterns over module names select anything else.
"""

from __future__ import annotations

import difflib
import fnmatch
import re

from torch import nn

from .policy_types import TargetGroup, known_type, require_known_type


def linear_names(module: nn.Module) -> list[str]:
    return [name for name, m in module.named_modules() if isinstance(m, nn.Linear)]


_INDEX = re.compile(r"\.(\d+)\.")


def _layer_index(name: str) -> int:
    match = _INDEX.search(name)
    return int(match.group(1)) if match else -1


def _no_match_error(what: str, candidates: list[str], sets: tuple[str, ...] = ()) -> ValueError:
    close = difflib.get_close_matches(what, candidates, n=5, cutoff=0.3)
    shown = candidates if len(candidates) <= 60 else candidates[:60] + [f"... and {len(candidates) - 60} more"]
    hint = f" Closest: {close}." if close else ""
    if sets:
        hint += f" Named target sets of this policy type: {', '.join(sets)}."
    return ValueError(
        f"target pattern {what!r} matches no nn.Linear module.{hint} "
        f"Candidates ({len(candidates)}):\n  " + "\n  ".join(shown)
    )


def _group(candidates: list[str], group: TargetGroup, sets: tuple[str, ...] = ()) -> list[str]:
    """The candidates ``group`` selects (its first layer left out where it says so)."""
    names = fnmatch.filter(candidates, group.pattern)
    if not names:
        raise _no_match_error(group.pattern, candidates, sets)
    if group.skip_first:
        first = min(_layer_index(n) for n in names)
        names = [n for n in names if _layer_index(n) != first]
    if not names:
        raise ValueError(f"target pattern {group.pattern!r} matches only the first layer; nothing is left to perturb")
    return names


def resolve_targets(module: nn.Module, targets="auto") -> list[str]:
    """Names of the ``nn.Linear`` modules to perturb, in module order.

    ``targets`` is ``"auto"`` (the preset of the lerobot policy type), the
    name of one of the type's target sets (``"preset"``, ``"expert"``, ...;
    `policy_types.PolicyType.target_sets`), one glob pattern, or a list of
    glob patterns.  Raises ``ValueError`` listing the candidate ``nn.Linear``
    names when a pattern matches nothing.
    """
    candidates = linear_names(module)
    info = known_type(module)
    sets = info.target_set_names if info is not None else ()
    if isinstance(targets, str) and targets == "auto":
        groups, sets = require_known_type(module).preset_groups, ()
    elif isinstance(targets, str) and targets in sets:
        groups, sets = info.target_set(targets), ()
    else:
        patterns = [targets] if isinstance(targets, str) else list(targets)
        if not patterns:
            raise ValueError("targets is empty: pass 'auto' or at least one glob pattern")
        groups = [TargetGroup(p, skip_first=False) for p in patterns]
    selected: set[str] = set()
    for group in groups:
        selected.update(_group(candidates, group, sets))
    return [n for n in candidates if n in selected]
