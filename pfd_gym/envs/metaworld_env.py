"""`MetaWorldShiftEnv`: one Meta-World task, lerobot-style observations, one shift.

Registered as ``pfd_gym/MetaWorld-v0`` by importing `pfd_gym.envs`::

    import gymnasium as gym
    import pfd_gym.envs  # noqa: F401  (registers the env)

    env = gym.make("pfd_gym/MetaWorld-v0", task="drawer-open-v3", shift="env", strength=1.0)
    obs, info = env.reset(seed=0)   # obs["pixels"]: (64, 64, 3) uint8, obs["agent_pos"]: (4,) float32
    expert = pfd_gym.envs.make_expert("drawer-open-v3")
    obs, reward, terminated, truncated, info = env.step(expert.get_action(info["state"]))
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .render import CameraPose, FastRenderer, camera_pose
from .scene import SceneEditor
from .shifts import (
    ENV_FACTORS,
    POS_MARGIN,
    Appearance,
    check_shift,
    resolve_strength,
    sample_env_appearance,
    sample_hand_offset,
    sample_obj_appearance,
    sample_positions,
)
from .tasks import TASK_DESCRIPTIONS, check_task

#: Episode length used when none is given. The scripted experts need at most
#: about 125 steps on the suite tasks (docs/envs.md); 200 leaves room for a
#: slower learned policy.
DEFAULT_MAX_EPISODE_STEPS = 200

#: Meta-World moves the hand by action / 100 per step (its ``action_scale``): the
#: scale of ACE's delta positions on these envs.
ACTION_SCALE = 0.01

# Meta-World resets keep drawing until object and goal are far enough apart; a
# draw that can never satisfy that must fail loudly, not hang.
_MAX_DRAWS_PER_RESET = 1000


def _image_hw(image_size: int | tuple[int, int]) -> tuple[int, int]:
    if isinstance(image_size, (int, np.integer)):
        h = w = int(image_size)
    else:
        h, w = (int(v) for v in image_size)
    if h < 8 or w < 8:
        raise ValueError(f"image_size must be at least 8 pixels, got {image_size}")
    return h, w


class MetaWorldShiftEnv(gym.Env):
    """A Meta-World v3 task under one of the shifts ``none``, ``pos``, ``env``, ``obj``.

    Args:
        task: Meta-World v3 task name, e.g. ``"drawer-open-v3"`` (see `TASKS`).
        shift: ``"none"`` (training distribution), ``"pos"``, ``"env"`` or ``"obj"``
            (see `pfd_gym.envs.shifts`).
        strength: how strong the shift is; a float >= 0, 0 = no shift; None takes
            `DEFAULT_STRENGTH` (1.0 for ``pos`` and ``env``, 2.0 for ``obj``;
            ignored for ``none``).
        image_size: side of the square ``pixels`` image, or ``(height, width)``.
        camera: a preset from `CAMERAS` (``"oblique"``, ``"front"``, ``"top"``) or a `CameraPose`.
        max_episode_steps: truncate after this many steps; ``None`` leaves it to a
            `TimeLimit` wrapper (what `gym.make` does, since `gym.make` consumes its
            own ``max_episode_steps`` argument).
        terminate_on_success: end the episode (``terminated=True``) at the first
            step with ``info["is_success"]``, as lerobot's Meta-World env does.
        env_factors: which parts the ``env`` shift changes, a subset of
            ``("table", "light", "camera")``.
        render_mode: only ``"rgb_array"``; `render()` returns the last frame.
        render_every: render the camera at reset and then every ``render_every``
            steps only; in between, ``pixels`` is the last rendered frame.  A
            lerobot policy with action queues reads the camera once per
            ``n_action_steps`` steps (at reset and every ``n_action_steps``
            steps after), so with ``render_every = n_action_steps`` it sees the
            very frames it would see with 1, at a fraction of the rendering
            cost (about a third of a benchmark recording's time at 1).

    Observation: ``{"pixels": uint8 (H, W, 3), "agent_pos": float32 (4,)}`` with
    ``agent_pos`` = hand x, y, z and gripper opening (never object or goal state).
    Info: ``is_success``, ``task`` (the language instruction), ``task_name``,
    ``shift``, ``strength``, ``state`` (the privileged 39-number Meta-World state
    that `make_expert` policies read) and Meta-World's own reward terms.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 80}

    def __init__(
        self,
        task: str = "drawer-open-v3",
        shift: str = "none",
        strength: float | None = None,
        image_size: int | tuple[int, int] = 64,
        camera: str | CameraPose = "oblique",
        max_episode_steps: int | None = DEFAULT_MAX_EPISODE_STEPS,
        terminate_on_success: bool = True,
        env_factors: tuple[str, ...] | list[str] = ENV_FACTORS,
        render_mode: str | None = "rgb_array",
        render_every: int = 1,
    ) -> None:
        super().__init__()
        self.task = check_task(task)
        self.shift = check_shift(shift)
        self.strength = 0.0 if shift == "none" else resolve_strength(shift, strength)
        self.task_description = TASK_DESCRIPTIONS[task]
        self.image_hw = _image_hw(image_size)
        self.base_camera = camera_pose(camera)
        if max_episode_steps is not None and int(max_episode_steps) < 1:
            raise ValueError(f"max_episode_steps must be >= 1 or None, got {max_episode_steps}")
        self.max_episode_steps = None if max_episode_steps is None else int(max_episode_steps)
        self.terminate_on_success = bool(terminate_on_success)
        unknown = set(env_factors) - set(ENV_FACTORS)
        if unknown:
            raise ValueError(f"unknown env_factors {sorted(unknown)}; valid: {', '.join(ENV_FACTORS)}")
        self.env_factors = tuple(env_factors)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be 'rgb_array' or None, got {render_mode!r}")
        self.render_mode = render_mode
        if int(render_every) < 1:
            raise ValueError(f"render_every must be >= 1, got {render_every}")
        self.render_every = int(render_every)

        self._mw = self._make_metaworld_env()
        self._base_hand_init = np.array(self._mw.hand_init_pos, dtype=np.float64)
        # The GL context is made at the first reset, not here: AsyncVectorEnv
        # builds a throw-away env in the parent process before forking its
        # workers, and a GL (EGL) context inherited through fork hangs them.
        self._renderer: FastRenderer | None = None
        self._scene = SceneEditor(self._mw.model)

        h, w = self.image_hw
        hand = self._mw._HAND_SPACE  # noqa: SLF001 - Meta-World clips the hand to this box
        self.observation_space = spaces.Dict(
            {
                "pixels": spaces.Box(0, 255, shape=(h, w, 3), dtype=np.uint8),
                "agent_pos": spaces.Box(
                    np.append(hand.low, -1.0).astype(np.float32),
                    np.append(hand.high, 1.0).astype(np.float32),
                    dtype=np.float32,
                ),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)

        self._root_rng: np.random.Generator | None = None
        self._pos_rng = np.random.default_rng(0)
        self._draws = 0
        self._steps = 0
        self._state = np.zeros(39)
        self._frame: np.ndarray | None = None
        self.appearance = Appearance(camera=self.base_camera)

    # ------------------------------------------------------------------ setup

    def _make_metaworld_env(self) -> Any:
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        h, w = self.image_hw
        mw = ALL_V3_ENVIRONMENTS[self.task](render_mode=None, width=w, height=h)
        # What Benchmark.set_task would do, without building 50 fixed goals:
        # goal in the state (the experts need it), fresh positions every reset.
        mw._set_task_called = True  # noqa: SLF001
        mw._partially_observable = False  # noqa: SLF001
        mw._freeze_rand_vec = False  # noqa: SLF001
        # Episode length is ours; Meta-World raises after max_path_length steps.
        mw.max_path_length = np.iinfo(np.int32).max
        if self.shift == "pos" and self.strength > 0:
            # Goals outside the training range must not be clipped in the state
            # (the observation space is built from goal_space), else even the
            # expert aims at the wrong place.
            gs = mw.goal_space
            mw.goal_space = spaces.Box(gs.low - 1.0, gs.high + 1.0, dtype=np.float64)
        # Drop the space cached while the goal was hidden (or goal_space narrow).
        mw.__dict__.pop("sawyer_observation_space", None)
        # Every Meta-World reset draws object / goal positions through this hook;
        # ours uses the episode's generator and knows about the pos shift.
        mw._get_state_rand_vec = self._draw_positions  # noqa: SLF001
        return mw

    def _draw_positions(self) -> np.ndarray:
        self._draws += 1
        if self._draws > _MAX_DRAWS_PER_RESET:
            raise RuntimeError(
                f"{self.task}: no valid object/goal placement after {_MAX_DRAWS_PER_RESET} "
                f"draws (shift={self.shift!r}, strength={self.strength}); lower the strength"
            )
        space = self._mw._random_reset_space  # noqa: SLF001
        margin = POS_MARGIN * self.strength if self.shift == "pos" else 0.0
        vec = sample_positions(self._pos_rng, space.low, space.high, margin)
        self._mw._last_rand_vec = vec  # noqa: SLF001
        return vec

    # ------------------------------------------------------------ gym API

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start an episode. The same `seed` gives the same positions, looks and image.

        For a given seed, ``env`` and ``obj`` episodes have the same object and
        goal positions as the ``none`` episode; only the looks differ.
        """
        super().reset(seed=seed)
        if seed is not None:
            self._root_rng = np.random.default_rng(seed)
            entropy = seed
        else:
            if self._root_rng is None:
                self._root_rng = np.random.default_rng()
            entropy = int(self._root_rng.integers(2**63))
        pos_seq, look_seq, hand_seq = np.random.SeedSequence(entropy).spawn(3)
        self._pos_rng = np.random.default_rng(pos_seq)
        look_rng = np.random.default_rng(look_seq)

        if self._renderer is None:
            self._renderer = FastRenderer(self._mw.model, *self.image_hw)
        self.appearance = self._sample_appearance(look_rng)
        self._scene.restore(self._renderer)
        self._scene.apply(self.appearance, self._renderer)

        mw = self._mw
        if self.shift == "pos":
            mw.hand_init_pos = sample_hand_offset(
                np.random.default_rng(hand_seq),
                self._base_hand_init,
                POS_MARGIN * self.strength,
                mw.mocap_low,
                mw.mocap_high,
            )
        else:
            mw.hand_init_pos = self._base_hand_init.copy()

        self._draws = 0
        self._steps = 0
        state, _ = mw.reset()
        self._state = np.asarray(state, dtype=np.float64)
        obs = self._observation()
        info = self._info()
        info["is_success"] = False
        return obs, info

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Apply a 4-number action (dx, dy, dz, gripper), each clipped to [-1, 1]."""
        if self._renderer is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (4,):
            raise ValueError(f"expected an action of shape (4,), got {action.shape}")
        state, reward, _, _, mw_info = self._mw.step(np.clip(action, -1.0, 1.0))
        self._steps += 1
        self._state = np.asarray(state, dtype=np.float64)
        success = bool(mw_info.get("success", 0.0))
        terminated = success and self.terminate_on_success
        truncated = (
            not terminated and self.max_episode_steps is not None and self._steps >= self.max_episode_steps
        )
        info = {k: float(v) for k, v in mw_info.items()}
        info.update(self._info())
        info["is_success"] = success
        return self._observation(), float(reward), terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """The last observed frame (rgb_array), or None with render_mode=None."""
        if self.render_mode is None or self._frame is None:
            return None
        return self._frame.copy()

    def close(self) -> None:
        """Free the renderer and the simulation."""
        if getattr(self, "_renderer", None) is not None:
            self._renderer.close()
            self._renderer = None
        if getattr(self, "_mw", None) is not None:
            self._mw.close()

    # ---------------------------------------------------------------- helpers

    @property
    def _max_episode_steps(self) -> int | None:
        """The episode length under the name lerobot's rollout code reads."""
        return self.max_episode_steps

    @property
    def metaworld_env(self) -> Any:
        """The wrapped Meta-World env (for advanced use; do not reset it directly)."""
        return self._mw

    def get_state(self) -> np.ndarray:
        """The privileged 39-number Meta-World state (hand, gripper, objects, previous frame, goal)."""
        return self._state.copy()

    def _sample_appearance(self, rng: np.random.Generator) -> Appearance:
        if self.shift == "env":
            look = sample_env_appearance(
                rng, self.strength, self.base_camera, self._scene.table_rgba(), self.env_factors
            )
        elif self.shift == "obj":
            look = sample_obj_appearance(rng, self.strength, self._scene.object_rgb())
        else:
            look = Appearance()
        if look.camera is None:
            look.camera = self.base_camera
        return look

    def _observation(self) -> dict[str, np.ndarray]:
        if self._steps % self.render_every == 0 or self._frame is None:
            self._frame = self._renderer.render(self._mw.data, self.appearance.camera)
            pixels = self._frame
        else:
            pixels = self._frame.copy()  # Gymnasium: a step's observation shares no array with the last one
        return {"pixels": pixels, "agent_pos": self._state[:4].astype(np.float32)}

    def _info(self) -> dict[str, Any]:
        return {
            "task": self.task_description,
            "task_name": self.task,
            "shift": self.shift,
            "strength": self.strength,
            "state": self._state.copy(),
        }
