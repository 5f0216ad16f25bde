"""A simulated lerobot ``Robot``: one pfd-gym Meta-World shift env, for ``lerobot-rollout`` without hardware.

    lerobot-rollout --robot.type=metaworld --robot.task=drawer-open-v3 --robot.shift=pos ...

Features (what lerobot-rollout keeps: cameras, and scalar keys ending in ``.pos``/``.vel``):

- observation: ``hand_x.pos``, ``hand_y.pos``, ``hand_z.pos``, ``gripper.pos`` (the env's
  ``agent_pos``; lerobot stacks them into ``observation.state``, 4 numbers) and one camera
  ``<camera_name>`` of shape (image_size, image_size, 3) uint8 (the env's ``pixels``; lerobot
  records it as ``observation.images.<camera_name>``). pfd-gym's checkpoints read
  ``observation.image``: the plugin adds that ``--rename_map`` when none is given
  (`checkpoints.fix_robot_camera_args`).
- action: ``x.vel``, ``y.vel``, ``z.vel``, ``gripper.vel``: Meta-World's 4 numbers in [-1, 1]
  (hand motion and gripper effort); they are velocity-like commands, not poses, hence ``.vel``.

Episodes. A real robot has no reset; this one has:

- ``connect()`` resets the env with ``seed``; env episode ``k`` (0-based, counted from
  connect) uses ``seed + k``.
- every ``send_action`` with the 4 action keys is one env step. When the env episode ends
  (``terminated`` at success with ``terminate_on_success``, or ``truncated`` after
  ``episode_length`` steps) the robot stops stepping (later actions are ignored) and the
  env is reset with the next seed at the next ``get_observation()``.
- a command made of the observation's ``.pos`` keys only is what lerobot sends to move a
  robot back to its start pose (between episodic episodes, and at shutdown): the robot
  does not step on it, and it ends the env episode if that has taken a step (so the next
  recorded episode starts from a fresh env episode).
- ``end_recording_episode=True`` (default): when the env episode ends during
  ``--strategy.type=episodic`` the robot ends the recorded episode too (it sets the
  strategy's ``exit_early`` event, as the right-arrow key does), so a recorded episode is
  exactly one env episode, saved at its last step. Other strategies rotate episodes by
  time; there the robot just resets its env and goes on.

For monitors and tests (the state lerobot does not see): ``episode_index``, ``episode_seed``,
``step_index``, ``last_info`` (``is_success`` of the last step ...), ``episode_success``,
``episode_done``, ``privileged_state()`` (what `pfd_gym.envs.make_expert` reads),
``finished_episodes`` (one summary per ended env episode), ``add_step_listener(fn)``
(``fn(record)`` after every step) and, with ``log_path``, a JSON-lines log with one line per
step and one per ended episode. `get_robot(id)` finds a connected robot (the
``metaworld_expert`` teleoperator uses it).
"""

from __future__ import annotations

import json
import logging
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
from lerobot.robots.config import RobotConfig
from lerobot.robots.robot import Robot

logger = logging.getLogger(__name__)

ROBOT_TYPE = "metaworld"
STATE_KEYS = ("hand_x.pos", "hand_y.pos", "hand_z.pos", "gripper.pos")
ACTION_KEYS = ("x.vel", "y.vel", "z.vel", "gripper.vel")
DEFAULT_ID = "metaworld"

_REGISTRY: dict[str, "MetaWorldRobot"] = {}
_REGISTRY_LOCK = threading.Lock()


def get_robot(robot_id: str | None = None) -> "MetaWorldRobot":
    """The connected Meta-World robot with ``robot_id`` (None: the only one connected)."""
    with _REGISTRY_LOCK:
        if robot_id is not None:
            if robot_id not in _REGISTRY:
                raise RuntimeError(
                    f"no connected metaworld robot with id {robot_id!r} (connected: {sorted(_REGISTRY) or 'none'})"
                )
            return _REGISTRY[robot_id]
        if len(_REGISTRY) != 1:
            raise RuntimeError(
                f"{len(_REGISTRY)} metaworld robots are connected ({sorted(_REGISTRY)}): name one with robot_id"
            )
        return next(iter(_REGISTRY.values()))


