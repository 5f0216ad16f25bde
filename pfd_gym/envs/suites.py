"""Named task suites: tasks whose objects or goals move every episode.

A policy can only solve these from the image, since ``agent_pos`` holds the hand
alone and the object / goal position changes per episode. Every task's scripted
expert succeeds on nearly every seed (docs/envs.md lists the measurements).
"""

from __future__ import annotations

SUITES: dict[str, tuple[str, ...]] = {
    # Four tasks with large, distinctly shaped objects: the smallest suite that
    # still needs language (four scenes) and vision (positions vary).
    "mw4": (
        "drawer-open-v3",
        "button-press-topdown-v3",
        "window-open-v3",
        "handle-press-v3",
    ),
    # Ten tasks, LIBERO-sized. Pairs that share a scene (drawer open/close,
    # window open/close) can only be told apart by the instruction. door-open
    # is left out: its expert fails on about 1 seed in 10.
    "mw10": (
        "drawer-open-v3",
        "drawer-close-v3",
        "button-press-topdown-v3",
        "button-press-v3",
        "window-open-v3",
        "window-close-v3",
        "lever-pull-v3",
        "handle-press-v3",
        "coffee-button-v3",
        "plate-slide-v3",
    ),
}


def suite_tasks(suite: str) -> tuple[str, ...]:
    """The tasks of `suite`; raises ValueError listing the valid suite names."""
    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r}; valid suites: {', '.join(SUITES)}")
    return SUITES[suite]
