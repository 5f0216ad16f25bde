"""``lerobot-eval --eval.recording=true --monitor ...``: the score columns in lerobot-eval's own recordings.

lerobot 0.6.1's ``rollout()`` creates one ``LeRobotDataset`` per sub-env
(``recordings/<group>_<task>/[env_<i>/]``), adds a frame per step after
``env.step`` and saves a sub-env's episode at its ``terminated | truncated``;
it records only each sub-env's first episode of the batch.  Nothing of that is
copied: while the monitored ``rollout`` runs, the name ``LeRobotDataset`` in
its module stands for a factory whose ``create`` adds the columns of
`pfd_gym.data.columns` (`recorded_features`, as ``lerobot-rollout --monitor``
adds them) and wraps ``add_frame`` / ``save_episode`` of each dataset it makes.

- ``add_frame`` of sub-env i: the frame's action was executed by the
  ``env.step`` that just returned, so the monitor wrapper's ``info`` of that
  step holds the frame's scores (`recorded_frame`).  With several monitors the
  scores exist only once the episode's inputs are recorded: the columns get
  zeros here and the real values at ``save_episode``.
- ``save_episode``: the end reason (`end_reason`: the wrapper's
  ``terminate_on_alarm`` ended it, else lerobot's ``next.success`` on one of
  its frames, else ``timeout``) is written into every frame of lerobot's
  episode buffer (`set_end_reason`).

lerobot 0.6.1 calls ``LeRobotDataset.create`` anew for every batch of
``--eval.batch_size`` episodes and fails from the second batch of a task on
(``FileExistsError``; so does plain lerobot-eval).  Under ``--monitor`` a
later batch resumes the datasets this run created, so that
``--eval.n_episodes`` may exceed ``--eval.batch_size``.
"""

from __future__ import annotations

import logging
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pfd_gym.data import columns as C

logger = logging.getLogger(__name__)


class DatasetFactory:
    """Stands for ``LeRobotDataset`` while a lerobot function creates its dataset: ``create`` gets the
    extra features, added to the very dict the caller passes (lerobot goes on reading it)."""

    def __init__(self, real, extra: dict):
        self._real, self._extra = real, extra

    def create(self, repo_id, fps, features, *args, **kwargs):  # LeRobotDataset.create's leading parameters
        features.update(self._extra)
        return self._real.create(repo_id, fps, features, *args, **kwargs)

    def __getattr__(self, name):
        return getattr(self._real, name)


@dataclass
class _Episode:
    """What one sub-env's recorded episode has seen so far."""

    seed: int
    inference: list[int] = field(default_factory=list)
    success: bool = False
    alarm: bool = False
    first_alarm_frame: int | None = None


class _EvalDatasets(DatasetFactory):
    def __init__(self, recording: "EvalRecording"):
        super().__init__(recording.real, recording.features())
        self._recording = recording

    def create(self, repo_id, fps, features, root=None, **kwargs):
        made = self._recording.session.recorded_roots
        if root is not None and str(root) in made:
            # lerobot would create it again and fail: append this batch's episodes instead
            dataset = self._real.resume(repo_id=repo_id, root=root)
        else:
            dataset = super().create(repo_id, fps, features, root=root, **kwargs)
            made.add(str(dataset.root))
        self._recording.wrap(dataset)
        return dataset


