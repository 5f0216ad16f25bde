"""Measure the envs: scripted-expert success and episode length, and env speed.

    python -m pfd_gym.envs.measure --suite mw10 --shifts none,env,obj,pos --episodes 30
    python -m pfd_gym.envs.measure --speed-only

Prints a Markdown table (the one in docs/envs.md): per task and shift, the
expert's success rate and the number of steps it needed (median and max over
successful episodes), then steps per second of one env with rendering.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from .metaworld_env import MetaWorldShiftEnv
from .shifts import SHIFTS
from .suites import suite_tasks
from .tasks import make_expert


def expert_episodes(
    task: str, shift: str, seeds: range, max_steps: int = 500, image_size: int = 64
) -> list[int | None]:
    """Steps the scripted expert needed per seed (None where it failed)."""
    env = MetaWorldShiftEnv(task=task, shift=shift, image_size=image_size, max_episode_steps=max_steps)
    expert = make_expert(task)
    out: list[int | None] = []
    try:
        for seed in seeds:
            _, info = env.reset(seed=seed)
            for step in range(1, max_steps + 1):
                _, _, terminated, truncated, info = env.step(expert.get_action(info["state"]))
                if terminated or truncated:
                    break
            out.append(step if info["is_success"] else None)
    finally:
        env.close()
    return out


def steps_per_second(task: str = "drawer-open-v3", image_size: int = 64, steps: int = 500) -> float:
    """Env steps per second with rendering, random actions, excluding resets."""
    env = MetaWorldShiftEnv(task=task, image_size=image_size, max_episode_steps=None, terminate_on_success=False)
    rng = np.random.default_rng(0)
    try:
        env.reset(seed=0)
        env.step(np.zeros(4))  # warm up the GL context
        start = time.perf_counter()
        for _ in range(steps):
            env.step(rng.uniform(-1, 1, 4))
        return steps / (time.perf_counter() - start)
    finally:
        env.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", default="mw10")
    parser.add_argument("--tasks", default=None, help="comma-separated tasks instead of a suite")
    parser.add_argument("--shifts", default="none,env,obj,pos")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--first-seed", type=int, default=1000)
    parser.add_argument("--speed-only", action="store_true")
    args = parser.parse_args()
    warnings.filterwarnings("ignore", message="Constant")  # Meta-World's expert gains

    if not args.speed_only:
        shifts = args.shifts.split(",")
        for s in shifts:
            if s not in SHIFTS:
                raise ValueError(f"unknown shift {s!r}; valid shifts: {', '.join(SHIFTS)}")
        seeds = range(args.first_seed, args.first_seed + args.episodes)
        print("| task | " + " | ".join(shifts) + " |")
        print("|---|" + "---|" * len(shifts))
        tasks = args.tasks.split(",") if args.tasks else suite_tasks(args.suite)
        for task in tasks:
            cells = []
            for shift in shifts:
                steps = expert_episodes(task, shift, seeds)
                ok = [s for s in steps if s is not None]
                length = f"{int(np.median(ok))} / {max(ok)}" if ok else "-"
                cells.append(f"{len(ok)}/{len(steps)} ({length})")
            print(f"| {task} | " + " | ".join(cells) + " |", flush=True)
    for size in (64, 128):
        print(f"steps/s at {size} px: {steps_per_second(image_size=size):.0f}", flush=True)


if __name__ == "__main__":
    main()
