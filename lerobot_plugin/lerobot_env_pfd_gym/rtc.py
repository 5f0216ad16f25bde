"""Monitoring under lerobot-rollout's real-time chunking engine (``--inference.type=rtc``, lerobot 0.6.1).

lerobot's ``RTCInferenceEngine`` computes chunks in a background thread
(``lerobot/rollout/inference/rtc.py``, ``_rtc_loop``) with
``policy.predict_action_chunk(batch, inference_delay=d, prev_chunk_left_over=p)``:
``p`` is the previous chunk's unexecuted actions (padded or cut to
``execution_horizon``), ``d`` the measured latency in control ticks.  SmolVLA,
pi0 and pi0.5 forward both, verbatim, from ``predict_action_chunk`` to
``model.sample_actions`` and on to ``euler_integrate``, where
``RTCProcessor.denoise_step`` steers every denoising step towards ``p``
(``lerobot/policies/rtc/modeling_rtc.py``).

pfd-gym's monitors compute their chunks with ``adapter.chunk(batch, noise)``,
which knows nothing of that guidance.  Here, while one RTC inference is
monitored, ``model.sample_actions`` is patched *in the calling thread only*
(`pfd_gym.perturb.threads.patched_in_thread`) to receive the engine's guidance:

- a call whose noise has as many rows as the engine's batch (variant 0's own
  pass) gets the engine's arguments verbatim, so the executed chunk is, bit for
  bit, what ``predict_action_chunk(batch, inference_delay=d,
  prev_chunk_left_over=p)`` returns with the same noise;
- a call carrying several variants (noise of ``c * B`` rows, variant-major)
  gets ``p`` repeated ``c`` times the same way, and the same ``d``: every
  perturbed variant runs the same guided sampling from the same z0.

`RTCTap` is `pfd_gym.wrapper.tap.PolicyTap` (attach, detach, the monitor's
call) with what a second thread needs: the engine's thread computes the chunks
and their scores, the control loop takes the scores; one inference or one
monitor reset runs at a time; a score made with an ended episode's factors is
not counted in the next episode.
"""

from __future__ import annotations

import inspect
import threading
from contextlib import ExitStack, contextmanager

import torch

from pfd_gym.perturb.threads import patched_in_thread
from pfd_gym.wrapper.tap import PolicyTap

#: the keyword arguments lerobot 0.6.1's RTC passes to ``predict_action_chunk`` (``ActionSelectKwargs``)
RTC_KWARGS = ("inference_delay", "prev_chunk_left_over", "execution_horizon")
#: policy types whose ``predict_action_chunk`` forwards them to ``model.sample_actions(..., noise=, **kwargs)``
RTC_POLICY_TYPES = ("smolvla", "pi0", "pi05")


def check_rtc_policy(policy) -> None:
    """Refuse a policy whose RTC guidance the monitor cannot pass to its variants."""
    name = getattr(policy, "name", type(policy).__name__)
    model = getattr(policy, "model", None)
    sample = getattr(type(model), "sample_actions", None) if model is not None else None
    params = inspect.signature(sample).parameters if sample is not None else {}
    takes_kwargs = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    if name not in RTC_POLICY_TYPES or "noise" not in params or not takes_kwargs:
        raise ValueError(
            f"--monitor with --inference.type=rtc supports the policy types {', '.join(RTC_POLICY_TYPES)} (their "
            f"predict_action_chunk hands the RTC guidance to model.sample_actions, where pfd-gym passes it to every "
            f"variant); {name} is not one of them: use --inference.type=sync"
        )


