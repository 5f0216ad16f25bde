"""Split conformal threshold (docs/method.md, item 8) and the calibration record."""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from .scoring import AGGREGATES, POSITION_DIMS, check_option

# Guards ceil() against (N+1)(1-alpha) landing a rounding error above an integer.
_EPS = 1e-9


def conformal_rank(n: int, alpha: float) -> int:
    """k = ceil((N+1)(1-alpha)), the rank of the threshold among N scores."""
    if not 0 < alpha < 1:
        raise ValueError(f"alpha must lie in (0, 1), got {alpha}")
    return math.ceil((n + 1) * (1 - alpha) - _EPS)


def min_calibration_rollouts(alpha: float) -> int:
    """The smallest N for which split conformal at level alpha has a threshold."""
    n = 1
    while conformal_rank(n, alpha) > n:
        n += 1
    return n


def conformal_threshold(rollout_scores, alpha: float = 0.05) -> float:
    """delta = the k-th smallest rollout score U_max, k = ceil((N+1)(1-alpha)).

    ``rollout_scores`` are the U_max of N successful in-distribution
    calibration rollouts.  Raises ``ValueError`` when k > N, naming the
    minimum N for this alpha (19 for alpha = 0.05).
    """
    scores = np.sort(np.asarray(rollout_scores, dtype=float).ravel())
    if np.isnan(scores).any():
        raise ValueError("calibration scores contain NaN")
    n = len(scores)
    k = conformal_rank(n, alpha)
    if k > n:
        raise ValueError(
            f"{n} calibration rollouts are too few for alpha={alpha}: split conformal needs "
            f"k = ceil((N+1)(1-alpha)) <= N, i.e. at least {min_calibration_rollouts(alpha)} "
            f"successful calibration rollouts. Record more rollouts or raise alpha."
        )
    return float(scores[k - 1])


def settings_for(monitor, window: int, aggregate: str = "padded_mean") -> dict[str, Any]:
    """What a threshold depends on: the monitor's settings, the window length T_w and its aggregation."""
    settings = monitor if isinstance(monitor, dict) else monitor.settings()
    return {**settings, "window": int(window), "aggregate": check_option("aggregate", aggregate, AGGREGATES)}


#: settings that records written before they existed lack: those records were made at these values
#: (the paper's), so a missing key reads as its value here rather than refusing every older record
ADDED_SETTINGS: dict[str, Any] = {"aggregate": "padded_mean", "reduce": "mean", "position_dims": list(POSITION_DIMS),
                                  "baseline": None}


#: settings checked only where the record has them: a record written before they existed cannot say
#: (``fitted_on``, the digest of a fitted monitor's reference or labelled set)
CHECKED_WHEN_RECORDED = ("fitted_on",)


class CalibrationRecordError(ValueError):
    """A calibration record on disk that is truncated or corrupted (the message says how to make a new one)."""


