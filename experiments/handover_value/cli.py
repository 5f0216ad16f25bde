"""Uncertainty-triggered hand-over against hand-over at random times, same budget: the command line.

    python -m experiments.handover_value --policy smolvla_mw4 --suite mw4 --shift pos --episodes-per-task 10

Every option, its default and the files written are in this folder's README.md.
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

from pfd_gym.data.collect import MonitorOptions
from pfd_gym.seeds import HANDOVER_CALIB_SEED_BASE, HANDOVER_EVAL_SEED_BASE

from .report import report
from .stages import DEFAULT_HANDOVER_HOME, HandoverConfig, measure

PROG = "python -m experiments.handover_value"


def main(argv: list[str] | None = None, prog: str = PROG) -> None:
    """Parse `argv` (default: the command line), run the study and print its report."""
    from pfd_gym.envs import suite_tasks

    parser = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="smolvla_mw4", help="shipped checkpoint name or checkpoint directory")
    parser.add_argument("--suite", default="mw4")
    parser.add_argument("--tasks", default=None, help="comma-separated tasks (overrides --suite)")
    parser.add_argument("--shift", default="pos", help="pos, env or obj (or none)")
    parser.add_argument("--strength", type=float, default=None)
    parser.add_argument("--episodes-per-task", type=int, default=10)
    parser.add_argument("--calib-episodes-per-task", type=int, default=6,
                        help="in-distribution episodes per task for the threshold (>= 19 successes in all)")
    parser.add_argument("--alpha", type=float, default=0.05)
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--calibration", default=None, help="use this calibration record instead of calibrating")
    group.add_argument("--threshold", type=float, default=None, help="use this threshold instead of calibrating")
    parser.add_argument("--monitor", default="pfd", help="pfd or sampling")
    parser.add_argument("--sigma", type=float, default=None)
    parser.add_argument("--num-variants", type=int, default=5)
    parser.add_argument("--rank", type=int, default=64)
    parser.add_argument("--monitor-seed", type=int, default=0)
    parser.add_argument("--window", type=int, default=5)
    parser.add_argument("--max-episode-steps", type=int, default=200)
    parser.add_argument("--first-seed", type=int, default=HANDOVER_EVAL_SEED_BASE)
    parser.add_argument("--calib-first-seed", type=int, default=HANDOVER_CALIB_SEED_BASE)
    parser.add_argument("--draws", type=int, default=2000, help="random draws at the uncertainty strategy's budget")
    parser.add_argument("--curve-draws", type=int, default=500, help="random draws per budget for the plot")
    parser.add_argument("--draw-seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=1, help="processes for the hand-over replays")
    parser.add_argument("--out", default=None, help="default: ~/.cache/pfd_gym/handover/<policy>_<shift>")
    parser.add_argument("--fresh", action="store_true", help="redo every stage instead of reusing its output")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore", message="Constant")  # Meta-World's expert gains

    cfg = HandoverConfig(
        policy=args.policy,
        tasks=args.tasks.split(",") if args.tasks else list(suite_tasks(args.suite)),
        shift=args.shift,
        strength=args.strength,
        episodes_per_task=args.episodes_per_task,
        calib_episodes_per_task=args.calib_episodes_per_task,
        alpha=args.alpha,
        first_seed=args.first_seed,
        calib_first_seed=args.calib_first_seed,
        max_episode_steps=args.max_episode_steps,
        monitor=MonitorOptions(args.monitor, args.sigma, args.num_variants, args.rank, args.monitor_seed, args.window),
        draws=args.draws,
        draw_seed=args.draw_seed,
        curve_draws=args.curve_draws,
    )
    out = Path(args.out) if args.out else DEFAULT_HANDOVER_HOME / f"{Path(args.policy).name}_{args.shift}"
    threshold = args.calibration if args.calibration else args.threshold
    result = measure(cfg, out, threshold=threshold, workers=args.workers, fresh=args.fresh,
                     progress=not args.no_progress)
    print(report(result))
    print(f"report, plot and numbers: {out.expanduser()}")
