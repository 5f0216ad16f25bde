"""The distribution shifts: what each one changes and how `strength` scales it.

Every shift is drawn per episode from the episode's seed, so a seeded evaluation
set is reproducible and an episode under ``env`` or ``obj`` has the same object
and goal positions as the ``none`` episode with the same seed (only the looks
change). ``strength`` is a float >= 0; 0 means no shift; the defaults are in
`DEFAULT_STRENGTH` (1 for ``pos`` and ``env``, 2 for ``obj``).

- ``none``: the training distribution. Object and goal positions uniform in
  Meta-World's own ranges, fixed hand start, default looks.
- ``pos``: every object / goal position lies outside Meta-World's range by
  ``strength * [0.25, 1] * POS_MARGIN`` metres in x or y (uniform over that
  ring, kept on the reachable part of the table), and the hand starts
  ``strength * [0.5, 1] * POS_MARGIN`` metres away from its usual start in a
  random horizontal direction.
- ``env``: table (colour tint times ``min(strength, 1)`` plus a checker pattern
  blended into the wood texture with weight ``0.6 * min(strength, 1)``),
  lighting (all lights dimmed by ``0.55 * min(strength, 1)`` or brightened by
  ``0.8 * strength``, with a colour cast of up to ``0.35 * strength`` per
  channel) and camera pose (azimuth moved by ``[6, 12] * strength`` degrees,
  elevation by ``[4, 8] * strength`` degrees, distance by up to
  ``10 * strength`` %, look-at point by up to ``3 * strength`` cm).
- ``obj``: the manipulated object's visible parts lose their material and
  texture and take a new colour, blended from their own colour by
  ``min(strength, 1)`` (a random saturated colour at least 0.5 away in RGB).
  Above 1 the object also becomes two-toned: every second visible part (in
  model order) is blended further, by ``min(strength - 1, 1)``, towards a
  second random colour at least 0.5 away from the first.
"""

from __future__ import annotations

import colorsys
import dataclasses

import numpy as np

from .render import CameraPose

SHIFTS: tuple[str, ...] = ("none", "pos", "env", "obj")

#: Strength used when none is given. The scales below make 1.0 a clearly
#: visible (or, for ``pos``, clearly out-of-range) change that leaves the task
#: solvable by the expert. ``obj`` defaults to 2.0 (a new colour and a second
#: one on every other part): at 1.0 the reference SmolVLA still succeeded in
#: 87% of 52 mw4 episodes, above the 85% that the benchmark needs
#: (docs/policies.md has the tuning runs).
DEFAULT_STRENGTH: dict[str, float] = {"none": 0.0, "pos": 1.0, "env": 1.0, "obj": 2.0}

#: Metres outside the training range per unit of ``pos`` strength.
POS_MARGIN = 0.10

#: Where ``pos`` may put objects and goals (x, y): on the table, in front of the
#: robot base and within the arm's reach.
POS_XY_LIMITS = (np.array([-0.35, 0.45]), np.array([0.35, 0.95]))

#: Parts of the scene that ``env`` may change (all by default).
ENV_FACTORS: tuple[str, ...] = ("table", "light", "camera")


def check_shift(shift: str) -> str:
    """Return `shift` if known, else raise ValueError listing the valid ones."""
    if shift not in SHIFTS:
        raise ValueError(f"unknown shift {shift!r}; valid shifts: {', '.join(SHIFTS)}")
    return shift


def resolve_strength(shift: str, strength: float | None) -> float:
    """The strength in effect: the default for `shift` when `strength` is None."""
    if strength is None:
        return DEFAULT_STRENGTH[shift]
    strength = float(strength)
    if not np.isfinite(strength) or strength < 0:
        raise ValueError(f"strength must be a finite number >= 0, got {strength}")
    return strength


# --------------------------------------------------------------------- positions


def sample_positions(
    rng: np.random.Generator,
    low: np.ndarray,
    high: np.ndarray,
    margin: float,
    max_tries: int = 1000,
) -> np.ndarray:
    """Sample a Meta-World reset vector (object and/or goal xyz triples).

    With ``margin == 0`` this is Meta-World's own uniform draw in [low, high].
    Otherwise the x, y of every xyz triple is drawn uniformly from the ring
    between the training box grown by ``margin / 4`` and grown by ``margin``,
    clipped to `POS_XY_LIMITS`; z keeps its training range.
    """
    low = np.asarray(low, dtype=np.float64)
    high = np.asarray(high, dtype=np.float64)
    vec = rng.uniform(low, high)
    if margin <= 0:
        return vec
    if vec.size % 3:
        # Not xyz triples: push every coordinate out of its range instead.
        side = rng.choice([-1.0, 1.0], size=vec.size)
        return np.where(side > 0, high, low) + side * rng.uniform(margin / 4, margin, vec.size)
    lim_lo, lim_hi = POS_XY_LIMITS
    for start in range(0, vec.size, 3):
        box_lo, box_hi = low[start : start + 2], high[start : start + 2]
        for _ in range(max_tries):
            xy = np.clip(rng.uniform(box_lo - margin, box_hi + margin), lim_lo, lim_hi)
            # Chebyshev distance outside the training box (<= 0 inside it).
            outside = max(np.max(box_lo - xy), np.max(xy - box_hi))
            if outside >= margin / 4:
                vec[start : start + 2] = xy
                break
        else:
            raise RuntimeError(
                f"could not place a position {margin:.3f} m outside the training box "
                f"{box_lo}..{box_hi} within the table limits; lower the pos strength"
            )
    return vec


