"""Route a policy's chunk computation through a monitor, and give it back intact."""

from __future__ import annotations

import logging
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

from ..calibration import CalibrationRecord, settings_for
from ..monitors import AsyncMonitor, Monitor, PendingScore, make_monitor
from ..monitors.asynchronous import WorkerError

#: What a monitored run does when the monitor cannot score an inference (its forward raised, the
#: asynchronous worker failed, the observation holds NaN or inf): ``"stop"`` raises `MonitorFault` (the run
#: stops; the inference's action is never returned), ``"continue"`` returns the unmonitored policy's own
#: chunk, logs a warning and reports u_t = NaN for that inference (U_t NaN too, so no alarm; later U_t
#: leave it out, `pfd_gym.scoring.RunningWindow`).
ON_ERROR = ("stop", "continue")

logger = logging.getLogger("pfd_gym")


class MonitorFault(RuntimeError):
    """The monitor could not score an inference (``on_error="stop"``); the cause is chained. No action of the
    policy was changed: the chunk of this inference was never returned."""


@dataclass
class Inference:
    """One chunk the tap computed: its raw score (an array, or a `PendingScore` in the asynchronous mode)
    and what the wrapper stamped it with when it was made (e.g. the env step). ``fault``: why it has no
    score (``on_error="continue"``), else None."""

    score: Any
    stamp: Any = None
    fault: str | None = None
    batch_size: int = 1
    tolerate: bool = False

    def ready(self) -> bool:
        return not isinstance(self.score, PendingScore) or self.score.done()

    def value(self) -> np.ndarray:
        if self.fault is not None:
            return np.full(self.batch_size, np.nan, dtype=np.float32)
        if isinstance(self.score, PendingScore):
            try:
                u = self.score.result()
            except WorkerError as err:
                if not self.tolerate:
                    raise worker_fault(err) from err
                self.fault = f"worker: {err.__cause__!r}"
                logger.warning("pfd-gym: the monitor's worker failed on inference %d (%r); that inference is "
                               "unmonitored (u = NaN), the run goes on", self.score.index, err.__cause__)
                return self.value()
        else:
            u = self.score
        return u.detach().float().cpu().numpy()


def worker_fault(err: WorkerError) -> MonitorFault:
    """The one message of a failed asynchronous score, whether it is met when the score is taken or at the next
    inference (which `AsyncMonitor` refuses while a failure is pending)."""
    return MonitorFault(f"the monitor's worker failed on inference {err.index}: {err.__cause__!r} (on_error='stop'; "
                        f"on_error='continue' goes on unmonitored)")


def non_finite_inputs(batch: dict) -> list[str]:
    """The keys of ``batch`` whose float tensors hold NaN or inf (the monitor cannot score such an input)."""
    return [k for k, v in batch.items() if isinstance(v, torch.Tensor) and v.is_floating_point()
            and not bool(torch.isfinite(v).all())]


def _batch_size(batch: dict, chunk) -> int:
    return int(chunk.shape[0]) if hasattr(chunk, "shape") else 1


