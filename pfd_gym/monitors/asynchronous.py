"""Monitoring off the control loop's critical path: the score of an inference is computed while its chunk runs.

A monitored inference costs K forward passes, but the robot needs only one of
them, variant 0's (PFD) or sample 0's (Sampling), to act.  `AsyncMonitor`
computes that chunk in the caller, exactly as the unmonitored policy does,
returns it at once, and runs the other passes in a worker thread (on a side
CUDA stream when the policy is on a GPU) while the robot executes the chunk.

What two threads share, and why it is safe:

- the modules: the perturbation hooks and the shared-prefix patch act only in
  the thread that installed them (`pfd_gym.perturb.threads`), so the caller's
  unperturbed pass of inference t+1 is not perturbed by the worker's pass of
  inference t, even while both run;
- the factors and noise generators: written by ``reset``, which first waits
  for every outstanding score (they belong to the ending episode);
- the CPU: while the caller computes a chunk, the worker pauses at the next
  layer boundary (``yield_to_caller``: thread-gated forward pre-hooks on every
  layer of the policy's module lists), so the caller's pass has the cores to
  itself and the critical path stays the unmonitored one; optionally the
  worker also runs at a lower OS priority (``niceness``, Linux).
"""

from __future__ import annotations

import os
import queue
import sys
import threading
import time
import warnings
import weakref

import torch

from ..perturb.threads import in_thread
from .base import Monitor


def layer_modules(*models: torch.nn.Module) -> list[torch.nn.Module]:
    """Every entry of every ``nn.ModuleList`` of the models: the layers, where the worker may pause."""
    return [m for model in models for ml in model.modules() if isinstance(ml, torch.nn.ModuleList) for m in ml]


class _YieldPoints:
    """Forward pre-hooks, acting in the worker thread only, that wait while the caller computes a chunk."""

    def __init__(self, modules: list[torch.nn.Module], caller_idle: threading.Event):
        self.modules, self.caller_idle = modules, caller_idle

    def __enter__(self):
        idle = self.caller_idle

        def pause(module, args, output=None):
            idle.wait()

        gated = in_thread(pause)
        self.handles = [m.register_forward_pre_hook(lambda mod, args: gated(mod, args, None)) for m in self.modules]
        return self

    def __exit__(self, *exc):
        for h in self.handles:
            h.remove()


class WorkerError(RuntimeError):
    """The worker thread failed while scoring an inference (``index``, 1-based); the cause is chained."""

    index: int | None = None


class PendingScore:
    """u_t (B,) of one inference, computed by the worker; :meth:`result` waits for it."""

    def __init__(self, index: int):
        #: 1-based index of the inference among those the monitor was asked for
        self.index = index
        #: ``time.perf_counter()`` when the chunk was returned, and when the worker started and finished
        self.submitted = time.perf_counter()
        self.started: float | None = None
        self.finished: float | None = None
        self._done = threading.Event()
        self._value: torch.Tensor | None = None
        self._error: BaseException | None = None

    def done(self) -> bool:
        return self._done.is_set()

    def result(self, timeout: float | None = None) -> torch.Tensor:
        """The score; raises `WorkerError` if the worker failed on this inference, TimeoutError on timeout."""
        if not self._done.wait(timeout):
            raise TimeoutError(f"the score of inference {self.index} was not ready within {timeout} s")
        if self._error is not None:
            error = WorkerError(f"scoring inference {self.index} failed in the worker: {self._error!r}")
            error.index = self.index
            raise error from self._error
        return self._value

    def _set(self, value=None, error: BaseException | None = None) -> None:
        self._value, self._error = value, error
        self.finished = time.perf_counter()
        self._done.set()

    def __repr__(self) -> str:
        state = "failed" if self._error is not None else "ready" if self.done() else "pending"
        return f"PendingScore(inference {self.index}, {state})"


_STOP = object()


def _worker(jobs: queue.Queue, niceness: int | None, stream, yield_points: "_YieldPoints | None") -> None:
    """Run score jobs in order until told to stop.  Holds no reference to the AsyncMonitor (so it can be freed)."""
    if niceness and sys.platform.startswith("linux"):
        try:  # this thread only; the torch (OpenMP) threads it starts inherit it
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), niceness)
        except OSError as err:  # e.g. a sandbox that forbids it: run at normal priority
            warnings.warn(f"AsyncMonitor could not lower its worker's priority ({err}); it runs at normal priority")
    while True:
        job = jobs.get()
        if job is _STOP:
            return
        pending, score, event = job
        pending.started = time.perf_counter()
        try:
            # grad mode is per thread: a score never needs one, and the caller's inputs may be inference tensors
            # (lerobot-eval runs in torch.inference_mode), which a pass that records a graph refuses
            with torch.no_grad():
                value = _run(score, stream, event, yield_points)
            pending._set(value=value.detach())
        except BaseException as err:  # noqa: BLE001 -- handed to the caller
            pending._set(error=err)
        del job, score, event