def sample_hand_offset(
    rng: np.random.Generator,
    hand_init: np.ndarray,
    margin: float,
    hand_low: np.ndarray,
    hand_high: np.ndarray,
    max_tries: int = 100,
) -> np.ndarray:
    """A new hand start: `hand_init` moved [0.5, 1] * margin horizontally.

    Directions that would leave the arm's box are redrawn, so the start really
    moves by at least half the margin when that is possible.
    """
    hand_init = np.asarray(hand_init, dtype=np.float64)
    if margin <= 0:
        return hand_init.copy()
    best = hand_init.copy()
    for _ in range(max_tries):
        angle = rng.uniform(0, 2 * np.pi)
        radius = rng.uniform(0.5, 1.0) * margin
        cand = hand_init + radius * np.array([np.cos(angle), np.sin(angle), 0.0])
        cand = np.clip(cand, hand_low, hand_high)
        if np.linalg.norm(cand - hand_init) >= 0.5 * margin:
            return cand
        if np.linalg.norm(cand - hand_init) > np.linalg.norm(best - hand_init):
            best = cand
    return best


# -------------------------------------------------------------------- appearance


@dataclasses.dataclass
class Appearance:
    """The looks of one episode. ``None`` fields keep the model's defaults."""

    table_rgba: np.ndarray | None = None  # multiplies the wood texture
    table_pattern: tuple[np.ndarray, np.ndarray, int, float] | None = None  # colours, squares, weight
    light_scale: np.ndarray | None = None  # per-channel factor on every light
    camera: CameraPose | None = None
    obj_rgb: np.ndarray | None = None  # target colour of the manipulated object
    obj_weight: float = 0.0  # blend weight of obj_rgb against the object's own colour
    obj_second_rgb: np.ndarray | None = None  # colour of every second object part (strength > 1)
    obj_second_weight: float = 0.0  # its blend weight against obj_rgb


def random_colour(rng: np.random.Generator, avoid: np.ndarray | None = None) -> np.ndarray:
    """A saturated RGB colour in [0, 1]^3, at least 0.5 away from `avoid`."""
    for _ in range(100):
        rgb = np.array(colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(0.6, 1.0), rng.uniform(0.6, 1.0)))
        if avoid is None or np.linalg.norm(rgb - avoid[:3]) >= 0.5:
            return rgb
    return 1.0 - np.asarray(avoid[:3])  # the complement is always far enough


def sample_env_appearance(
    rng: np.random.Generator,
    strength: float,
    base_camera: CameraPose,
    table_rgba: np.ndarray,
    factors: tuple[str, ...] = ENV_FACTORS,
) -> Appearance:
    """Draw the ``env`` shift of one episode (see the module docstring)."""
    look = Appearance()
    w = min(strength, 1.0)
    if "table" in factors and strength > 0:
        tint = random_colour(rng, avoid=table_rgba)
        look.table_rgba = np.append((1 - w) * table_rgba[:3] + w * tint, table_rgba[3])
        squares = int(rng.integers(4, 12))
        colours = np.stack([random_colour(rng), random_colour(rng)])
        look.table_pattern = (colours, squares, 0.6 * w)
    if "light" in factors and strength > 0:
        level = 1 - 0.55 * w if rng.uniform() < 0.5 else 1 + 0.8 * strength
        cast = 1 + 0.35 * strength * rng.uniform(-1, 1, 3)
        look.light_scale = np.clip(level * cast, 0.05, None)
    if "camera" in factors and strength > 0:
        sign = rng.choice([-1.0, 1.0], size=2)
        look.camera = base_camera.moved(
            azimuth=base_camera.azimuth + sign[0] * rng.uniform(6, 12) * strength,
            elevation=float(
                np.clip(base_camera.elevation + sign[1] * rng.uniform(4, 8) * strength, -89.0, -10.0)
            ),
            distance=base_camera.distance * (1 + 0.1 * strength * rng.uniform(-1, 1)),
            lookat=tuple(
                np.asarray(base_camera.lookat) + np.append(0.03 * strength * rng.uniform(-1, 1, 2), 0.0)
            ),
        )
    return look


def sample_obj_appearance(rng: np.random.Generator, strength: float, obj_rgb: np.ndarray) -> Appearance:
    """Draw the ``obj`` shift of one episode: a new colour for the object."""
    if strength <= 0:
        return Appearance()
    first = random_colour(rng, avoid=obj_rgb)
    look = Appearance(obj_rgb=first, obj_weight=min(strength, 1.0))
    if strength > 1:
        look.obj_second_rgb = random_colour(rng, avoid=first)
        look.obj_second_weight = min(strength - 1.0, 1.0)
    return look


def checker_texture(height: int, width: int, colours: np.ndarray, squares: int) -> np.ndarray:
    """A (height, width, 3) uint8 checkerboard of two colours, `squares` across."""
    rows = (np.arange(height) * squares // height)[:, None]
    cols = (np.arange(width) * squares // width)[None, :]
    mask = ((rows + cols) % 2).astype(bool)
    img = np.where(mask[..., None], colours[0], colours[1])
    return (img * 255).astype(np.uint8)
