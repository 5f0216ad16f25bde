"""The dataset columns a monitored recording carries, defined once.

Every writer of monitored LeRobotDatasets (``pfd-collect``,
``pfd-score-dataset``, ``lerobot-rollout --monitor`` and
``lerobot-eval --eval.recording=true --monitor``) declares its extra features
with `monitor_features` / `episode_features` and fills them with
`monitor_frame`, so that a reader finds the same names, dtypes and shapes
whoever wrote the dataset.  The two lerobot paths, where lerobot's own loop
adds the frames, share `recorded_features`, `recorded_frame`, `end_reason`
and `set_end_reason`.

lerobot 0.6.1 rules these follow: an extra feature must not start with
``observation`` or ``action`` (policies would take it as an input), and
``add_frame`` wants every declared feature on every frame with its exact dtype
and shape.  Scalars are shape ``(1,)`` as lerobot's own ``next.reward``.

Per frame (frame t holds observation o_t and the action a_t executed on it),
for a monitor named ``name`` (``pfd`` by default):

- ``<name>.raw_score`` (float32): u of the inference a_t came from (the
  latest inference at that frame; 0 before the first);
- ``<name>.score`` (float32): U, the windowed score after that inference;
- ``<name>.alarm`` (bool): ``<name>.score > threshold`` (never with no threshold);
- ``<name>.inference`` (int64): the 1-based index of that inference (0: none yet).

These are the wrapper's ``info`` keys ``pfd_raw_score``, ``pfd_score``,
``pfd_alarm`` and ``pfd_inference`` of the step that executed a_t.  After a
hand-over no inference runs, so they keep their last values; ``intervention``
says which frames the expert (or a human) drove.

Per frame, as lerobot's own writers name them:

- ``intervention`` (bool): the frame's action came from the expert / human
  (the feature lerobot-rollout's ``dagger`` strategy writes);
- ``next.reward`` (float32), ``next.success`` (bool), ``next.done`` (bool):
  what ``lerobot-eval --eval.recording=true`` writes.

Per episode, repeated on each of its frames (lerobot 0.6.1 has no extra
per-episode metadata that its dataset tools carry over to an edited copy):

- ``pfd.episode_seed`` (int64): the env seed, which is also the monitor's
  episode number (``monitor.reset(seed=...)``) and seeds the generation noise,
  so that an offline replay draws the same perturbations and noise;
- ``pfd.end_reason`` (string): one of `END_REASONS`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

#: The monitor whose columns are meant when none is named.
DEFAULT_MONITOR = "pfd"

INTERVENTION = "intervention"
REWARD = "next.reward"
SUCCESS = "next.success"
DONE = "next.done"
EPISODE_SEED = "pfd.episode_seed"
END_REASON = "pfd.end_reason"

#: Why an episode ended: the env's success, the monitor's alarm (terminate_on_alarm),
#: the time limit, or a hand-over to the expert at the alarm (its frames are interventions).
END_REASONS = ("success", "alarm", "timeout", "hand-over")


def score_column(name: str = DEFAULT_MONITOR) -> str:
    return f"{name}.score"


def raw_score_column(name: str = DEFAULT_MONITOR) -> str:
    return f"{name}.raw_score"


def alarm_column(name: str = DEFAULT_MONITOR) -> str:
    return f"{name}.alarm"


def inference_column(name: str = DEFAULT_MONITOR) -> str:
    return f"{name}.inference"


def _scalar(dtype: str) -> dict[str, Any]:
    return {"dtype": dtype, "shape": (1,), "names": None}


def monitor_features(name: str = DEFAULT_MONITOR) -> dict[str, dict]:
    """The per-frame score features of monitor ``name`` (LeRobotDataset feature definitions)."""
    return {
        raw_score_column(name): _scalar("float32"),
        score_column(name): _scalar("float32"),
        alarm_column(name): _scalar("bool"),
        inference_column(name): _scalar("int64"),
    }


def episode_features() -> dict[str, dict]:
    """Intervention, lerobot-eval's ``next.*`` columns, and the per-episode seed and end reason."""
    return {
        INTERVENTION: _scalar("bool"),
        REWARD: _scalar("float32"),
        SUCCESS: _scalar("bool"),
        DONE: _scalar("bool"),
        EPISODE_SEED: _scalar("int64"),
        END_REASON: {"dtype": "string", "shape": (1,), "names": None},
    }


