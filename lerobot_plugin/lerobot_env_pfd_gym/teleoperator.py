"""Meta-World's scripted expert as a lerobot ``Teleoperator``: ``--teleop.type=metaworld_expert``.

With ``--robot.type=metaworld`` it plays the "human" of a DAgger hand-over (or drives an
episodic reset phase): ``get_action()`` returns what `pfd_gym.envs.make_expert(task)` does on
the robot's current privileged state (``robot.privileged_state()``, the 39-number Meta-World
state that the policy never sees), in the robot's action keys (``x.vel`` ... ``gripper.vel``).

The teleoperator finds its robot in the registry of connected Meta-World robots
(`lerobot_env_pfd_gym.robot.get_robot`): by ``--teleop.robot_id`` (the robot's ``--robot.id``),
or the only one connected when that is left out. lerobot-rollout connects the robot before
the teleoperator, so the lookup happens at ``connect()``. The expert is made for the robot's
task. It is not actuated (``feedback_features`` is empty), so lerobot never tries to drive it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from lerobot.teleoperators.config import TeleoperatorConfig
from lerobot.teleoperators.teleoperator import Teleoperator

from .robot import ACTION_KEYS, get_robot

TELEOP_TYPE = "metaworld_expert"


@TeleoperatorConfig.register_subclass(TELEOP_TYPE)
@dataclass(kw_only=True)
class MetaWorldExpertConfig(TeleoperatorConfig):
    """``--teleop.type=metaworld_expert``: the scripted expert of a connected ``metaworld`` robot."""

    # the --robot.id of the metaworld robot to follow; None: the only one connected
    robot_id: str | None = None


class MetaWorldExpert(Teleoperator):
    """The scripted Meta-World expert behind lerobot's `Teleoperator` interface (see the module doc)."""

    config_class = MetaWorldExpertConfig
    name = TELEOP_TYPE

    def __init__(self, config: MetaWorldExpertConfig):
        super().__init__(config)
        self.config = config
        self.robot = None
        self.expert = None
        self.num_actions = 0

    @property
    def action_features(self) -> dict:
        return {k: float for k in ACTION_KEYS}

    @property
    def feedback_features(self) -> dict:
        return {}

    @property
    def is_connected(self) -> bool:
        return self.robot is not None

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def connect(self, calibrate: bool = True) -> None:
        from pfd_gym.envs import make_expert

        robot = get_robot(self.config.robot_id)
        self.expert = make_expert(robot.config.task)
        self.robot = robot

    def expert_action(self, state: np.ndarray) -> np.ndarray:
        """The expert's 4 numbers for a 39-number Meta-World state, clipped to [-1, 1] as the robot does."""
        return np.clip(np.asarray(self.expert.get_action(np.asarray(state)), dtype=np.float32), -1.0, 1.0)

    def get_action(self) -> dict[str, Any]:
        if not self.is_connected:
            raise RuntimeError(f"{self} is not connected")
        action = self.expert_action(self.robot.privileged_state())
        self.num_actions += 1
        return {k: float(v) for k, v in zip(ACTION_KEYS, action)}

    def send_feedback(self, feedback: dict[str, Any]) -> None:
        pass

    def disconnect(self) -> None:
        self.robot = None
        self.expert = None
