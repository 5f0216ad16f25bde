"""One path from raw scores to metrics, shared by every monitor (docs/method.md, items 6-9)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .calibration import conformal_threshold
from .metrics import summarize
from .scoring import sliding_window


def windowed(raw_traces: Sequence, window: int = 5) -> list[np.ndarray]:
    """U_t traces from raw u_t traces."""
    return [sliding_window(np.asarray(u, dtype=float), window) for u in raw_traces]


def max_scores(traces: Sequence) -> np.ndarray:
    """U_max per rollout."""
    return np.array([float(np.max(t)) if len(t) else np.nan for t in traces])


def calibrate_and_evaluate(
    calibration_raw: Sequence,
    evaluation_raw: Sequence,
    failed: Sequence[bool],
    alpha: float = 0.05,
    window: int = 5,
) -> dict:
    """Threshold from successful calibration rollouts, then every metric on the evaluation rollouts."""
    threshold = conformal_threshold(max_scores(windowed(calibration_raw, window)), alpha)
    return summarize(windowed(evaluation_raw, window), failed, threshold)
