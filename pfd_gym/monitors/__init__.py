"""Runtime failure monitors behind one interface: ``reset``, ``predict``, ``fit``, ``settings``."""

from .ace import ACE, AbsolutePositions, DeltaPositions
from .base import Monitor, NotFittedError, describe_policy, weights_fingerprint
from .embedding import RND, EmbeddingMonitor, PCAKMeans
from .factory import MONITORS, make_monitor, normalizer_stats
from .pfd import PFD
from .reference import (
    RecordedInference,
    RecordedRollout,
    Recorder,
    ReferenceSet,
    load_rollouts,
    save_rollouts,
    score_rollouts,
)
from .sampling import Sampling

__all__ = [
    "ACE",
    "MONITORS",
    "PFD",
    "RND",
    "AbsolutePositions",
    "DeltaPositions",
    "EmbeddingMonitor",
    "Monitor",
    "NotFittedError",
    "PCAKMeans",
    "RecordedInference",
    "RecordedRollout",
    "Recorder",
    "ReferenceSet",
    "Sampling",
    "describe_policy",
    "load_rollouts",
    "make_monitor",
    "normalizer_stats",
    "save_rollouts",
    "score_rollouts",
    "weights_fingerprint",
]