class PolicyTap:
    """Intercepts the policy's chunk method on the instance while attached.

    lerobot policies compute a chunk in ``predict_action_chunk`` (SmolVLA in
    ``_get_action_chunk``, which its ``select_action`` calls directly).  The
    tap replaces that method on the instance by one that asks the monitor,
    returns the monitor's executed chunk (the base policy's, unchanged) and
    keeps the raw score.  The user's own loop is left as it is.

    With a ``runner`` (`AsyncMonitor`) the chunk comes back before its score,
    which the worker computes meanwhile; ``stamp()``, when given, is called at
    each inference and its value kept beside the score.
    """

    def __init__(
        self,
        policy: nn.Module,
        monitor: Monitor,
        runner: AsyncMonitor | None = None,
        stamp: Callable[[], Any] | None = None,
        on_error: str = "stop",
    ):
        if on_error not in ON_ERROR:
            raise ValueError(f"on_error must be one of {', '.join(ON_ERROR)}, got {on_error!r}")
        self.policy = policy
        self.monitor = monitor
        self.runner = runner
        self.stamp = stamp
        self.on_error = on_error
        #: inferences the monitor could not score (``on_error="continue"``), since attach
        self.faults = 0
        if runner is not None:
            runner.raise_failures = on_error == "stop"  # "continue": a failed score is NaN, the worker goes on
        self.method = monitor.adapter.chunk_method
        self.pending: list[Inference] = []
        self._saved = None
        self._had_own = False
        self.attached = False

    def attach(self) -> None:
        current = getattr(self.policy, "_pfd_tap", None)
        if current is not None and current is not self:
            raise RuntimeError(
                f"{type(self.policy).__name__} is already monitored by another wrapper; close() that wrapper first"
            )
        if self.attached:
            return
        self._had_own = self.method in vars(self.policy)
        self._saved = vars(self.policy).get(self.method)

        def monitored_chunk(batch, noise=None, **kwargs):
            unsupported = {k: v for k, v in kwargs.items() if v is not None}
            if unsupported:
                raise NotImplementedError(
                    f"monitoring does not support {sorted(unsupported)} (e.g. real-time chunking); "
                    f"call the policy without them"
                )
            stamp = self.stamp() if self.stamp is not None else None
            tolerate = self.on_error == "continue"
            rng = torch.random.get_rng_state()  # the fallback draws the noise the unmonitored policy would
            try:
                bad = non_finite_inputs(batch)
                if bad:
                    raise ValueError(f"the observation holds NaN or inf in {', '.join(bad)}")
                if self.runner is not None:
                    chunk, pending = self.runner.predict_prepared(batch, noise)
                    self.pending.append(Inference(pending, stamp, tolerate=tolerate))
                else:
                    chunk, u = self.monitor.predict_prepared(batch, noise)
                    self.pending.append(Inference(u.detach(), stamp))
                return chunk
            except Exception as err:  # noqa: BLE001 -- the monitor's failure, never the robot's action
                if not tolerate and isinstance(err, WorkerError):
                    raise worker_fault(err) from err  # an earlier inference's score, refused before this one
                if not tolerate:
                    raise MonitorFault(f"{self.monitor.name} could not score this inference: {err} (on_error='stop'; "
                                       f"on_error='continue' goes on unmonitored)") from err
                torch.random.set_rng_state(rng)
                chunk = self._unmonitored(batch, noise)
                self.faults += 1
                self.pending.append(Inference(None, stamp, fault=repr(err), batch_size=_batch_size(batch, chunk)))
                logger.warning("pfd-gym: %s could not score an inference (%r); it is unmonitored (u = NaN) and the "
                               "policy's own chunk is executed", self.monitor.name, err)
                return chunk

        setattr(self.policy, self.method, monitored_chunk)
        self.policy._pfd_tap = self
        self.attached = True

    def _unmonitored(self, batch, noise):
        """The policy's own chunk method, as if no monitor were attached."""
        own = self._saved if self._had_own else getattr(type(self.policy), self.method).__get__(self.policy)
        with torch.no_grad():
            return own(batch, noise=noise) if noise is not None else own(batch)

    def detach(self) -> None:
        if not self.attached:
            return
        if self._had_own:
            setattr(self.policy, self.method, self._saved)
        else:
            delattr(self.policy, self.method)
        if getattr(self.policy, "_pfd_tap", None) is self:
            del self.policy._pfd_tap
        self.attached = False
        self.pending.clear()

    def take(self) -> list[np.ndarray]:
        """Raw scores of the inferences since the last call, oldest first (waiting for those not ready)."""
        return [u for u, _ in self.take_stamped(wait=True)]

    def take_stamped(self, wait: bool = False) -> list[tuple[np.ndarray, Any]]:
        """(raw score, stamp) of the inferences since the last call whose scores are ready, oldest first.

        Scores come in order: one not ready holds back the later ones.
        ``wait=True`` waits for all.  A worker's error is raised here.
        """
        n = len(self.pending) if wait else next((i for i, p in enumerate(self.pending) if not p.ready()), len(self.pending))
        taken, self.pending = self.pending[:n], self.pending[n:]
        return [(p.value(), p.stamp) for p in taken]

    @property
    def outstanding(self) -> int:
        """Inferences whose scores have not been taken yet."""
        return len(self.pending)

    def reset_monitor(self, **kwargs) -> None:
        """``monitor.reset(...)``, after the worker's outstanding scores in the asynchronous mode."""
        (self.runner or self.monitor).reset(**kwargs)

    def release(self) -> None:
        """Give the policy back and stop the worker, if any."""
        self.detach()
        if self.runner is not None:
            self.runner.close()


def build_runner(policy: nn.Module, monitor, asynchronous: bool) -> tuple[Monitor, AsyncMonitor | None]:
    """(the wrapper's monitor, its `AsyncMonitor` or None): ``asynchronous=True`` or an AsyncMonitor given."""
    if isinstance(monitor, AsyncMonitor):
        return build_monitor(policy, monitor.monitor), monitor
    monitor = build_monitor(policy, monitor)
    return monitor, (AsyncMonitor(monitor) if asynchronous else None)


def build_monitor(policy: nn.Module, monitor: Monitor | str | None) -> Monitor:
    """The wrapper's monitor: a monitor object, a name for `pfd_gym.monitors.make_monitor`, or None for PFD."""
    if monitor is None or isinstance(monitor, str):
        return make_monitor(monitor or "pfd", policy)
    if not isinstance(monitor, Monitor):
        raise TypeError(f"monitor must be a pfd_gym monitor (PFD, Sampling, ...), got {type(monitor).__name__}")
    if monitor.policy is not policy:
        raise ValueError("the monitor was built for another policy than the one given to the wrapper")
    return monitor


def resolve_threshold(threshold, monitor: Monitor, window: int, aggregate: str = "padded_mean") -> float:
    """A float, a CalibrationRecord or a path to one -> the threshold (inf when None, with a warning)."""
    if threshold is None:
        warnings.warn(
            f"no threshold given: {monitor.name} scores are reported but the alarm never fires; pass "
            f"threshold=<float | CalibrationRecord | path to a calibration JSON>",
            UserWarning,
            stacklevel=3,
        )
        return math.inf
    if isinstance(threshold, str | Path):
        threshold = CalibrationRecord.load(threshold)
    if isinstance(threshold, CalibrationRecord):
        threshold.check(settings_for(monitor, window, aggregate))
        return float(threshold.threshold)
    value = float(threshold)
    if math.isnan(value):
        raise ValueError("threshold is NaN")
    return value
