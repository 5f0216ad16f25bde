"""Hooks into lerobot-rollout (0.6.1): ``--monitor pfd`` on the policy's chunks while a strategy records.

Only when ``lerobot-rollout`` is given a ``--monitor`` option.  Nothing of
lerobot is copied; three names of ``lerobot.scripts.lerobot_rollout`` are
wrapped, each looked up by ``rollout()`` at call time:

- ``build_rollout_context``: refuses what cannot honour the alarm (before the
  robot connects), and adds the score columns (`pfd_gym.data.columns`) to the
  features the dataset is created with, in the same dict lerobot itself adds
  ``intervention`` to;
- ``create_strategy``: after the strategy's ``setup`` the monitor is attached
  to the policy's chunk method (`pfd_gym.wrapper.tap.PolicyTap`, as the
  Gymnasium wrappers do), the inference engine's ``get_action`` is wrapped on
  that instance (the alarm acts at the policy's tick, recorded or not), and the
  dataset's ``add_frame`` / ``save_episode`` / ``clear_episode_buffer`` are
  wrapped on that dataset instance (the columns); ``teardown``
  gives the policy back and writes ``pfd_rollout.json`` next to the dataset.

Per frame the columns hold the latest inference's raw score, the windowed
score, the alarm and the inference index.  With
``--monitor.terminate_on_alarm=true`` the alarm acts: in ``episodic`` it sets
the strategy's ``exit_early`` event (the right-arrow key), so the alarm's frame
is the episode's last and the episode is saved; in ``dagger`` it asks for
``pause_resume`` and then ``correction`` (the space and tab keys), so the
teleoperator drives from the next-but-one tick and its frames carry lerobot's
``intervention=True``.
"""

from __future__ import annotations

import json
import logging
import math
import sys
from pathlib import Path

import numpy as np

from pfd_gym.data import columns as C
from pfd_gym.data.durable import full_disk_error, write_json_atomic
from pfd_gym.scoring import RunningWindow, nanmax

from .eval_recording import DatasetFactory
from .options import MonitorConfig
from .session import MonitorSession, to_jsonable

logger = logging.getLogger(__name__)

PROG = "lerobot-rollout"
#: strategies whose episodes an alarm can end or hand over
HONOURING = ("episodic", "dagger")
#: lerobot 0.6.1's inference engines: sync (select_action on the control thread), rtc (`.rtc`)
ENGINES = ("sync", "rtc")
RECORD_NAME = "pfd_rollout.json"


def _refuse(message: str) -> None:
    sys.stderr.write(f"{PROG}: error: {message}\n")
    sys.exit(2)


def check_options(mcfg: MonitorConfig) -> None:
    """What lerobot-rollout cannot do with the --monitor options (lerobot-eval can)."""
    if len(mcfg.names) != 1:
        _refuse(f"--monitor under lerobot-rollout scores one monitor while the robot runs, got {mcfg.type}")
    if mcfg.records_inputs:
        what = "reference" if mcfg.record_reference else "labelled"
        _refuse(
            f"--monitor.{mcfg.records_inputs} needs the episodes' inputs after the episodes, which lerobot-rollout "
            f"does not keep; record the {what} set with lerobot-eval --monitor.{mcfg.records_inputs}=<dir> on the "
            "same checkpoint"
        )
    if mcfg.calibrate and mcfg.terminate_on_alarm:
        _refuse(
            "--monitor.calibrate calibrates on whole successful episodes; --monitor.terminate_on_alarm would end them "
            "at an alarm: leave it off while calibrating"
        )


def check_rollout_config(cfg) -> None:
    """Refuse, before any hardware is touched, a rollout the monitor cannot act in."""
    strategy = cfg.strategy.type
    if strategy not in HONOURING:
        _refuse(
            f"--monitor cannot honour the alarm with --strategy.type={strategy}: "
            + {
                "base": "it records no dataset and has no episodes to end",
                "sentry": "it records continuously and cuts episodes by time, with no one to hand over to",
                "highlight": "it keeps a ring buffer saved by a key press, with no episodes to end",
            }.get(strategy, "it is not one the plugin knows")
            + "; use --strategy.type=episodic (the alarm ends the episode) or --strategy.type=dagger "
            "(the alarm hands control to the teleoperator)"
        )
    inference = getattr(cfg.inference, "type", "sync")
    if inference not in ENGINES:
        _refuse(f"--monitor knows the inference engines {', '.join(ENGINES)}, not --inference.type={inference}")
    if cfg.use_torch_compile:
        _refuse("--monitor does not work with --use_torch_compile=true (the compiled chunk method bypasses the "
                "monitor); leave it off")
    if cfg.dataset is None:
        _refuse("--monitor needs a dataset to write its score columns to: give --dataset.repo_id=<user>/rollout_<name>")