def monitor_frame(info: dict, name: str = DEFAULT_MONITOR) -> dict[str, np.ndarray]:
    """The score columns of one frame from the wrapper's ``info`` of the step that executed its action."""
    p = f"{name}_"
    return {
        raw_score_column(name): np.array([info[f"{p}raw_score"]], dtype=np.float32),
        score_column(name): np.array([info[f"{p}score"]], dtype=np.float32),
        alarm_column(name): np.array([bool(info[f"{p}alarm"])], dtype=bool),
        inference_column(name): np.array([int(info[f"{p}inference"])], dtype=np.int64),
    }


def episode_frame(
    *, intervention: bool, reward: float, success: bool, done: bool, seed: int, end_reason: str
) -> dict[str, Any]:
    """The `episode_features` columns of one frame."""
    if end_reason not in END_REASONS:
        raise ValueError(f"end reason must be one of {END_REASONS}, got {end_reason!r}")
    return {
        INTERVENTION: np.array([bool(intervention)], dtype=bool),
        REWARD: np.array([reward], dtype=np.float32),
        SUCCESS: np.array([bool(success)], dtype=bool),
        DONE: np.array([bool(done)], dtype=bool),
        EPISODE_SEED: np.array([int(seed)], dtype=np.int64),
        END_REASON: end_reason,
    }


def recorded_features(name: str = DEFAULT_MONITOR) -> dict[str, dict]:
    """The features a monitor adds to a dataset whose frames lerobot's own loop builds
    (``lerobot-rollout --monitor``, ``lerobot-eval --eval.recording=true --monitor``): the score
    columns and the episode's seed and end reason.  lerobot writes ``intervention`` (dagger) and
    ``next.*`` (lerobot-eval) itself."""
    ep = episode_features()
    features = {**monitor_features(name), EPISODE_SEED: ep[EPISODE_SEED], END_REASON: ep[END_REASON]}
    check_extra_features(features)
    return features


#: What `recorded_frame` puts in the end-reason column: lerobot's loop adds a frame before it knows
#: how the episode ends, so the writer replaces it in the episode buffer with `set_end_reason`.
PENDING_END_REASON = "timeout"


def recorded_frame(info: dict, name: str, seed: int) -> dict[str, Any]:
    """The `recorded_features` columns of one frame (the end reason still `PENDING_END_REASON`)."""
    return {
        **monitor_frame(info, name),
        EPISODE_SEED: np.array([int(seed)], dtype=np.int64),
        END_REASON: PENDING_END_REASON,
    }


def end_reason(*, alarm: bool, success: bool, handover: bool = False) -> str:
    """Why an episode ended: the alarm ended it, else control was handed over at the alarm, else the
    env reported a success in it, else it ran out (time limit, or the env ended it without success)."""
    if alarm:
        return "alarm"
    if handover:
        return "hand-over"
    return "success" if success else "timeout"


def set_end_reason(episode_buffer: dict, reason: str) -> None:
    """Write ``reason`` into every frame of lerobot's episode buffer (``dataset.writer.episode_buffer``),
    just before ``save_episode`` stacks it."""
    if reason not in END_REASONS:
        raise ValueError(f"end reason must be one of {END_REASONS}, got {reason!r}")
    episode_buffer[END_REASON] = [reason] * episode_buffer["size"]


def check_extra_features(features: dict[str, dict]) -> None:
    """Refuse extra feature names lerobot would feed to policies (``observation*`` / ``action*``)."""
    bad = [k for k in features if k.startswith(("observation", "action"))]
    if bad:
        raise ValueError(f"extra dataset features must not start with 'observation' or 'action': {bad}")


__all__ = [
    "DEFAULT_MONITOR",
    "DONE",
    "END_REASON",
    "END_REASONS",
    "EPISODE_SEED",
    "INTERVENTION",
    "PENDING_END_REASON",
    "REWARD",
    "SUCCESS",
    "alarm_column",
    "check_extra_features",
    "end_reason",
    "episode_features",
    "episode_frame",
    "inference_column",
    "monitor_features",
    "monitor_frame",
    "raw_score_column",
    "recorded_features",
    "recorded_frame",
    "score_column",
    "set_end_reason",
]
