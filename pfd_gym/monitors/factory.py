"""The one place a monitor is built by name: the wrapper, ``lerobot-eval --monitor`` and pfd-bench all call it.

Building a monitor by name involves more than its class: ACE's delta
positions must undo the policy's action and state normalisation, and the
statistics for that live in the policy's lerobot processors.  Doing it here
once means a monitor name scores the same wherever it runs.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from torch import nn

from .ace import ACE
from .activation_noise import ActivationNoise
from .base import Monitor
from .embedding import RND, PCAKMeans
from .ensemble import Ensemble
from .learned import LearnedDetector
from .pfd import PFD
from .sampling import Sampling
from .stac import STAC

#: monitors by name, as the plugin and the benchmark select them
MONITORS: dict[str, type[Monitor]] = {m.name: m for m in (PFD, Sampling, ACE, PCAKMeans, RND, ActivationNoise, STAC,
                                                           LearnedDetector, Ensemble)}

#: K is ``num_variants`` for PFD and activation noise and ``num_samples`` for the sampling-based monitors
_K_PARAM = {"pfd": "num_variants", "activation_noise": "num_variants", "sampling": "num_samples", "ace": "num_samples",
            "stac": "num_samples"}


def _step_stats(pipeline, key: str) -> dict | None:
    for step in getattr(pipeline, "steps", []):
        stats = getattr(step, "_tensor_stats", None) or getattr(step, "stats", None) or {}
        if key in stats and "mean" in stats[key] and "std" in stats[key]:
            entry = stats[key]
            return {k: np.asarray(_numpy(entry[k]), dtype=np.float64).tolist() for k in ("mean", "std")}
    return None


def _numpy(value):
    try:
        return value.detach().cpu().numpy()
    except AttributeError:
        return np.asarray(value)


def _mean_std(pipeline, feature_type) -> bool:
    for step in getattr(pipeline, "steps", []):
        norm_map = getattr(step, "norm_map", None)
        if norm_map:
            mode = norm_map.get(feature_type)
            return mode is not None and str(getattr(mode, "value", mode)).upper() == "MEAN_STD"
    return False


def normalizer_stats(preprocessor, postprocessor) -> dict[str, dict | None]:
    """Mean / std of ``action`` and ``observation.state`` from a policy's lerobot processors.

    ``None`` for a key the processors do not normalise (e.g. a random-weight
    policy whose processors hold no statistics).  Raises ``ValueError`` for a
    key normalised other than MEAN_STD, which ACE's delta positions cannot undo.
    """
    from lerobot.configs import FeatureType

    out = {}
    for key, ftype, pipeline in (
        ("action", FeatureType.ACTION, postprocessor),
        ("observation.state", FeatureType.STATE, preprocessor),
    ):
        stats = _step_stats(postprocessor, key) or _step_stats(preprocessor, key)
        if stats is not None and not _mean_std(pipeline, ftype):
            raise ValueError(f"{key} is not MEAN_STD-normalised; ACE's delta positions need mean/std statistics")
        out[key] = stats
    return out


def make_monitor(
    name: str,
    policy: nn.Module,
    *,
    preprocessor=None,
    postprocessor=None,
    num_variants: int | None = None,
    baseline=None,
    **params: Any,
) -> Monitor:
    """Monitor ``name`` (``pfd``, ``sampling``, ``ace``, ``pca_kmeans``, ``rnd``, ``activation_noise``, ``stac``, ``learned``,
    ``ensemble``).

    ``params`` are the monitor's own ``__init__`` keywords; ``num_variants``
    is K for any monitor that has one (PFD's and activation noise's variants,
    Sampling's and ACE's samples).  ACE with ``positions="delta"`` (its default here) takes the
    action and state statistics from the policy's ``preprocessor`` and
    ``postprocessor`` when given, so that its settings say what it bins in;
    with ``integrate=True`` (hand positions, whose binning the normalisation
    changes) it is refused without them.  ``baseline`` (``"index"``,
    ``"index_pooled"``, ``"embedding"``, optionally ``":FORM"``, or
    `pfd_gym.baseline.InferenceBaseline` keywords) wraps the monitor in a
    `pfd_gym.monitors.BaselineRelative`, which must then be fitted on a
    reference set.

    Example (``policy`` as for :class:`~pfd_gym.PFD`):
        >>> make_monitor("sampling", policy, num_variants=3)
        Sampling(SmolVLAPolicy, mode='batched', num_samples=3, position_dims=(0, 1, 2), reduce='mean', seed=0)
        >>> make_monitor("pfd", policy, sigma=0.2).settings()["sigma"]
        0.2
    """
    if name not in MONITORS:
        raise ValueError(f"unknown monitor {name!r}; choose from {', '.join(MONITORS)}")
    if num_variants is not None:
        if name not in _K_PARAM:
            raise ValueError(f"monitor {name!r} has no K (num_variants); it scores one pass per inference")
        params[_K_PARAM[name]] = int(num_variants)
    if name == "ace" and params.setdefault("positions", "delta") != "absolute" and not callable(params["positions"]):
        if preprocessor is not None and postprocessor is not None:
            stats = normalizer_stats(preprocessor, postprocessor)
            params.setdefault("action_stats", stats["action"])
            params.setdefault("state_stats", stats["observation.state"])
        elif params.get("integrate") and ("action_stats" not in params or "state_stats" not in params):
            # Binning the commands is invariant to the normalisation; summing them from the hand's position is not.
            raise ValueError(
                "ACE with integrate=True needs the policy's preprocessor and postprocessor (their statistics undo "
                "the action and state normalisation): make_monitor('ace', policy, preprocessor=..., "
                "postprocessor=..., scale=..., integrate=True), or pass action_stats= and state_stats="
            )
    if name == "ensemble" and "members" not in params:
        raise ValueError(
            "the ensemble needs its members, other trainings of the policy: make_monitor('ensemble', policy, "
            "members=[...]) with loaded policies (the shipped ones: pfd_gym.policies.checkpoints.ensemble_members "
            "and load_reference_policy(ensemble_member_dir(name)))"
        )
    monitor = MONITORS[name](policy, **params)
    if baseline is not None:
        from ..baseline import parse_baseline
        from .relative import BaselineRelative

        monitor = BaselineRelative(monitor, **parse_baseline(baseline))
    return monitor