class RolloutMonitor:
    """The monitor of one lerobot-rollout run: scores, the dataset's columns, the alarm's action."""

    def __init__(self, mcfg: MonitorConfig):
        self.cfg = mcfg
        self.name = mcfg.names[0]
        self.session = MonitorSession(mcfg)
        self.window = RunningWindow(mcfg.window, mcfg.aggregate)
        self.tap = None
        self.strategy = None
        self.strategy_type = ""
        self.dataset = None
        self.threshold = math.inf
        self.episodes: list[dict] = []
        self.dataset_root: Path | None = None
        self.engine = "sync"
        self._monitor = None

    # ---- features
    def extra_features(self) -> dict[str, dict]:
        return C.recorded_features(self.name)

    # ---- attaching
    def attach(self, ctx, strategy, strategy_type: str) -> None:
        from pfd_gym.monitors import AsyncMonitor
        from pfd_gym.wrapper.tap import PolicyTap

        policy = ctx.policy.policy
        inference = ctx.runtime.cfg.inference
        self.engine = getattr(inference, "type", "sync")
        if self.engine == "rtc":
            from .rtc import RTCTap, check_rtc_policy, rtc_settings

            check_rtc_policy(policy)  # before the monitor is built
            self.session.inference = rtc_settings(inference)  # a threshold is calibrated under one engine
        monitors = self.session.monitors(policy, ctx.policy.preprocessor, ctx.policy.postprocessor)
        monitor = self._monitor = monitors[self.name]
        if self.session.threshold is not None:
            self.threshold = float(self.session.threshold)
        robot = ctx.hardware.robot_wrapper.inner
        if self.cfg.calibrate and not hasattr(robot, "add_step_listener"):
            raise ValueError(
                f"--monitor.calibrate needs the episodes' success, which {type(robot).__name__} does not report "
                f"(pfd-gym's --robot.type=metaworld does); calibrate on a robot that reports success, or with "
                f"lerobot-eval --monitor.calibrate=<file> (no real-time chunking)"
            )
        runner = AsyncMonitor(monitor) if self.cfg.asynchronous else None
        # sync: the control thread calls select_action; rtc: the engine's thread calls predict_action_chunk
        # with its guidance, which RTCTap hands to every variant
        self.tap = (RTCTap if self.engine == "rtc" else PolicyTap)(policy, monitor, runner, on_error=self.cfg.on_error)
        self.tap.attach()
        self.strategy, self.strategy_type = strategy, strategy_type
        self.dataset = dataset = ctx.data.dataset
        self.dataset_root = Path(dataset.root)
        from pfd_gym.data.durable import DurableEpisodes

        self.durable = DurableEpisodes(dataset)  # each saved episode survives a crash (pfd_gym.data.durable)
        self._first_episode = int(dataset.num_episodes)  # > 0 under lerobot-rollout --resume=true
        self._earlier_runs, self._earlier_episodes = self._read_earlier_record()
        missing = [k for k in self.extra_features() if k not in dataset.features]
        if missing:
            raise ValueError(f"--monitor: the dataset lacks the score columns {missing} (a resumed dataset "
                             f"recorded without --monitor?); record into a new dataset")
        self._saw_success = False
        if hasattr(robot, "add_step_listener"):  # pfd-gym's Meta-World robot tells success
            robot.add_step_listener(self._on_step)
        original_add, original_save, original_clear = dataset.add_frame, dataset.save_episode, dataset.clear_episode_buffer

        def add_frame(frame, _original=original_add):
            _original(self._frame(frame))
            self._after_frame(frame)

        def save_episode(*args, _original=original_save, **kwargs):
            buffer = dataset.writer.episode_buffer if dataset.writer is not None else None
            size = buffer["size"] if buffer else 0
            if size:
                self._take(wait=True)
                C.set_end_reason(buffer, self._end_reason())
            reason = self._end_reason()
            try:
                _original(*args, **kwargs)
                if size:
                    self._display_end(reason)
                    self._episode_saved(size)  # the record first: recovery cuts it back to the durable episodes
                    self.durable.after_save()
            except Exception as err:
                full = full_disk_error(self.dataset_root, err, f"episode {self.episode}")
                if full is not None:
                    raise full from err
                raise

        def clear_episode_buffer(*args, _original=original_clear, **kwargs):
            _original(*args, **kwargs)
            self._start_episode()  # a re-recorded episode: the same monitor episode again

        engine = ctx.policy.inference
        original_get_action = engine.get_action

        def get_action(obs_frame, _original=original_get_action):
            action = _original(obs_frame)
            self._tick()  # every policy tick, recorded or not (dagger's corrections-only mode records none)
            return action

        engine.get_action = get_action
        self._records_policy_frames = strategy_type == "episodic" or bool(
            getattr(strategy.config, "record_autonomous", False))
        dataset.add_frame, dataset.save_episode = add_frame, save_episode
        dataset.clear_episode_buffer = clear_episode_buffer
        if strategy_type == "dagger":
            self._wrap_dagger_events(strategy._events)
        self._display_mode = ctx.runtime.cfg.display_mode if ctx.runtime.cfg.display_data else None
        if self._display_mode is not None:
            self._wrap_telemetry(strategy)
        self._start_episode()
        logger.info("pfd-gym: %s monitors every chunk (threshold %s, terminate_on_alarm %s)",
                    self.name, self.threshold, self.cfg.terminate_on_alarm)

    def release(self) -> None:
        if self.tap is not None:
            self._stale = getattr(self.tap, "stale", 0)
            self.tap.release()
            self.tap = None

    _stale = 0

    def write_calibration(self) -> None:
        """--monitor.calibrate: a record from the U_max of the episodes that ended in success (under this engine)."""
        if not self.cfg.calibrate or self._monitor is None:
            return
        from pfd_gym.calibration import CalibrationRecord
        from pfd_gym.monitors import describe_policy

        u_max = [e["max_score"] for e in self.episodes if e["end_reason"] == C.end_reason(alarm=False, success=True)
                 and e["max_score"] is not None]
        record = CalibrationRecord.from_scores(u_max, self.cfg.alpha, self.session.calibration_settings(self._monitor),
                                               policy=describe_policy(self._monitor.policy))
        record.save(self.cfg.calibrate)
        logger.info("pfd-gym: calibrated %s on %d successful episodes: threshold %.6g -> %s", self.name, len(u_max),
                    record.threshold, self.cfg.calibrate)

    # ---- episodes
    def _start_episode(self) -> None:
        self.episode = int(self.dataset.num_episodes)  # the monitor's episode number: the dataset's episode index
        if self.tap is not None:
            self.tap.take_stamped(wait=True)  # inferences of the previous episode not yet taken
            self.tap.reset_monitor(seed=self.episode)
        self.window.reset()
        self.frames: list[dict] = []
        self.alarm_frame: int | None = None
        self.alarm_inference: int | None = None
        self.handover_frame: int | None = None
        self.handed_over = False
        self._handover_inference = 0
        self._want_correction = False
        self.ended_by_alarm = False
        self._saw_success = False

    def _on_step(self, record: dict) -> None:
        self._saw_success = self._saw_success or bool(record.get("success"))

    def _end_reason(self) -> str:
        return C.end_reason(alarm=self.ended_by_alarm, handover=self.handed_over, success=self._saw_success)

    def _episode_saved(self, size: int) -> None:
        trace = list(self.window.trace)
        self.episodes.append({
            "episode_index": self.episode,
            "monitor_episode": self.episode,
            "frames": size,
            "end_reason": self._end_reason(),
            "raw_score_trace": list(self.window.raw),
            "score_trace": trace,
            "max_score": None if math.isnan(nanmax(trace)) else nanmax(trace),
            "unscored_inferences": sum(math.isnan(u) for u in self.window.raw),
            "first_alarm": self.alarm_inference,
            "alarm_frame": self.alarm_frame,
            "handover_frame": self.handover_frame,
            "frame_inference": [f["inference"] for f in self.frames],
            "frame_intervention": [f["intervention"] for f in self.frames],
        })
        self.write_record()
        self._start_episode()

    # ---- frames
    def _take(self, wait: bool) -> None:
        for u, _ in self.tap.take_stamped(wait=wait):
            if u.shape != (1,):
                raise ValueError(f"the policy ran on a batch of {u.shape[0]} observations; lerobot-rollout has one")
            self.window.push(float(u[0]))

    def _info(self) -> dict:
        p = f"{self.name}_"
        score = self.window.trace[-1] if self.window.trace else 0.0
        return {
            f"{p}raw_score": self.window.raw[-1] if self.window.raw else 0.0,
            f"{p}score": score,
            f"{p}alarm": bool(score > self.threshold),
            f"{p}inference": len(self.window.trace),
        }

    def _frame(self, frame: dict) -> dict:
        # synchronous: the frame's chunk was scored when it was computed; asynchronous: the scores in so far
        self._take(wait=not self.cfg.asynchronous)
        info = self._info()
        self._last = info
        # the episode's real end reason is written into every frame at save_episode
        return {**frame, **C.recorded_frame(info, self.name, self.episode)}

    def _after_frame(self, frame: dict) -> None:
        p = f"{self.name}_"
        intervention = bool(np.asarray(frame.get(C.INTERVENTION, [False])).reshape(-1)[0])
        self.frames.append({"inference": self._last[f"{p}inference"], "intervention": intervention})

    def _tick(self) -> None:
        """After the policy's action of this tick: take the scores in and let an alarm act."""
        self._take(wait=not self.cfg.asynchronous)
        p = f"{self.name}_"
        info = self._info()
        if not info[f"{p}alarm"]:
            return
        # the frame this tick's action is recorded in (None where the policy's frames are not recorded)
        index = len(self.frames) if self._records_policy_frames else None
        if self.alarm_inference is None:
            self.alarm_inference, self.alarm_frame = info[f"{p}inference"], index
        if not self.cfg.terminate_on_alarm:
            return
        if self.strategy_type == "episodic" and not self.ended_by_alarm:
            self.ended_by_alarm = True
            self.strategy._events["exit_early"] = True  # what the right-arrow key does: this frame is the last
            logger.info("pfd-gym: alarm at frame %s (score %.4g > %.4g): the episode ends here",
                        index, info[f"{p}score"], self.threshold)
        elif self.strategy_type == "dagger" and info[f"{p}inference"] > self._handover_inference:
            from lerobot.rollout.strategies.dagger import DAggerPhase

            events = self.strategy._events
            if events.phase == DAggerPhase.AUTONOMOUS:
                self._handover_inference = info[f"{p}inference"]
                self.handover_frame = index if self.handover_frame is None else self.handover_frame
                self.handed_over = True
                self._want_correction = True
                events.request_transition("pause_resume")  # the space key: autonomy paused
                logger.info("pfd-gym: alarm at frame %s (score %.4g > %.4g): handing over to the teleoperator",
                            index, info[f"{p}score"], self.threshold)

    # ---- lerobot's live view (--display_data=true): the monitor beside the observations and actions
    def display_values(self) -> dict[str, float]:
        """What the viewer shows of the monitor at this frame, as lerobot's observation scalars:
        ``<name>.score`` (U_t), ``<name>.threshold`` (when there is one), ``<name>.alarm`` (0 or 1) and
        ``<name>.end_reason`` (-1 while the episode runs, then the index of its end reason in
        `pfd_gym.data.columns.END_REASONS`: 0 success, 1 alarm, 2 timeout, 3 hand-over)."""
        info = getattr(self, "_last", None) or self._info()
        p = self.name
        values = {f"{p}.score": float(info[f"{p}_score"]), f"{p}.alarm": float(info[f"{p}_alarm"]),
                  f"{p}.end_reason": -1.0}
        if math.isfinite(self.threshold):
            values[f"{p}.threshold"] = float(self.threshold)
        return values

    def _wrap_telemetry(self, strategy) -> None:
        original = strategy._log_telemetry  # every strategy logs its frames through it

        def log_telemetry(obs_processed, action_dict, runtime_ctx, _original=original):
            if obs_processed is not None:
                # one call with the observation: lerobot lays the viewer out from its first call's keys
                obs_processed = {**obs_processed, **self.display_values()}
            _original(obs_processed, action_dict, runtime_ctx)

        strategy._log_telemetry = log_telemetry

    def _display_end(self, reason: str) -> None:
        if self._display_mode is None:
            return
        from lerobot.utils.visualization_utils import log_visualization_data

        log_visualization_data(self._display_mode, observation={f"{self.name}.end_reason":
                                                                float(C.END_REASONS.index(reason))})

    _display_mode = None

    def _wrap_dagger_events(self, events) -> None:
        from lerobot.rollout.strategies.dagger import DAggerPhase

        original = events.consume_transition

        def consume_transition(_original=original):
            transition = _original()
            if transition == (DAggerPhase.AUTONOMOUS, DAggerPhase.PAUSED) and self._want_correction:
                self._want_correction = False
                events.request_transition("correction")  # the tab key, taken at the next tick
            return transition

        events.consume_transition = consume_transition

    # ---- the plugin's own record
    def write_record(self) -> None:
        if self.dataset_root is None:
            return
        run = {
            "monitor": self.name,
            "settings": self.session.settings(),
            "threshold": None if math.isinf(self.threshold) else self.threshold,
            "window": self.cfg.window,
            "terminate_on_alarm": self.cfg.terminate_on_alarm,
            "asynchronous": self.cfg.asynchronous,
            "strategy": self.strategy_type,
            "inference": self.session.inference or {"type": self.engine},
            # rtc: inferences in flight when an episode ended, computed with its factors and not counted after it
            "stale_inferences": getattr(self.tap, "stale", 0) if self.tap is not None else self._stale,
        }
        record = {**run, "runs": self._earlier_runs + [run | {"first_episode": self._first_episode}],
                  "episodes": self._earlier_episodes + self.episodes}
        write_json_atomic(self.dataset_root / RECORD_NAME, to_jsonable(record))

    def _read_earlier_record(self) -> tuple[list[dict], list[dict]]:
        """(runs, episodes) of the record a resumed dataset already has, read once before this run rewrites it."""
        path = self.dataset_root / RECORD_NAME
        if not (self._first_episode and path.is_file()):
            return [], []
        old = json.loads(path.read_text())
        runs = old.get("runs") or [{k: v for k, v in old.items() if k != "episodes"} | {"first_episode": 0}]
        return runs, [e for e in old.get("episodes", []) if e["episode_index"] < self._first_episode]