@dataclass
class CalibrationRecord:
    """A threshold together with what it was calibrated for; saved as JSON.

    ``monitor`` is the monitor's ``settings()`` (its name included, and the
    fingerprint of the policy's weights) and ``policy`` describes the policy
    (type, checkpoint).  ``check`` refuses a monitor whose calibration-relevant
    settings differ, and a policy with other weights.
    """

    threshold: float
    alpha: float
    num_rollouts: int
    monitor: dict[str, Any]
    policy: dict[str, Any] = field(default_factory=dict)
    scores: list[float] = field(default_factory=list)
    version: int = 1
    #: sha256 of the record's other fields (written by `save`): a record changed on disk is refused
    digest: str | None = None

    @classmethod
    def from_scores(cls, rollout_scores, alpha: float, monitor, policy: dict | None = None):
        """Calibrate ``monitor`` (an object with ``settings()`` or a settings dict)."""
        scores = [float(s) for s in np.asarray(rollout_scores, dtype=float).ravel()]
        settings = monitor if isinstance(monitor, dict) else monitor.settings()
        return cls(
            threshold=conformal_threshold(scores, alpha),
            alpha=alpha,
            num_rollouts=len(scores),
            monitor=dict(settings),
            policy=dict(policy or {}),
            scores=scores,
        )

    def _digest(self) -> str:
        body = {k: v for k, v in asdict(self).items() if k != "digest"}
        return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()

    def save(self, path: str | Path) -> Path:
        """Write the record as JSON, whole or not at all (a crash leaves the old file), with its digest."""
        from .files import write_atomic

        self.digest = self._digest()
        text = json.dumps(asdict(self), indent=2, sort_keys=True) + "\n"
        return write_atomic(Path(path), lambda tmp: Path(tmp).write_text(text))

    @classmethod
    def load(cls, path: str | Path, monitor=None) -> "CalibrationRecord":
        """Load a record; with ``monitor`` given, also :meth:`check` it.

        A record that is truncated or corrupted on disk (not JSON, fields of the wrong kind, contents that no
        longer match its digest, or a threshold that is not the conformal threshold of its own scores) raises
        `CalibrationRecordError`, which says so and how to make a new one.
        """
        remedy = ("make a new one with lerobot-eval --monitor.calibrate=<file> (or pfd-bench's calibration set), "
                  "or restore the file from a copy")
        try:
            data = json.loads(Path(path).read_text())
        except UnicodeDecodeError as err:
            raise CalibrationRecordError(f"calibration record {path} is corrupted (not text: {err}); {remedy}") from None
        except json.JSONDecodeError as err:
            raise CalibrationRecordError(f"calibration record {path} is truncated or corrupted (not valid JSON: "
                                         f"{err}); {remedy}") from None
        if not isinstance(data, dict):
            raise CalibrationRecordError(f"{path} is not a pfd-gym calibration record (a JSON {type(data).__name__})")
        missing = {"threshold", "alpha", "num_rollouts", "monitor"} - set(data)
        if missing:
            raise ValueError(f"{path} is not a pfd-gym calibration record (missing {sorted(missing)})")
        unknown = set(data) - {f.name for f in fields(cls)}
        if unknown:
            raise CalibrationRecordError(f"calibration record {path} has fields no version wrote ({sorted(unknown)}); "
                                         f"it is corrupted: {remedy}")
        record = cls(**data)
        if record.digest is not None and record.digest != record._digest():
            raise CalibrationRecordError(f"calibration record {path} is corrupted: its contents do not match its "
                                         f"digest (changed after it was written); {remedy}")
        try:
            threshold = float(record.threshold)
            consistent = math.isfinite(threshold) and (
                not record.scores or threshold == conformal_threshold(record.scores, record.alpha))
        except (TypeError, ValueError):
            consistent = False
        if not consistent:
            raise CalibrationRecordError(f"calibration record {path} is corrupted: its threshold {record.threshold!r} "
                                         f"is not the conformal threshold of its own scores at alpha "
                                         f"{record.alpha!r}; {remedy}")
        if monitor is not None:
            record.check(monitor)
        return record

    def check(self, monitor) -> None:
        """Raise ``ValueError`` if ``monitor`` differs in a setting that changes its scores."""
        current = monitor if isinstance(monitor, dict) else monitor.settings()
        exempt = set(current.get("calibration_exempt", ())) | set(self.monitor.get("calibration_exempt", ()))
        exempt.add("calibration_exempt")
        keys = (set(current) | set(self.monitor)) - exempt
        keys -= {k for k in CHECKED_WHEN_RECORDED if k not in self.monitor}
        recorded = {k: self.monitor.get(k, ADDED_SETTINGS.get(k)) for k in keys}
        now = {k: current.get(k, ADDED_SETTINGS.get(k)) for k in keys}
        diff = {k: (recorded[k], now[k]) for k in sorted(keys) if recorded[k] != now[k]}
        if "weights" in diff:
            calibrated, now = diff["weights"]
            raise ValueError(
                f"calibration record was made for a policy with other weights (fingerprint {calibrated}, this "
                f"policy {now}): a threshold belongs to one checkpoint. Recalibrate on successful in-distribution "
                f"rollouts of this policy"
            )
        if "fitted_on" in diff:
            calibrated, now = diff["fitted_on"]
            raise ValueError(
                f"calibration record was made with a {current.get('name')} fitted on other data (digest {calibrated}, "
                f"this monitor's {now}): its threshold belongs to the reference (or labelled) set it learned from. "
                f"Fit the monitor on that set (the same --monitor.reference / --monitor.labelled) or recalibrate"
            )
        if diff:
            lines = ", ".join(f"{k}: calibrated {a!r}, now {b!r}" for k, (a, b) in diff.items())
            raise ValueError(
                f"calibration record does not fit this monitor ({lines}); recalibrate with the current "
                f"settings or build the monitor with the recorded ones"
            )


def functional_band(fit_traces, quantile_traces, alpha: float = 0.05) -> dict[str, Any]:
    """A time-varying threshold by functional conformal prediction (as SAFE calibrates one).

    ``fit_traces`` and ``quantile_traces`` are the windowed U_t of two disjoint
    halves of the successful calibration rollouts.  The first half fixes the
    band's shape: ``center[t]`` and ``scale[t]``, the mean and standard
    deviation of U_t at inference t over the rollouts that reach it (past the
    last t that two of them reach, that t's; a scale below 1e-12 is 1e-12).
    The second half fixes its height: ``q``, the split-conformal threshold
    (:func:`conformal_threshold`) of each rollout's ``max_t (U_t - center[t]) / scale[t]``.
    The alarm at inference t is ``U_t > center[t] + q * scale[t]``, i.e.
    :func:`normalize_by_band`'s trace above ``q``; a new rollout from the
    calibration distribution crosses the band anywhere with probability at
    most alpha.  Returns ``{"center", "scale", "q"}``.

    Example: two-inference successes whose U_t are (1, 5) and (3, 7):
        >>> band = functional_band([[1.0, 5.0], [3.0, 7.0]], [[2.0, 6.0]] * 19, alpha=0.05)
        >>> band["center"], band["scale"], band["q"]
        ([2.0, 6.0], [1.0, 1.0], 0.0)
    """
    fit = [np.asarray(t, dtype=float).ravel() for t in fit_traces]
    lengths = sorted((len(t) for t in fit), reverse=True)
    if len(fit) < 2 or lengths[1] < 1:
        raise ValueError("a functional band needs at least two calibration rollouts with inferences to fit its shape")
    horizon = lengths[1]
    center, scale = [], []
    for t in range(horizon):
        values = np.array([u[t] for u in fit if len(u) > t])
        center.append(float(values.mean()))
        scale.append(float(max(values.std(), 1e-12)))
    band = {"center": center, "scale": scale, "q": 0.0}
    peaks = [float(np.max(normalize_by_band(u, band))) for u in quantile_traces if len(u)]
    band["q"] = conformal_threshold(peaks, alpha)
    return band


def normalize_by_band(trace, band: dict) -> np.ndarray:
    """``(U_t - center[t]) / scale[t]`` (past the band's end, its last t): above ``band["q"]`` is an alarm."""
    u = np.asarray(trace, dtype=float).ravel()
    index = np.minimum(np.arange(len(u)), len(band["center"]) - 1)
    return (u - np.asarray(band["center"])[index]) / np.asarray(band["scale"])[index]
