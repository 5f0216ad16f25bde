"""Demonstrations: Meta-World's scripted experts recorded into local LeRobotDatasets.

    pfd-record --suite mw4 --episodes-per-task 200

See `pfd_gym.data.record` and docs/policies.md.
"""

from __future__ import annotations

__all__ = [
    "DEFAULT_DATA_HOME",
    "DEMO_SEED_BASE",
    "FPS",
    "dataset_features",
    "default_root",
    "demo_seed",
    "record_demonstrations",
    "rollout_expert",
]


def __getattr__(name: str):
    # Lazy, so that `python -m pfd_gym.data.record` does not import the module twice.
    if name in __all__:
        from . import record

        return getattr(record, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
