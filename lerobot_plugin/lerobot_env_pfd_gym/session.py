"""What one monitored ``lerobot-eval`` run does: build monitors, collect episodes, score them."""

from __future__ import annotations

import math
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from pfd_gym import files
from pfd_gym.calibration import CalibrationRecord, settings_for
from pfd_gym.monitors import InputRecorder, ReferenceSet, make_monitor, score_rollouts
from pfd_gym.monitors.reference import load_rollouts, save_rollouts
from pfd_gym.wrapper import PFDMonitorVectorWrapper

from .options import MonitorConfig

#: the file of a labelled set in its directory (--monitor.labelled / --monitor.record_labelled)
LABELLED_FILE = "labelled.pt"


@dataclass
class Episode:
    """One evaluated episode: where it ran, its outcome, its recording and raw scores per monitor."""

    task_group: str
    task_id: int
    episode_ix: int
    seed: int | None
    success: bool
    #: the env's name of the task (Meta-World's ``task``, e.g. ``drawer-open-v3``), else ``<group>/<id>``
    task: str = ""
    raw: dict[str, list[float]] = field(default_factory=dict)
    recording: Any = None
    #: where --eval.recording=true saved it: root, episode_index, frames, end_reason, first_alarm_frame
    dataset: dict | None = None


class EpisodeCollector(PFDMonitorVectorWrapper):
    """Keeps each sub-env's first episode (lerobot's rollout discards the rest), the last step's info
    and the monitor's episode number of each sub-env's first episode (for the recorded datasets)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.first: dict[int, dict] = {}
        self.last_info: dict = {}
        self.first_seeds: list[int] = []

    def reset(self, **kwargs):
        obs, info = super().reset(**kwargs)
        self.first_seeds = list(self.monitor.episodes or [])
        self.last_info = info
        return obs, info

    def step(self, actions):
        out = super().step(actions)
        self.last_info = out[4]
        return out

    def _episode_ended(self, index, summary):
        if index not in self.first:
            recording = self.monitor.finish(index) if isinstance(self.monitor, InputRecorder) else None
            self.first[index] = {"summary": summary, "recording": recording}

    def first_episodes(self) -> list[dict]:
        """One entry per sub-env; sub-envs cut off by lerobot's step limit give what they have."""
        out = []
        for i in range(self.num_envs):
            if i not in self.first:
                self._episode_ended(i, self._summary(i))
            out.append(self.first[i])
        return out


def check_can_end_episodes(env) -> None:
    """--monitor.terminate_on_alarm ends a sub-env's episode at its alarm, which needs a vector env that
    resets a finished sub-env within the same step or never (gymnasium's NEXT_STEP spends the next step on
    the reset, so lerobot's loop would see a step the policy never chose)."""
    from gymnasium.vector import AutoresetMode

    from pfd_gym.wrapper.vector import autoreset_mode

    if autoreset_mode(env) == AutoresetMode.NEXT_STEP:
        raise ValueError(
            "--monitor.terminate_on_alarm needs an env type whose vector env autoresets SAME_STEP or DISABLED; "
            f"this one ({type(env).__name__}) uses gymnasium's default NEXT_STEP (lerobot's own env types build "
            "theirs so). Run without --monitor.terminate_on_alarm (alarms and detection times are still "
            "reported), or use an env type that passes autoreset_mode=SAME_STEP, as --env.type=metaworld_shift does"
        )


