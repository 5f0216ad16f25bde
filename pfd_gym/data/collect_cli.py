"""pfd-collect's command line (`pfd_gym.data.collect` holds what it runs)."""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

from pfd_gym.seeds import COLLECT_SEED_BASE

from . import collect as _collect
from .collect import MonitorOptions, collect, end_reason_counts


def main(argv: list[str] | None = None) -> None:
    from pfd_gym.envs import suite_tasks

    parser = argparse.ArgumentParser(prog="pfd-collect", description=_collect.__doc__.splitlines()[0])
    parser.add_argument("--policy", default="smolvla_mw4", help="shipped checkpoint name or checkpoint directory")
    parser.add_argument("--suite", default="mw4", help="suite name from pfd_gym.envs.SUITES")
    parser.add_argument("--tasks", default=None, help="comma-separated tasks (overrides --suite)")
    parser.add_argument("--shift", default="none", help="none, pos, env or obj")
    parser.add_argument("--strength", type=float, default=None)
    parser.add_argument("--episodes-per-task", type=int, default=5)
    parser.add_argument("--root", required=True, help="dataset directory (created)")
    parser.add_argument("--repo-id", default=None, help="dataset name stored in its metadata (no hub push)")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--calibration", default=None, help="calibration record (JSON) whose threshold to use")
    group.add_argument("--threshold", type=float, default=None, help="explicit threshold on U_t (e.g. to force alarms)")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--terminate-on-alarm", action="store_true", help="end an episode at its first alarm")
    mode.add_argument("--handover", action="store_true", help="at the first alarm the scripted expert takes over")
    parser.add_argument("--monitor", default="pfd", help="pfd or sampling")
    parser.add_argument("--sigma", type=float, default=None, help="PFD's sigma (default: the policy type's preset)")
    parser.add_argument("--num-variants", type=int, default=5)
    parser.add_argument("--rank", type=int, default=64)
    parser.add_argument("--monitor-seed", type=int, default=0)
    parser.add_argument("--window", type=int, default=5)
    parser.add_argument("--aggregate", default="padded_mean", help="how U_t is made from u_t: padded_mean, mean, max, "
                        "running_mean, cusum")
    parser.add_argument("--baseline", default=None, help="score relative to the reference set's successes at the same "
                        "point: index, index_pooled or embedding[:ratio|log_ratio|z] (needs --reference)")
    parser.add_argument("--reference", default=None, help="directory holding a reference set (reference.pt)")
    parser.add_argument("--image-size", type=int, default=None, help="default: the checkpoint's training size")
    parser.add_argument("--camera", default=None, help="default: the checkpoint's training camera")
    parser.add_argument("--max-episode-steps", type=int, default=200)
    parser.add_argument("--videos", action="store_true", help="store images as MP4 (see --video-quality)")
    parser.add_argument("--video-quality", default="near-lossless", choices=("near-lossless", "default"))
    parser.add_argument("--first-seed", type=int, default=COLLECT_SEED_BASE)
    what = parser.add_mutually_exclusive_group()
    what.add_argument("--overwrite", action="store_true", help="replace the dataset at --root")
    what.add_argument("--resume", action="store_true", help="continue the collection at --root (after a crash or a "
                      "stop: its finished episodes are kept, the missing ones collected)")
    parser.add_argument("--on-error", default="stop", choices=("stop", "continue"), help="when the monitor cannot "
                        "score an inference: stop the collection, or go on with that inference unscored (NaN scores, "
                        "a warning in the log); the executed action is the policy's either way")
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore", message="Constant")  # Meta-World's expert gains

    tasks = args.tasks.split(",") if args.tasks else list(suite_tasks(args.suite))
    result = collect(
        args.root,
        args.policy,
        tasks,
        args.episodes_per_task,
        shift=args.shift,
        strength=args.strength,
        threshold=args.calibration if args.calibration else args.threshold,
        terminate_on_alarm=args.terminate_on_alarm,
        handover=args.handover,
        monitor=MonitorOptions(
            args.monitor, args.sigma, args.num_variants, args.rank, args.monitor_seed, args.window, args.aggregate,
            args.baseline, args.reference,
        ),
        image_size=args.image_size,
        camera=args.camera,
        max_episode_steps=args.max_episode_steps,
        use_videos=args.videos,
        video_quality=args.video_quality,
        first_seed=args.first_seed,
        repo_id=args.repo_id,
        overwrite=args.overwrite,
        resume=args.resume,
        on_error=args.on_error,
    )
    eps = result.episodes
    print(
        json.dumps(
            {
                "root": str(Path(args.root).expanduser()),
                "episodes": len(eps),
                "frames": result.info["frames"],
                "seconds": result.info["seconds"],
                "threshold": result.info["threshold"],
                "end_reasons": end_reason_counts(eps),
                "success_rate": round(sum(e.success for e in eps) / max(len(eps), 1), 3),
                "intervention_frames": sum(e.length - e.handover_frame for e in eps if e.handover_frame is not None),
            },
            indent=1,
        )
    )



if __name__ == "__main__":
    main()