def for_rows(value, rows: int | None):
    """``prev_chunk_left_over`` for a call of ``rows`` rows: as given when that is the engine's batch, else
    repeated variant-major (row ``k * B + b`` is entry b), as the monitors repeat the noise."""
    if not isinstance(value, torch.Tensor) or rows is None:
        return value
    base = 1 if value.ndim == 2 else value.shape[0]
    if rows == base:
        return value
    if rows % base:
        raise ValueError(f"a pass of {rows} rows cannot carry copies of RTC guidance for {base} entries")
    batched = value if value.ndim == 3 else value.unsqueeze(0)
    return batched.repeat(rows // base, *([1] * (batched.ndim - 1)))


@contextmanager
def guided(policies, guidance: dict):
    """While the block runs, in this thread, ``model.sample_actions`` of the policy (or of each policy of a
    list: an ensemble's members too) gets the RTC guidance."""
    if not guidance:
        yield
        return
    if isinstance(policies, list | tuple):
        with ExitStack() as stack:
            for policy in policies:
                stack.enter_context(guided(policy, guidance))
            yield
        return
    policy = policies

    def make(original):
        def sample_actions(*args, **kwargs):
            clash = sorted(k for k in guidance if kwargs.get(k) is not None)
            if clash:
                raise RuntimeError(f"sample_actions was given {clash} twice (by the caller and by the RTC tap)")
            noise = kwargs.get("noise")
            rows = noise.shape[0] if isinstance(noise, torch.Tensor) else None
            return original(*args, **{**kwargs, **{k: for_rows(v, rows) for k, v in guidance.items()}})

        return sample_actions

    with patched_in_thread(policy.model, "sample_actions", make):
        yield


class RTCTap(PolicyTap):
    """`PolicyTap` for a policy that lerobot's RTC engine calls from its own thread.

    - The engine's ``predict_action_chunk(batch, inference_delay=, prev_chunk_left_over=)``
      reaches the tap's chunk method with those keywords; the monitor runs
      inside `guided` with them (in the asynchronous mode the worker's passes
      too), so every variant is the guided sampling RTC runs.
    - The other policies the monitor's passes run (an ensemble's members,
      ``monitor.scoring_modules()``) are guided too: while attached they run
      RTC with the policy's ``rtc_config`` (each its own processor), so every
      chunk scored is RTC's guided sampling; detaching puts their own back.
    - ``lock``: one inference, one ``reset_monitor`` or the release at a time
      (a reset redraws the factors the perturbed pass reads).
    - Scores are handed to the control loop through their own list;
      ``take_stamped`` is called there.  Each inference is stamped with the
      monitor episode it was computed in; one from an earlier episode (an
      inference in flight when the episode ended) is dropped and counted in
      ``stale``.
    """

    def __init__(self, policy, monitor, runner=None, on_error: str = "stop"):
        check_rtc_policy(policy)
        super().__init__(policy, monitor, runner, on_error=on_error)
        self.others = [m for m in self.monitor.scoring_modules() if m is not policy]
        for other in self.others:
            check_rtc_policy(other)
        self._guided = [policy, *self.others]  # whose sample_actions get the guidance
        self._others_rtc: list = []
        self.lock = threading.RLock()
        self._handoff = threading.Lock()
        self._ready: list = []
        self._guidance: dict = {}
        self.generation = 0
        self.stale = 0
        #: (inference_delay, rows of prev_chunk_left_over or None) of every monitored inference, in order
        self.calls: list[tuple] = []

    def attach(self) -> None:
        if self.attached:
            return
        super().attach()
        inner = vars(self.policy)[self.method]  # PolicyTap's monitored chunk method
        self._others_rtc = [(m, m.config.rtc_config, getattr(m, "rtc_processor", None)) for m in self.others]
        for other in self.others:
            other.config.rtc_config = self.policy.config.rtc_config
            other.init_rtc_processor()

        def rtc_chunk(batch, noise=None, **kwargs):
            guidance = {k: kwargs.pop(k) for k in RTC_KWARGS if k in kwargs}
            with self.lock:
                generation, start = self.generation, len(self.pending)
                self._guidance = guidance
                try:
                    with guided(self._guided, guidance):
                        chunk = inner(batch, noise, **kwargs)
                finally:
                    self._guidance = {}
                new = self.pending[start:]
                del self.pending[start:]
                prev = guidance.get("prev_chunk_left_over")
                self.calls.append((guidance.get("inference_delay"), None if prev is None else int(prev.shape[-2])))
            with self._handoff:
                self._ready.extend((generation, p) for p in new)
            return chunk

        setattr(self.policy, self.method, rtc_chunk)
        if self.runner is not None:
            self._guide_worker()

    def _guide_worker(self) -> None:
        """The asynchronous mode: the score callable the worker runs enters the same guidance."""
        monitor = self.monitor
        split = monitor.predict_split

        def predict_split(batch, noise=None):
            chunk, score = split(batch, noise)
            guidance = self._guidance  # this inference's (set under the lock by rtc_chunk)

            def guided_score():
                with guided(self._guided, guidance):
                    return score()

            return chunk, guided_score

        monitor.predict_split = predict_split

    def detach(self) -> None:
        with self.lock:
            vars(self.monitor).pop("predict_split", None)
            for other, config, processor in self._others_rtc:
                other.config.rtc_config = config
                other.rtc_processor = other.model.rtc_processor = processor
            self._others_rtc = []
            super().detach()
            with self._handoff:
                self._ready.clear()

    def take_stamped(self, wait: bool = False):
        with self._handoff:
            items = self._ready
            n = len(items) if wait else next((i for i, (_, p) in enumerate(items) if not p.ready()), len(items))
            taken, self._ready = items[:n], items[n:]
        current = [p for generation, p in taken if generation == self.generation]
        self.stale += len(taken) - len(current)
        return [(p.value(), p.stamp) for p in current]

    @property
    def outstanding(self) -> int:
        with self._handoff:
            return len(self._ready)

    def reset_monitor(self, **kwargs) -> None:
        with self.lock:  # waits for an inference in flight (its score belongs to the ending episode)
            self.generation += 1
            super().reset_monitor(**kwargs)

    def release(self) -> None:
        with self.lock:
            super().release()


def rtc_settings(inference_config) -> dict:
    """What a calibration record made under RTC depends on, beside the monitor's settings."""
    rtc = inference_config.rtc
    schedule = rtc.prefix_attention_schedule
    return {
        "type": "rtc",
        "execution_horizon": int(rtc.execution_horizon),
        "prefix_attention_schedule": getattr(schedule, "value", str(schedule)),
        "max_guidance_weight": float(rtc.max_guidance_weight),
    }