class MonitorSession:
    def __init__(self, cfg: MonitorConfig):
        self.cfg = cfg
        self.episodes: list[Episode] = []
        self.task: tuple[str, int] = ("", 0)
        self._monitors: dict[str, Any] | None = None
        self.threshold: float | None = None
        self._policy = None
        #: the inference engine the chunks are computed under, where it is not lerobot's plain chunk call
        #: (lerobot-rollout --inference.type=rtc: `rtc.rtc_settings`); a threshold is calibrated under one
        self.inference: dict | None = None
        #: dataset roots --eval.recording=true created in this run (a later batch appends to them)
        self.recorded_roots: set[str] = set()
        #: the tasks this run evaluates, where its env or robot config names them: the learned detector
        #: never trains on them (a task met that it trained on is refused in `check_task`)
        self.evaluated_tasks: list[str] = []

    # ---- monitors
    def options(self, name: str) -> dict[str, Any]:
        """The ``make_monitor`` keywords of monitor ``name`` from the ``--monitor.*`` options."""
        c = self.cfg
        return {
            "pfd": {"sigma": c.sigma, "rank": c.rank, "num_variants": c.num_variants, "seed": c.seed},
            "sampling": {"num_variants": c.num_variants, "seed": c.seed},
            "stac": {"num_variants": c.num_variants, "seed": c.seed},
            "ace": {"num_variants": c.num_variants, "seed": c.seed,
                    **({"positions": "delta", "scale": c.ace_scale} if c.ace_scale else {"positions": "absolute"})},
            "pca_kmeans": {"n_components": c.n_components, "n_clusters": c.n_clusters, "seed": c.seed},
            "rnd": {"epochs": c.rnd_epochs, "seed": c.seed},
            "activation_noise": {"sigma": c.noise_sigma, "num_variants": c.num_variants, "seed": c.seed},
            "ensemble": {},
            "learned": {"seed": c.seed, "heldout_tasks": self.heldout_tasks()},
        }[name]

    def heldout_tasks(self) -> list[str]:
        """The tasks the learned detector must not train on: --monitor.heldout_tasks and the evaluated ones."""
        return sorted(set(self.cfg.heldout_list) | set(self.evaluated_tasks))

    def build(self, name: str, policy, preprocessor=None, postprocessor=None):
        params = self.options(name)
        if name == "ensemble":
            params["members"] = load_members(self.cfg.member_list, policy)
        return make_monitor(
            name, policy, preprocessor=preprocessor, postprocessor=postprocessor, baseline=self.cfg.baseline or None,
            **params
        )

    def monitors(self, policy, preprocessor=None, postprocessor=None) -> dict[str, Any]:
        if self._monitors is None:
            self._policy = policy
            self._monitors = {name: self.build(name, policy, preprocessor, postprocessor) for name in self.cfg.names}
            labelled = [m for m in self._monitors.values() if getattr(m, "needs_failure_labels", False)]
            if labelled:
                self.fit_labelled(labelled)
            needing = [m for m in self._monitors.values() if m.requires_reference and m not in labelled]
            if needing:
                if not self.cfg.reference:
                    raise ValueError(
                        f"--monitor {', '.join(m.name for m in needing)} needs a reference set: "
                        f"--monitor.reference=<dir> (make one with --monitor.record_reference=<dir> on "
                        f"successful in-distribution episodes)"
                    )
                reference = ReferenceSet.load(Path(self.cfg.reference) / "reference.pt")
                for m in needing:
                    m.fit(reference)
            if self.cfg.calibration:
                (only,) = self._monitors.values()
                record = CalibrationRecord.load(self.cfg.calibration)
                check_engine(record, self.inference, self.cfg.calibration)
                record.check(self.calibration_settings(only))
                self.threshold = float(record.threshold)
            elif self.cfg.threshold is not None:
                self.threshold = float(self.cfg.threshold)
        return self._monitors

    def fit_labelled(self, monitors) -> None:
        """Fit the learned detector on --monitor.labelled's episodes of the tasks not held out."""
        path = Path(self.cfg.labelled) / LABELLED_FILE
        if not path.is_file():
            raise FileNotFoundError(f"--monitor.labelled={self.cfg.labelled}: no {LABELLED_FILE} there; make one "
                                    f"with lerobot-eval --monitor.record_labelled=<dir> on other tasks")
        rollouts = load_rollouts(path)
        for m in monitors:
            try:
                m.fit(rollouts)
            except ValueError as err:
                tasks = sorted({str(r.meta.get("task")) for r in rollouts})
                raise ValueError(f"--monitor.labelled={self.cfg.labelled}: {err} (its tasks: {', '.join(tasks)}; "
                                 f"held out: {', '.join(m.heldout_tasks) or 'none'})") from None

    def check_task(self, task: str) -> None:
        """Refuse to score a task the learned detector trained on: SAFE's split is never crossed."""
        for m in (self._monitors or {}).values():
            if task in getattr(m, "train_tasks_", ()):
                raise ValueError(
                    f"--monitor learned trained on episodes of {task!r} (--monitor.labelled={self.cfg.labelled}), "
                    f"which this run evaluates; it scores tasks it did not train on: give "
                    f"--monitor.heldout_tasks={task} or a labelled set of other tasks"
                )

    @property
    def online(self) -> bool:
        """One monitor scores while the episode runs; several score the recorded inputs afterwards."""
        return len(self.cfg.names) == 1 and not self.cfg.records_inputs

    # ---- rollouts
    def run_rollout(self, original_rollout, env, policy, seeds=None, **kwargs):
        if self.cfg.terminate_on_alarm:
            check_can_end_episodes(env)
        monitors = self.monitors(policy, kwargs.get("preprocessor"), kwargs.get("postprocessor"))
        task = env_task_name(env) or f"{self.task[0]}/{self.task[1]}"
        self.check_task(task)
        monitor = next(iter(monitors.values())) if self.online else InputRecorder(policy)
        wrapped = EpisodeCollector(
            env,
            policy,
            monitor,
            threshold=self.threshold if self.threshold is not None else math.inf,
            terminate_on_alarm=self.cfg.terminate_on_alarm,
            window=self.cfg.window,
            aggregate=self.cfg.aggregate,
            asynchronous=self.cfg.asynchronous and self.online,
            on_error=self.cfg.on_error,
        )
        recording = None
        if kwargs.get("recording_dir") is not None and kwargs.get("env_features") is not None:
            from .eval_recording import EvalRecording

            recording = EvalRecording(self, wrapped, monitors)
        try:
            with recording.installed(original_rollout) if recording is not None else nullcontext():
                ret = original_rollout(env=wrapped, policy=policy, seeds=seeds, **kwargs)
            wrapped.flush()  # the scores still computing belong to episodes lerobot's step limit cut off
        finally:
            wrapped._finalizer()  # give the policy back and stop the worker; lerobot closes the env itself
        done = ret["done"].to(int)
        first_done = torch.argmax(done, dim=1)
        steps = torch.arange(done.shape[1])[None]
        success = ((ret["success"].bool()) & (steps <= first_done[:, None])).any(dim=1)
        start = len([e for e in self.episodes if (e.task_group, e.task_id) == self.task])
        for i, first in enumerate(wrapped.first_episodes()):
            episode = Episode(
                task_group=self.task[0],
                task_id=self.task[1],
                episode_ix=start + i,
                seed=None if seeds is None else int(seeds[i]),
                success=bool(success[i]),
                task=task,
            )
            if recording is not None:
                episode.dataset = recording.saved.get(i)
            if self.online:
                episode.raw[monitor.name] = list(first["summary"]["raw_score_trace"])
            else:
                inputs = first["recording"]
                inputs.success, inputs.seed = episode.success, episode.seed
                inputs.meta["task"] = task
                episode.recording = inputs
                scored = recording.raw.get(i) if recording is not None else None  # the dataset's columns
                for name, m in monitors.items():
                    episode.raw[name] = scored[name] if scored else [float(u) for u in score_rollouts(m, [inputs])[0]]
            self.episodes.append(episode)
        return ret

    def finish(self) -> None:
        """Give the monitors' policy back untouched (nothing is attached between rollouts)."""
        self._monitors = self._monitors or {}

    def calibration_settings(self, monitor) -> dict:
        """What a threshold of ``monitor`` depends on in this run: its settings, the window, the engine."""
        settings = settings_for(monitor, self.cfg.window, self.cfg.aggregate)
        if getattr(monitor, "train_tasks_", None) is not None:  # the learned detector: a threshold is of one fit
            settings["train_tasks"] = list(monitor.train_tasks_)
        return settings if self.inference is None else {**settings, "inference": dict(self.inference)}

    def settings(self) -> dict[str, dict]:
        return {name: self.calibration_settings(m) for name, m in (self._monitors or {}).items()}

    def reference_set(self) -> ReferenceSet:
        return ReferenceSet([e.recording for e in self.episodes if e.success and e.recording is not None])

    def save_labelled_set(self, directory: str | Path) -> Path:
        """Every recorded episode, success or failure, with its task: what the learned detector trains on."""
        return save_rollouts([e.recording for e in self.episodes if e.recording is not None],
                             Path(directory) / LABELLED_FILE)