def recover_for_resume(cfg) -> None:
    """--resume=true after a crash: the dataset of the finished episodes first (`pfd_gym.data.durable`)."""
    from pfd_gym.data.durable import CHECKPOINT, RecoveryError, recover_dataset

    root = Path(cfg.dataset.root).expanduser() if cfg.dataset.root else None
    if root is None or not (root / CHECKPOINT).is_file():
        return  # not recorded by the plugin (or nowhere to look): lerobot's resume as it is
    try:
        recovery = recover_dataset(root)
    except RecoveryError as e:
        _refuse(f"--resume=true cannot continue {root}: {e}")
    if recovery.episodes == 0:
        _refuse(f"--resume=true: {root} holds no finished episode to continue; remove it and record without --resume")
    if not recovery.already_complete:
        logger.warning("pfd-gym: %s", recovery.summary())


def _rollout_modules():
    import lerobot.scripts.lerobot_rollout as module

    mods = [module]
    main = sys.modules.get("__main__")
    if getattr(getattr(main, "__spec__", None), "name", "") == "lerobot.scripts.lerobot_rollout":
        mods.append(main)  # python -m lerobot.scripts.lerobot_rollout
    return mods


def install_rollout_hooks(mcfg: MonitorConfig) -> RolloutMonitor:
    from lerobot.rollout import context as context_module

    check_options(mcfg)
    monitor = RolloutMonitor(mcfg)
    for module in _rollout_modules():
        original_build = module.build_rollout_context
        original_create = module.create_strategy

        def build_rollout_context(cfg, *args, _original=original_build, **kwargs):
            check_rollout_config(cfg)
            if cfg.resume:
                recover_for_resume(cfg)
            task = getattr(getattr(cfg, "robot", None), "task", None)  # --robot.type=metaworld names its task
            monitor.session.evaluated_tasks = [task] if isinstance(task, str) else []
            real = context_module.LeRobotDataset
            context_module.LeRobotDataset = DatasetFactory(real, monitor.extra_features())
            try:
                return _original(cfg, *args, **kwargs)
            finally:
                context_module.LeRobotDataset = real

        def create_strategy(config, _original=original_create):
            strategy = _original(config)
            setup, teardown = strategy.setup, strategy.teardown

            def monitored_setup(ctx):
                setup(ctx)
                monitor.attach(ctx, strategy, config.type)

            def monitored_teardown(ctx):
                try:
                    teardown(ctx)
                finally:
                    monitor.release()
                    monitor.write_record()
                monitor.write_calibration()  # after lerobot has saved everything; raises if too few successes

            strategy.setup, strategy.teardown = monitored_setup, monitored_teardown
            return strategy

        module.build_rollout_context = build_rollout_context
        module.create_strategy = create_strategy
    return monitor
