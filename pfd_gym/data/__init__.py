"""Datasets: expert demonstrations, monitored collection and offline scoring, all as local LeRobotDatasets.

    pfd-record --suite mw4 --episodes-per-task 200
    pfd-collect --policy smolvla_mw4 --tasks drawer-open-v3 --calibration calib.json --terminate-on-alarm --root DIR
    pfd-score-dataset --dataset.root DIR --policy.path smolvla_mw4

See `pfd_gym.data.record`, `pfd_gym.data.collect`, `pfd_gym.data.score_dataset`,
the column definitions in `pfd_gym.data.columns`, docs/data.md and docs/policies.md.
"""

from __future__ import annotations

_EXPORTS = {
    "DEFAULT_DATA_HOME": "record",
    "DEMO_SEED_BASE": "record",
    "FPS": "record",
    "dataset_features": "record",
    "default_root": "record",
    "demo_seed": "record",
    "record_demonstrations": "record",
    "rollout_expert": "record",
    # not `collect` / `score_dataset`: importing a submodule sets the package attribute of its name
    "MonitorOptions": "collect",
    "inference_noise": "collect",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    # Lazy, so that `python -m pfd_gym.data.record` does not import the module twice.
    if name in _EXPORTS:
        import importlib

        module = importlib.import_module(f"{__name__}.{_EXPORTS[name]}")
        return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
