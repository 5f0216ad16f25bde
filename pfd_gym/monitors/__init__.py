"""Runtime failure monitors behind one interface: ``reset``, ``predict``, ``fit``, ``settings``."""

from .ace import ACE, AbsolutePositions, DeltaPositions
from .base import Monitor, describe_policy
from .embedding import RND, EmbeddingMonitor, PCAKMeans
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

#: monitors by name, as the plugin and the benchmark select them
MONITORS = {m.name: m for m in (PFD, Sampling, ACE, PCAKMeans, RND)}

__all__ = [
    "ACE",
    "MONITORS",
    "PFD",
    "RND",
    "AbsolutePositions",
    "DeltaPositions",
    "EmbeddingMonitor",
    "Monitor",
    "PCAKMeans",
    "RecordedInference",
    "RecordedRollout",
    "Recorder",
    "ReferenceSet",
    "Sampling",
    "describe_policy",
    "load_rollouts",
    "save_rollouts",
    "score_rollouts",
]