@RobotConfig.register_subclass(ROBOT_TYPE)
@dataclass(kw_only=True)
class MetaWorldRobotConfig(RobotConfig):
    """``--robot.type=metaworld``: one pfd-gym Meta-World task under a shift."""

    task: str = "drawer-open-v3"
    shift: str = "none"
    strength: float | None = None
    image_size: int = 64
    camera: str = "oblique"
    camera_name: str = "image"
    episode_length: int = 200
    seed: int = 0
    terminate_on_success: bool = True
    end_recording_episode: bool = True
    log_path: Path | None = None

    def __post_init__(self):
        super().__post_init__()
        from pfd_gym.envs.render import CAMERAS
        from pfd_gym.envs.shifts import SHIFTS
        from pfd_gym.envs.tasks import TASKS

        if self.task not in TASKS:
            raise ValueError(f"unknown task {self.task!r}; valid: {', '.join(sorted(TASKS))}")
        if self.shift not in SHIFTS:
            raise ValueError(f"unknown shift {self.shift!r}; valid: {', '.join(SHIFTS)}")
        if self.camera not in CAMERAS:
            raise ValueError(f"unknown camera {self.camera!r}; valid: {', '.join(CAMERAS)}")
        if self.episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {self.episode_length}")
        if self.camera_name.endswith((".pos", ".vel")) or "." in self.camera_name:
            raise ValueError(f"camera_name must be a plain name like 'image', got {self.camera_name!r}")