def env_task_name(env) -> str | None:
    """The task's name as the env holds it (``task``: pfd-gym's and lerobot's Meta-World), else None."""
    try:
        names = env.get_attr("task")
    except AttributeError:
        return None
    return names[0] if names and isinstance(names[0], str) else None


def shipped_policy_name(policy) -> str | None:
    """The shipped reference policy that ``policy`` was loaded from (lerobot keeps ``config.pretrained_path``)."""
    from pfd_gym.policies.checkpoints import list_reference_policies, reference_policy_dir

    path = getattr(policy.config, "pretrained_path", None)
    if not path:
        return None
    path = Path(path).resolve()
    return next((n for n in list_reference_policies() if reference_policy_dir(n).resolve() == path), None)


def load_members(names: list[str], policy) -> list:
    """The ensemble's members (checkpoint directories or shipped names), on the policy's device, in eval mode.

    Without names: the members shipped for the reference policy ``policy`` was loaded from.
    """
    from pfd_gym.policies.checkpoints import (
        ensemble_member_dir,
        ensemble_members,
        list_reference_policies,
        load_reference_policy,
    )

    if not names:
        shipped = shipped_policy_name(policy)
        names = ensemble_members(shipped) if shipped else []
        if not names:
            have = [n for n in list_reference_policies() if ensemble_members(n)]
            raise ValueError(
                "--monitor ensemble needs its members, other trainings of the policy: give "
                "--monitor.members=<checkpoint dir>,<checkpoint dir> (or shipped names such as "
                f"{ensemble_members(have[0])[0] if have else 'smolvla_mw4/seed_1002'}); members are shipped for "
                f"--policy.path={' or '.join(have) or '(none)'}"
                + ("" if shipped is None else f", not for {shipped}")
            )
    device = next(policy.parameters()).device
    # Building a model draws its initial weights from the global generators, which the policy then draws its
    # noise from: load the members without touching them, or the monitored run would act otherwise.
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        return [load_reference_policy(ensemble_member_dir(n), device=str(device))[0] for n in names]


