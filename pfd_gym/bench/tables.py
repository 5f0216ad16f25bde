"""Cell and table formats every Markdown table of pfd-bench shares (report, mix tables, comparisons)."""

from __future__ import annotations

import math

from .config import METHOD_LABELS

#: the control rows' labels (docs/method.md item 10)
CONTROL_LABELS = {"length": "*length* (control)", "null": "*null* (control)"}


def fmt(value, digits: int = 3) -> str:
    """A number to ``digits`` decimals; ``-`` for None or NaN."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:.{digits}f}"


def with_ci(r: dict, key: str, ci: str = "_ci") -> str:
    """``value [low, high]`` of ``r[key]`` and ``r[key + ci]``."""
    lo, hi = r.get(f"{key}{ci}", [None, None])
    return f"{fmt(r.get(key))} [{fmt(lo)}, {fmt(hi)}]"


def false_alarm_table(per_method: dict[str, dict], methods: list[str]) -> str | None:
    """Per method: the held-out successes its conformal threshold flags, with the 95% interval.

    ``per_method`` maps a method to an entry holding ``false_alarm``
    (`pfd_gym.evaluation.heldout_false_alarm_rate`'s result, or None).
    """
    rows = [(m, per_method[m].get("false_alarm")) for m in methods if m in per_method]
    rows = [(m, fa) for m, fa in rows if fa]
    if not rows:
        return None
    lines = ["| method | flagged / held-out successes | rate | 95% interval | alpha |", "|---|---|---|---|---|"]
    for m, fa in rows:
        lines.append(f"| {METHOD_LABELS.get(m, m)} | {fa['flagged']} / {fa['num_rollouts']} | {fa['rate']:.3f} "
                     f"| {fa['low']:.3f}-{fa['high']:.3f} | {fa['alpha']:g} |")
    return "\n".join(lines)