def _run(score, stream, event, yield_points: "_YieldPoints | None") -> torch.Tensor:
    if stream is None:
        if yield_points is None:
            return score()
        with yield_points:
            return score()
    stream.wait_event(event)  # the chunk's pass (and the prefix it cached) is done on the caller's stream
    with torch.cuda.stream(stream):
        value = score()
        stream.synchronize()  # before the inputs' memory can be reused on another stream
    return value


class AsyncMonitor:
    """Runs a monitor's scoring in a worker thread, so that the executed chunk comes back at unmonitored latency.

    ``predict(batch, noise)`` returns ``(chunk, pending)``: the executed chunk,
    bit for bit the unmonitored policy's, and a `PendingScore` whose
    ``result()`` is u_t, equal to what the synchronous ``monitor.predict``
    returns on the same inputs.  The worker starts on the chunk's other passes
    as soon as the chunk is returned, so u_t is ready while the robot executes
    the chunk when that takes longer than those passes.

    Args:
        monitor: a monitor that can act before it scores (``defers_score``):
            `PFD` (``exact_base=True`` or ``mode="sequential"``), `Sampling`, `ACE`,
            `ActivationNoise`, `STAC`, `Ensemble` (whose worker runs the members' passes).
        max_pending: how many earlier inferences may still be scoring while a
            new chunk is computed; beyond that ``predict`` waits for the oldest
            first.  1 (default) lets the worker finish inference t while the
            caller computes chunk t+1 (both run; the worker at low priority);
            0 waits for every score before the next chunk (the worker never
            competes with the caller, but an unfinished score delays the chunk).
        yield_to_caller: on the CPU, the worker pauses at the next layer (of
            the modules its passes run: ``monitor.scoring_modules()``)
            while the caller computes a chunk, so the two never share the
            cores (on a GPU the side stream overlaps instead).
        niceness: the worker thread's nice value on Linux (``None``: the
            caller's).  19 is the lowest priority on the whole machine: on a
            loaded machine the worker then waits for every other process.

    Errors in the worker surface in the caller, as `WorkerError`: from
    ``pending.result()`` and from the next ``predict``, ``reset`` or
    ``wait``; the policy is left as it was (hooks and patches are removed by
    the pass that made them).  ``close()`` (or leaving a ``with`` block) stops
    the worker; scores not yet started are then cancelled.

    Example (``policy`` and ``batch`` as for :class:`~pfd_gym.PFD`):
        >>> import torch
        >>> from pfd_gym.monitors import PFD, AsyncMonitor
        >>> noise = torch.randn(1, policy.config.chunk_size, policy.config.max_action_dim)
        >>> with AsyncMonitor(PFD(policy, sigma=0.1, seed=0)) as monitor:
        ...     chunk, pending = monitor.predict(batch, noise=noise)  # returns before u_t is computed
        ...     u = pending.result()  # waits for the worker
        >>> torch.equal(chunk, policy.predict_action_chunk(batch, noise=noise))
        True
        >>> sync = PFD(policy, sigma=0.1, seed=0)
        >>> torch.equal(u, sync.predict(batch, noise=noise)[1])
        True
    """

    def __init__(
        self, monitor: Monitor, max_pending: int = 1, yield_to_caller: bool = True, niceness: int | None = None
    ):
        if not isinstance(monitor, Monitor):
            raise TypeError(f"AsyncMonitor runs a pfd_gym monitor (PFD, Sampling, ...), got {type(monitor).__name__}")
        if not monitor.defers_score:
            hint = (
                " (PFD with exact_base=False computes the executed chunk in the same pass as the perturbed "
                "variants; use exact_base=True, the default)"
                if hasattr(monitor, "exact_base")
                else ""
            )
            raise ValueError(
                f"{type(monitor).__name__} cannot return the executed chunk before scoring{hint}; "
                f"asynchronous monitoring needs one that acts before it scores (PFD, Sampling, ACE, "
                f"ActivationNoise, STAC or Ensemble)"
            )
        if max_pending < 0:
            raise ValueError(f"max_pending must be >= 0, got {max_pending}")
        self.monitor = monitor
        self.max_pending = int(max_pending)
        self.yield_to_caller = bool(yield_to_caller)
        self.niceness = niceness
        self._caller_idle = threading.Event()
        self._caller_idle.set()
        self._jobs: queue.Queue = queue.Queue()
        self._outstanding: list[PendingScore] = []
        self._failure: PendingScore | None = None
        self._count = 0
        self._thread: threading.Thread | None = None
        self._stream = None
        self._closed = False
        self._finalizer = None
        #: raise a failed score at the next call (the default); False: it stays in its PendingScore only
        #: (`PolicyTap`'s ``on_error="continue"`` turns it into an unmonitored inference)
        self.raise_failures = True

    # ---- the monitor's own face
    @property
    def name(self) -> str:
        return self.monitor.name

    @property
    def policy(self):
        return self.monitor.policy

    def settings(self):
        """The monitor's settings: the asynchronous mode computes the same scores, so it shares their calibration."""
        return self.monitor.settings()

    def reset(self, *args, **kwargs) -> None:
        """Wait for every outstanding score (they belong to the ending episode), then ``monitor.reset(...)``."""
        self.wait()
        self.monitor.reset(*args, **kwargs)

    # ---- inference
    @torch.no_grad()
    def predict(self, batch: dict, noise: torch.Tensor | None = None) -> tuple[torch.Tensor, PendingScore]:
        """(executed chunk (B, H, d), its `PendingScore`) for a pre-processed policy batch."""
        self._check_usable()
        self.monitor.policy.eval()
        return self.predict_prepared(self.monitor.adapter.prepare(batch), noise)

    @torch.no_grad()
    def predict_prepared(self, batch: dict, noise: torch.Tensor | None = None) -> tuple[torch.Tensor, PendingScore]:
        """As :meth:`predict`, for a batch the policy has already prepared (the wrapper's entry point)."""
        self._check_usable()
        self._throttle(self.max_pending)
        self._caller_idle.clear()  # the worker pauses at its next layer until the chunk is computed
        try:
            chunk, score = self.monitor.predict_split(batch, noise)
        finally:
            self._caller_idle.set()
        self._start_worker(chunk.device)
        event = None
        if self._stream is not None:
            event = torch.cuda.Event()
            event.record(torch.cuda.current_stream(chunk.device))
        self._count += 1
        pending = PendingScore(self._count)
        self._outstanding.append(pending)
        self._jobs.put((pending, score, event))
        return chunk, pending

    def wait(self, timeout: float | None = None) -> None:
        """Wait for every outstanding score.  Raises the worker's error, if any, and TimeoutError on timeout."""
        self._throttle(0, timeout)

    @property
    def outstanding(self) -> int:
        """How many scores are not ready yet."""
        self._prune()
        return len(self._outstanding)

    def _prune(self) -> None:
        """Forget the scores that are ready, keeping the first failure to raise in the caller."""
        keep = []
        for p in self._outstanding:
            if not p.done():
                keep.append(p)
            elif p._error is not None and self._failure is None:
                self._failure = p
        self._outstanding = keep

    def _throttle(self, allowed: int, timeout: float | None = None) -> None:
        while self.outstanding > allowed:
            oldest = self._outstanding[0]
            if not oldest._done.wait(timeout):
                raise TimeoutError(f"the score of inference {oldest.index} was not ready within {timeout} s")
        self._raise_failure()

    def _raise_failure(self) -> None:
        failed, self._failure = self._failure, None
        if failed is not None and self.raise_failures:
            failed.result()  # raises WorkerError from the worker's exception

    def _check_usable(self) -> None:
        if self._closed:
            raise RuntimeError("this AsyncMonitor is closed; build a new one (or use the synchronous monitor)")
        self._prune()
        self._raise_failure()

    def _start_worker(self, device: torch.device) -> None:
        if self._thread is not None:
            return
        yield_points = None
        if device.type == "cuda":
            self._stream = torch.cuda.Stream(device)
        elif self.yield_to_caller:
            yield_points = _YieldPoints(layer_modules(*self.monitor.scoring_modules()), self._caller_idle)
        self._thread = threading.Thread(
            target=_worker, args=(self._jobs, self.niceness, self._stream, yield_points), name="pfd-gym-monitor",
            daemon=True,
        )
        self._thread.start()
        self._finalizer = weakref.finalize(self, _stop, self._jobs, self._thread)

    # ---- lifetime
    @property
    def running(self) -> bool:
        """Whether the worker thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    def close(self) -> None:
        """Stop the worker: the score in progress finishes, those not started are cancelled."""
        self._closed = True
        if self._finalizer is not None:
            self._finalizer()
        self._thread = None

    def __enter__(self) -> "AsyncMonitor":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return (
            f"AsyncMonitor({self.monitor!r}, max_pending={self.max_pending}, "
            f"yield_to_caller={self.yield_to_caller}, niceness={self.niceness})"
        )


def _stop(jobs: queue.Queue, thread: threading.Thread) -> None:
    cancelled = []
    while True:
        try:
            job = jobs.get_nowait()
        except queue.Empty:
            break
        if job is not _STOP:
            cancelled.append(job[0])
    jobs.put(_STOP)
    if thread is not threading.current_thread():
        thread.join()
    for pending in cancelled:
        pending._set(error=RuntimeError("the AsyncMonitor was closed before this inference was scored"))