def check_engine(record: CalibrationRecord, inference: dict | None, path) -> None:
    """Refuse a threshold calibrated under another inference engine than this run's, saying what to do.

    Records made by lerobot-eval, pfd-bench or lerobot-rollout's sync engine carry no ``inference`` entry:
    their chunks are the policy's plain samples.  Under real-time chunking every chunk is a sample guided
    towards the previous chunk's leftover actions, another distribution of the variants' spread.
    """
    recorded = record.monitor.get("inference")
    now_rtc, was_rtc = (inference or {}).get("type") == "rtc", (recorded or {}).get("type") == "rtc"
    if now_rtc and not was_rtc:
        raise ValueError(
            f"--monitor.calibration={path} was calibrated on chunks computed without real-time chunking (lerobot-eval, "
            f"pfd-bench or lerobot-rollout --inference.type=sync); under --inference.type=rtc every chunk is guided "
            f"towards the previous chunk's leftover actions, so that threshold does not hold. Calibrate under RTC: "
            f"lerobot-rollout --inference.type=rtc (the same --inference.rtc.* options) --monitor.calibrate=<file> on "
            f"successful in-distribution episodes of a robot that reports success (--robot.type=metaworld), or run "
            f"this record with --inference.type=sync"
        )
    if was_rtc and not now_rtc:
        raise ValueError(
            f"--monitor.calibration={path} was calibrated under real-time chunking (lerobot-rollout "
            f"--inference.type=rtc: chunks guided towards the previous chunk's leftover actions), and this run computes "
            f"plain chunks; use it with lerobot-rollout --inference.type=rtc and the same --inference.rtc.* options, "
            f"or calibrate with lerobot-eval --monitor.calibrate=<file>"
        )


def as_float(x) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else float(x)


def to_jsonable(value):
    """Strict JSON values for the plugin's files: `pfd_gym.files.to_jsonable` with NaN as None.

    (Dict keys become ``str(key)`` there before ``json.dumps`` sees them: the
    same text for the string and integer keys the plugin writes.)
    """
    return files.to_jsonable(value, nan_to_none=True)