class MetaWorldRobot(Robot):
    """pfd-gym's `MetaWorldShiftEnv` behind lerobot's `Robot` interface (see the module doc)."""

    config_class = MetaWorldRobotConfig
    name = ROBOT_TYPE

    def __init__(self, config: MetaWorldRobotConfig):
        super().__init__(config)
        self.config = config
        self.env = None
        self.cameras: dict = {}  # no lerobot camera objects: the image comes from the env
        self._lock = threading.RLock()
        self._log = None
        self._listeners: list[Callable[[dict], None]] = []
        self._recording_events: dict | None = None
        self._exit_requested = False
        self._restore_listener_patch: Callable[[], None] | None = None
        self.episode_index = -1
        self.episode_seed: int | None = None
        self.step_index = 0
        self.episode_done = False
        self.episode_success = False
        self.last_info: dict[str, Any] = {}
        self.finished_episodes: list[dict] = []
        self._obs: dict | None = None

    # ------------------------------------------------------------------ features

    @property
    def observation_features(self) -> dict:
        size = self.config.image_size
        return {**{k: float for k in STATE_KEYS}, self.config.camera_name: (size, size, 3)}

    @property
    def action_features(self) -> dict:
        return {k: float for k in ACTION_KEYS}

    # ------------------------------------------------------------------ lifecycle

    @property
    def is_connected(self) -> bool:
        return self.env is not None

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    @property
    def registry_id(self) -> str:
        return self.id if self.id is not None else DEFAULT_ID

    def connect(self, calibrate: bool = True) -> None:
        if self.is_connected:
            raise RuntimeError(f"{self} is already connected")
        from pfd_gym.envs import MetaWorldShiftEnv

        cfg = self.config
        with _REGISTRY_LOCK:
            if self.registry_id in _REGISTRY:
                raise RuntimeError(f"a metaworld robot with id {self.registry_id!r} is already connected")
            _REGISTRY[self.registry_id] = self
        self.env = MetaWorldShiftEnv(
            task=cfg.task,
            shift=cfg.shift,
            strength=cfg.strength,
            image_size=cfg.image_size,
            camera=cfg.camera,
            max_episode_steps=cfg.episode_length,
            terminate_on_success=cfg.terminate_on_success,
        )
        if cfg.log_path is not None:
            Path(cfg.log_path).parent.mkdir(parents=True, exist_ok=True)
            self._log = open(cfg.log_path, "a", encoding="utf-8")
        if cfg.end_recording_episode:
            self._restore_listener_patch = _share_recording_events(self)
        self._reset_env()
        logger.info("%s connected: %s, shift %s, seed %d", self, cfg.task, cfg.shift, cfg.seed)

    def disconnect(self) -> None:
        if not self.is_connected:
            return
        with self._lock:
            if self.step_index > 0 and not self.episode_done:
                self._end_episode(reason="disconnect")
            self.env.close()
            self.env = None
            if self._log is not None:
                self._log.close()
                self._log = None
        if self._restore_listener_patch is not None:
            self._restore_listener_patch()
            self._restore_listener_patch = None
        with _REGISTRY_LOCK:
            if _REGISTRY.get(self.registry_id) is self:
                del _REGISTRY[self.registry_id]

    # ------------------------------------------------------------------ I/O

    def get_observation(self) -> dict[str, Any]:
        self._check_connected()
        with self._lock:
            if self.episode_done:
                self._reset_env()
            obs = self._obs
            out: dict[str, Any] = {k: float(v) for k, v in zip(STATE_KEYS, obs["agent_pos"])}
            out[self.config.camera_name] = obs["pixels"]
            return out

    def send_action(self, action: dict[str, Any]) -> dict[str, Any]:
        self._check_connected()
        keys = set(action)
        if keys and keys <= set(STATE_KEYS):
            # lerobot moving the robot back to its start pose: no step; it ends a started env episode
            with self._lock:
                if self.step_index > 0 and not self.episode_done:
                    self._end_episode(reason="returned_to_start")
            return dict(action)
        missing = [k for k in ACTION_KEYS if k not in action]
        if missing:
            raise ValueError(f"metaworld robot: action lacks {missing}; got keys {sorted(action)}")
        vec = np.clip(np.array([float(action[k]) for k in ACTION_KEYS], dtype=np.float32), -1.0, 1.0)
        with self._lock:
            if self.episode_done:
                return {k: float(v) for k, v in zip(ACTION_KEYS, vec)}
            state = self.env.get_state()
            obs, reward, terminated, truncated, info = self.env.step(vec)
            self._obs = obs
            self.step_index += 1
            success = bool(info.get("is_success", False))
            self.episode_success = self.episode_success or success
            self.last_info = {k: v for k, v in info.items() if k != "state"}
            record = {
                "event": "step",
                "episode": self.episode_index,
                "seed": self.episode_seed,
                "step": self.step_index,
                "state": [float(x) for x in state],
                "action": [float(x) for x in vec],
                "reward": float(reward),
                "success": success,
                "terminated": bool(terminated),
                "truncated": bool(truncated),
            }
            self._write(record)
            for fn in list(self._listeners):
                fn(record)
            if terminated or truncated:
                self._end_episode(reason="success" if terminated else "time_limit")
        return {k: float(v) for k, v in zip(ACTION_KEYS, vec)}

    # ------------------------------------------------------------------ for monitors and the teleoperator

    def privileged_state(self) -> np.ndarray:
        """The 39-number Meta-World state of the current observation (what the scripted expert reads)."""
        self._check_connected()
        with self._lock:
            return self.env.get_state()

    def add_step_listener(self, fn: Callable[[dict], None]) -> None:
        """Call ``fn(record)`` after every env step (the record the log writes)."""
        self._listeners.append(fn)

    # ------------------------------------------------------------------ internals

    def _check_connected(self) -> None:
        if not self.is_connected:
            raise RuntimeError(f"{self} is not connected")

    def _reset_env(self) -> None:
        events = self._recording_events
        if self._exit_requested and events is not None:
            # the recorded episode ended by time at the env's last step: the request is stale
            events["exit_early"] = False
        self._exit_requested = False
        self.episode_index += 1
        self.episode_seed = int(self.config.seed) + self.episode_index
        self._obs, info = self.env.reset(seed=self.episode_seed)
        self.step_index = 0
        self.episode_done = False
        self.episode_success = False
        self.last_info = {k: v for k, v in info.items() if k != "state"}
        self._write({"event": "reset", "episode": self.episode_index, "seed": self.episode_seed})

    def _end_episode(self, reason: str) -> None:
        self.episode_done = True
        summary = {
            "event": "episode_end",
            "episode": self.episode_index,
            "seed": self.episode_seed,
            "steps": self.step_index,
            "success": self.episode_success,
            "reason": reason,
        }
        self.finished_episodes.append(summary)
        self._write(summary)
        events = self._recording_events
        if events is not None and reason in ("success", "time_limit"):
            events["exit_early"] = True
            self._exit_requested = True

    def _write(self, record: dict) -> None:
        if self._log is not None:
            self._log.write(json.dumps(record) + "\n")
            self._log.flush()


def _share_recording_events(robot: MetaWorldRobot) -> Callable[[], None]:
    """Let ``robot`` see the episodic strategy's keyboard events, so it can end a recorded episode.

    lerobot 0.6.1's ``EpisodicStrategy.setup`` gets its ``events`` dict (``exit_early`` ...)
    from ``init_keyboard_listener`` (a name bound in ``lerobot.rollout.strategies.episodic``);
    the strategy is set up after the robot connects. This wraps that name for as long as the
    robot is connected. Returns the function that undoes it.
    """
    try:
        from lerobot.rollout.strategies import episodic
    except ImportError:  # another lerobot layout: the robot still works, episodes end by time
        return lambda: None
    original = getattr(episodic, "init_keyboard_listener", None)
    if original is None:
        return lambda: None

    def init_keyboard_listener(*args, **kwargs):
        listener, events = original(*args, **kwargs)
        robot._recording_events = events
        return listener, events

    init_keyboard_listener.__wrapped__ = original
    episodic.init_keyboard_listener = init_keyboard_listener

    def restore() -> None:
        if episodic.init_keyboard_listener is init_keyboard_listener:
            episodic.init_keyboard_listener = original
        robot._recording_events = None

    return restore
