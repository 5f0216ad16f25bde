"""Runtime failure monitors behind one interface: ``reset``, ``predict``, ``fit``, ``settings``."""

from .ace import ACE, AbsolutePositions, DeltaPositions
from .activation_noise import ActivationNoise
from .asynchronous import AsyncMonitor, PendingScore, WorkerError
from .base import Monitor, NotFittedError, describe_policy, weights_fingerprint
from .embedding import RND, EmbeddingMonitor, PCAKMeans
from .ensemble import Ensemble
from .factory import MONITORS, make_monitor, normalizer_stats
from .learned import LearnedDetector
from .pfd import PFD
from .reference import (
    InputRecorder,
    RecordedInference,
    RecordedRollout,
    ReferenceSet,
    load_rollouts,
    save_rollouts,
    score_rollouts,
)
from .relative import BaselineRelative
from .sampling import Sampling
from .stac import STAC

__all__ = [
    "ACE",
    "MONITORS",
    "PFD",
    "RND",
    "STAC",
    "AbsolutePositions",
    "ActivationNoise",
    "AsyncMonitor",
    "BaselineRelative",
    "DeltaPositions",
    "EmbeddingMonitor",
    "Ensemble",
    "InputRecorder",
    "LearnedDetector",
    "Monitor",
    "NotFittedError",
    "PCAKMeans",
    "PendingScore",
    "RecordedInference",
    "RecordedRollout",
    "ReferenceSet",
    "Sampling",
    "WorkerError",
    "describe_policy",
    "load_rollouts",
    "make_monitor",
    "normalizer_stats",
    "save_rollouts",
    "score_rollouts",
    "weights_fingerprint",
]


def __getattr__(name: str):
    if name == "Recorder":  # the former name of InputRecorder, kept for one release
        import warnings

        warnings.warn("pfd_gym.monitors.Recorder is renamed InputRecorder; the old name is removed in 0.3.0",
                      DeprecationWarning, stacklevel=2)
        return InputRecorder
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
