"""The dataset columns a monitored recording carries, defined once.

Every writer of monitored LeRobotDatasets (``pfd-collect``,
``pfd-score-dataset``, and later ``lerobot-rollout --monitor`` and
``lerobot-eval --eval.recording=true --monitor``) declares its extra features
with `monitor_features` / `episode_features` and fills them with
`monitor_frame`, so that a reader finds the same names, dtypes and shapes
whoever wrote the dataset.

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
    "REWARD",
    "SUCCESS",
    "alarm_column",
    "check_extra_features",
    "episode_features",
    "episode_frame",
    "inference_column",
    "monitor_features",
    "monitor_frame",
    "raw_score_column",
    "score_column",
]