class EvalRecording:
    """The columns of the datasets one monitored ``rollout()`` call (one batch) records."""

    def __init__(self, session, collector, monitors: dict[str, Any]):
        self.session, self.collector, self.monitors = session, collector, monitors
        self.names = list(monitors)
        self.online = session.online  # one monitor scored while the episodes run: its info has the scores
        self.threshold = session.threshold
        self.real = None
        self.datasets: list = []
        self.episodes: dict[int, _Episode] = {}
        #: per sub-env: {"root", "episode_index", "frames", "end_reason", "first_alarm_frame"} once saved
        self.saved: dict[int, dict] = {}
        #: per sub-env, with several monitors: {name: raw scores} computed for the columns at save_episode
        self.raw: dict[int, dict[str, list[float]]] = {}

    def features(self) -> dict[str, dict]:
        features: dict[str, dict] = {}
        for name in self.names:
            features.update(C.recorded_features(name))
        return features

    @contextmanager
    def installed(self, rollout_function):
        """``LeRobotDataset`` in the module of ``rollout_function`` is the factory while the block runs."""
        namespace = getattr(rollout_function, "__globals__", {})
        if "LeRobotDataset" not in namespace:
            raise RuntimeError(
                "--eval.recording=true with --monitor: this lerobot's rollout() does not create its datasets "
                "through LeRobotDataset as lerobot 0.6.1 does; the plugin cannot add its columns"
            )
        self.real = namespace["LeRobotDataset"]
        namespace["LeRobotDataset"] = _EvalDatasets(self)
        try:
            yield self
        finally:
            namespace["LeRobotDataset"] = self.real

    # ---- one dataset per sub-env, created in sub-env order
    def wrap(self, dataset) -> None:
        index = len(self.datasets)
        self.datasets.append(dataset)
        original_add, original_save = dataset.add_frame, dataset.save_episode

        def add_frame(frame, _original=original_add):
            _original(self._frame(index, frame))

        def save_episode(*args, _original=original_save, **kwargs):
            buffer = dataset.writer.episode_buffer if dataset.writer is not None else None
            size = buffer["size"] if buffer else 0
            reason = None
            if size:
                reason = self._finish(index, buffer)
            _original(*args, **kwargs)
            if size:
                episode = self.episodes.pop(index)
                self.saved[index] = {
                    "root": str(dataset.root),
                    "episode_index": int(dataset.num_episodes) - 1,
                    "frames": int(size),
                    "end_reason": reason,
                    "first_alarm_frame": episode.first_alarm_frame,
                }

        dataset.add_frame, dataset.save_episode = add_frame, save_episode

    def _frame(self, index: int, frame: dict) -> dict:
        info, p = self.collector.last_info, self.collector.prefix
        episode = self.episodes.get(index)
        if episode is None:
            # the monitor's episode number of this sub-env's first episode, which is its env seed
            episode = self.episodes[index] = _Episode(seed=int(self.collector.first_seeds[index]))
        values = {f"{p}{k}": np.asarray(info[f"{p}{k}"])[index] for k in ("raw_score", "score", "alarm", "inference")}
        extra: dict[str, Any] = {}
        for name in self.names:
            # with several monitors (an InputRecorder ran) the values are placeholders until save_episode
            mine = {f"{name}_{k[len(p):]}": (v if self.online else 0) for k, v in values.items()}
            extra.update(C.recorded_frame(mine, name, episode.seed))
        if self.online and bool(values[f"{p}alarm"]) and episode.first_alarm_frame is None:
            episode.first_alarm_frame = len(episode.inference)
        episode.inference.append(int(values[f"{p}inference"]))
        episode.success = episode.success or bool(np.asarray(frame.get(C.SUCCESS, False)).reshape(-1)[0])
        episode.alarm = episode.alarm or bool(np.asarray(info[f"{p}terminated"])[index])
        return {**frame, **extra}

    def _finish(self, index: int, buffer: dict) -> str:
        episode = self.episodes[index]
        if not self.online:
            self._fill_scores(index, episode, buffer)
        reason = C.end_reason(alarm=episode.alarm, success=episode.success)
        C.set_end_reason(buffer, reason)
        return reason

    def _fill_scores(self, index: int, episode: _Episode, buffer: dict) -> None:
        """Several monitors: score the episode's recorded inputs now (its last step recorded them) and put
        each frame's inference's values into the buffer, as the one-monitor path has them per step."""
        from pfd_gym.evaluation import windowed
        from pfd_gym.monitors import score_rollouts

        first = self.collector.first.get(index)
        if first is None or first["recording"] is None:
            raise RuntimeError(f"pfd-gym: sub-env {index}'s episode was saved before its inputs were recorded")
        recording = first["recording"]
        self.raw[index] = {}
        threshold = np.inf if self.threshold is None else float(self.threshold)
        for name, monitor in self.monitors.items():
            raw = [float(u) for u in score_rollouts(monitor, [recording])[0]]
            score = [float(x) for x in windowed([raw], self.session.cfg.window, self.session.cfg.aggregate)[0]]
            self.raw[index][name] = raw
            rows = []
            for t, k in enumerate(episode.inference):
                rows.append(C.monitor_frame({
                    f"{name}_raw_score": raw[k - 1] if k else 0.0,
                    f"{name}_score": score[k - 1] if k else 0.0,
                    f"{name}_alarm": bool(k and score[k - 1] > threshold),
                    f"{name}_inference": k,
                }, name))
                if rows[-1][C.alarm_column(name)][0] and episode.first_alarm_frame is None and len(self.names) == 1:
                    episode.first_alarm_frame = t
            for column in C.monitor_features(name):
                buffer[column] = [row[column] for row in rows]
