"""Record Meta-World's scripted experts into a local LeRobotDataset (no hub).

    pfd-record --suite mw4 --episodes-per-task 200 --root ~/.cache/pfd_gym/datasets/mw4
    python -m pfd_gym.data.record --tasks drawer-open-v3 --episodes-per-task 5 --root /tmp/demo

Every episode runs on the training distribution (``shift="none"``) of
``pfd_gym/MetaWorld-v0``. A frame is the observation the policy will see
(``observation.image``: the env's ``pixels``, HxWx3 uint8; ``observation.state``:
``agent_pos``, hand xyz + gripper) and the expert's action for it; the episode's
``task`` is the env's language instruction. Only successful episodes are kept:
a failed expert episode is dropped and the next seed is tried.

Seeds (`pfd_gym.seeds`): episode ``i`` of task number ``j`` (its position in
the task list) is first tried with seed ``DEMO_SEED_BASE + 100_000 * j + i``
(``DEMO_SEED_BASE`` = 0); a dropped seed is replaced by the next unused one.
The success table (`pfd_gym.policies.evaluate_success`) uses seeds from
1_000_000 on and the benchmark seeds from 2_000_000 on, so demonstrations and
evaluation never share a scene.

``--action-noise s`` (default 0.1) executes ``clip(expert + N(0, s^2))`` while
recording the clean expert action (DART-style noise injection): the
demonstrations then also show how the expert recovers from small deviations,
which a cloned policy needs since it never tracks the expert exactly.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pfd_gym.seeds import DEMO_SEED_BASE, DEMO_SEEDS_PER_TASK

from .video import video_backend

#: Frames per second stored in the dataset (Meta-World's control rate is 80 Hz).
FPS = 80
#: Where datasets go when no --root is given.
DEFAULT_DATA_HOME = Path(os.environ.get("PFD_GYM_DATA", Path.home() / ".cache" / "pfd_gym" / "datasets"))

IMAGE_KEY = "observation.image"
STATE_KEY = "observation.state"
ACTION_KEY = "action"
#: File next to lerobot's meta/ files that says how the dataset was made.
RECORD_INFO = "meta/pfd_gym_record.json"


def default_root(name: str) -> Path:
    """The default local directory of dataset `name`."""
    return DEFAULT_DATA_HOME / name


def demo_seed(task_number: int, episode: int) -> int:
    """The first seed tried for demonstration `episode` of the `task_number`-th task."""
    return DEMO_SEED_BASE + DEMO_SEEDS_PER_TASK * task_number + episode


def dataset_features(image_size: int = 64, use_videos: bool = False) -> dict[str, dict]:
    """LeRobotDataset features: image (H, W, 3) uint8, state (4,), action (4,)."""
    return {
        IMAGE_KEY: {
            "dtype": "video" if use_videos else "image",
            "shape": (image_size, image_size, 3),
            "names": ["height", "width", "channels"],
        },
        STATE_KEY: {"dtype": "float32", "shape": (4,), "names": ["x", "y", "z", "gripper"]},
        ACTION_KEY: {"dtype": "float32", "shape": (4,), "names": ["dx", "dy", "dz", "gripper"]},
    }


@dataclass
class Episode:
    """One expert rollout: per-step images, states, expert actions."""

    seed: int
    images: list[np.ndarray]
    states: list[np.ndarray]
    actions: list[np.ndarray]
    success: bool

    def __len__(self) -> int:
        return len(self.actions)


def rollout_expert(env, expert, seed: int, action_noise: float = 0.0) -> Episode:
    """Run `expert` on `env` from `seed`; noise (if any) is on the executed action only."""
    rng = np.random.default_rng([seed, 7])
    obs, info = env.reset(seed=seed)
    images, states, actions = [], [], []
    success = False
    while True:
        action = np.clip(np.asarray(expert.get_action(info["state"]), dtype=np.float32), -1.0, 1.0)
        images.append(obs["pixels"])
        states.append(np.asarray(obs["agent_pos"], dtype=np.float32))
        actions.append(action)
        executed = action
        if action_noise > 0:
            executed = np.clip(action + rng.normal(0.0, action_noise, 4), -1.0, 1.0).astype(np.float32)
        obs, _, terminated, truncated, info = env.step(executed)
        success = bool(info["is_success"])
        if terminated or truncated:
            break
    return Episode(seed, images, states, actions, success)


def record_demonstrations(
    root: str | Path,
    tasks: list[str] | tuple[str, ...],
    episodes_per_task: int,
    *,
    image_size: int = 64,
    camera: str = "oblique",
    max_episode_steps: int = 200,
    action_noise: float = 0.1,
    use_videos: bool = False,
    repo_id: str | None = None,
    overwrite: bool = False,
    max_tries_factor: int = 3,
    progress: bool = True,
):
    """Record `episodes_per_task` successful expert episodes per task into a LeRobotDataset at `root`.

    Returns the finalised `LeRobotDataset`. Raises RuntimeError when a task's expert
    fails more than ``(max_tries_factor - 1) * episodes_per_task`` times.
    """
    import gymnasium as gym
    from lerobot.datasets import LeRobotDataset
    from tqdm import tqdm

    import pfd_gym.envs  # noqa: F401  (registers the env)
    from pfd_gym.envs import make_expert

    root = Path(root).expanduser()
    if root.exists():
        if not overwrite:
            raise FileExistsError(f"{root} exists; pass overwrite=True (--overwrite) to replace it")
        shutil.rmtree(root)
    repo_id = repo_id or f"pfd_gym/{root.name}"
    extra = {}
    if use_videos:
        from lerobot.configs.video import RGBEncoderConfig

        # Near-lossless: full-resolution chroma (a 64 px image has 32 px of
        # chroma in yuv420p) and crf 0; every frame is a key frame or one after it.
        extra["rgb_encoder"] = RGBEncoderConfig(vcodec="h264", pix_fmt="yuv444p", crf=0, g=2)
    dataset = LeRobotDataset.create(
        repo_id=repo_id,
        fps=FPS,
        features=dataset_features(image_size, use_videos),
        root=root,
        robot_type="sawyer",
        use_videos=use_videos,
        video_backend=video_backend(),
        **extra,
    )
    record: dict = {
        "tasks": {},
        "image_size": image_size,
        "camera": camera,
        "max_episode_steps": max_episode_steps,
        "action_noise": action_noise,
        "use_videos": use_videos,
        "shift": "none",
        "fps": FPS,
    }
    start = time.perf_counter()
    bar = tqdm(total=episodes_per_task * len(tasks), desc="demos", unit="ep", disable=not progress)
    try:
        for j, task in enumerate(tasks):
            env = gym.make(
                "pfd_gym/MetaWorld-v0",
                task=task,
                shift="none",
                image_size=image_size,
                camera=camera,
                max_episode_steps=max_episode_steps,
            )
            expert = make_expert(task)
            instruction = env.unwrapped.task_description
            kept, dropped, lengths = [], [], []
            i = 0
            while len(kept) < episodes_per_task:
                if i >= max_tries_factor * episodes_per_task:
                    raise RuntimeError(f"{task}: the expert failed {len(dropped)} of {i} episodes")
                seed = demo_seed(j, i)
                i += 1
                ep = rollout_expert(env, expert, seed, action_noise)
                if not ep.success:
                    dropped.append(seed)
                    continue
                for t in range(len(ep)):
                    dataset.add_frame(
                        {
                            IMAGE_KEY: ep.images[t],
                            STATE_KEY: ep.states[t],
                            ACTION_KEY: ep.actions[t],
                            "task": instruction,
                        }
                    )
                dataset.save_episode()
                kept.append(seed)
                lengths.append(len(ep))
                bar.update(1)
                bar.set_postfix(task=task, dropped=len(dropped))
            env.close()
            record["tasks"][task] = {
                "instruction": instruction,
                "seeds": kept,
                "dropped_seeds": dropped,
                "mean_length": float(np.mean(lengths)),
            }
    finally:
        bar.close()
        dataset.finalize()
    record["seconds"] = round(time.perf_counter() - start, 1)
    record["frames"] = dataset.meta.total_frames
    record["episodes"] = dataset.meta.total_episodes
    (root / RECORD_INFO).write_text(json.dumps(record, indent=1))
    return dataset


def main(argv: list[str] | None = None) -> None:
    from pfd_gym.envs import suite_tasks

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", default="mw4", help="suite name from pfd_gym.envs.SUITES")
    parser.add_argument("--tasks", default=None, help="comma-separated tasks (overrides --suite)")
    parser.add_argument("--episodes-per-task", type=int, default=200)
    parser.add_argument("--root", default=None, help="dataset directory (default: $PFD_GYM_DATA/<suite>)")
    parser.add_argument("--repo-id", default=None, help="dataset name stored in its metadata (no hub push)")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--camera", default="oblique")
    parser.add_argument("--max-episode-steps", type=int, default=200)
    parser.add_argument("--action-noise", type=float, default=0.1)
    parser.add_argument("--videos", action="store_true",
                        help="store images as near-lossless MP4 (h264, yuv444p, crf 0): 3-4x faster to load")
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore", message="Constant")  # Meta-World's expert gains

    tasks = args.tasks.split(",") if args.tasks else list(suite_tasks(args.suite))
    root = Path(args.root) if args.root else default_root(args.suite if not args.tasks else "custom")
    ds = record_demonstrations(
        root,
        tasks,
        args.episodes_per_task,
        image_size=args.image_size,
        camera=args.camera,
        max_episode_steps=args.max_episode_steps,
        action_noise=args.action_noise,
        use_videos=args.videos,
        repo_id=args.repo_id,
        overwrite=args.overwrite,
    )
    info = json.loads((root / RECORD_INFO).read_text())
    print(
        json.dumps(
            {
                "root": str(root),
                "episodes": ds.meta.total_episodes,
                "frames": ds.meta.total_frames,
                "seconds": info["seconds"],
                "dropped": {t: len(v["dropped_seeds"]) for t, v in info["tasks"].items()},
                "mean_length": {t: round(v["mean_length"], 1) for t, v in info["tasks"].items()},
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
