"""The protocol's sets: recording shards, their members, and how the sets are drawn from them.

Every rollout is recorded once, in a shard: a block of seeds of one
(policy, shift, task).  Per task, the in-distribution pool runs seeds in
order (`pfd_gym.bench.config.id_seed`) in rounds sized by the success rate so
far, until the task has ``ref_per_task + cal_per_task`` successes or
``pool_max_per_task`` seeds; each evaluation set runs ``eval_per_task`` seeds
per task (`pfd_gym.bench.config.eval_seed`), the same seeds under every
shift.  From the recorded outcomes, the first successes of each task (by
seed) form the reference set, the next ones the calibration set, and every
other in-distribution rollout joins the ``none`` evaluation set (natural
failures).
"""

from __future__ import annotations

import math
import warnings
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from ..calibration import min_calibration_rollouts
from ..files import read_json
from .config import BenchConfig, eval_seed, id_seed
from .executor import Job
from .jobs import summary_path
from .store import digest, safe

#: expected in-distribution success rate for sizing the pool's first round
_FIRST_ROUND_RATE = 0.75
#: the lowest success rate assumed when sizing a later round
_MIN_RATE = 0.25


@dataclass
class Shard:
    """A recording shard: a block of seeds of one (policy, shift, task)."""

    policy: str
    shift: str
    task: str
    seeds: list[int]
    job: Job
    summary: dict[int, dict] = field(default_factory=dict)

    @property
    def rel(self) -> str:
        return self.job.rel


@dataclass
class Member:
    """One rollout of a set: where it is recorded and how it ended."""

    shard: Shard
    seed: int
    success: bool
    inferences: int


@dataclass
class PolicyRun:
    """One policy on one suite: its shards and, once they are recorded, its sets."""

    name: str
    suite: str
    tasks: list[str]
    type: str
    stochastic: bool
    fingerprint: str
    image_size: int
    pool: dict[str, list[Shard]] = field(default_factory=dict)  # task -> shards, seed order
    evals: dict[str, list[Shard]] = field(default_factory=dict)  # shift -> shards
    sets: dict[str, list[Member]] = field(default_factory=dict)  # reference, calibration, none, pos, ...
    shortfalls: dict[str, int] = field(default_factory=dict)
    pool_seeds: dict[str, int] = field(default_factory=dict)

    def shards(self) -> list[Shard]:
        return [s for shards in self.pool.values() for s in shards] + [s for v in self.evals.values() for s in v]


# --------------------------------------------------------------------------- shards
def strength(config: BenchConfig, shift: str) -> float:
    """The strength of ``shift`` in this run (0 for ``none``; else the config's, else the env's default)."""
    from ..envs import DEFAULT_STRENGTH

    return 0.0 if shift == "none" else float(config.strengths.get(shift, DEFAULT_STRENGTH[shift]))


def record_shard(config: BenchConfig, run: PolicyRun, shift: str, task: str, seeds: list[int]) -> Shard:
    """The shard recording ``seeds`` of ``task`` under ``shift``; its file is named by a hash of its parameters."""
    params = {
        "policy": run.name, "policy_id": run.fingerprint, "suite": run.suite, "task": task, "shift": shift,
        "strength": strength(config, shift), "seeds": [int(s) for s in seeds],
        "max_episode_steps": config.max_episode_steps, "image_size": run.image_size,
        "label_rule": config.label_rule, "threads": config.threads,
    }
    if config.fixed_length:  # only then: the job keys of ordinary runs stay what they were
        params["fixed_length"] = True
    rel = f"rec/{safe(run.name)}/{shift}/{task}/{seeds[0]}-{seeds[-1]}_{digest(params)}.pt"
    return Shard(run.name, shift, task, list(seeds), Job("record", params, rel, units=len(seeds)))


def shard_blocks(config: BenchConfig, run: PolicyRun, shift: str, task: str, episodes: range,
                 seed_fn: Callable[[BenchConfig, int, int], int]) -> list[Shard]:
    """Shards of ``shard_size`` episodes covering ``episodes``, episode e of the task seeded ``seed_fn(config, j, e)``."""
    size = config.shard_size
    j = run.tasks.index(task)
    out = []
    for start in range(episodes.start, episodes.stop, size):
        eps = range(start, min(start + size, episodes.stop))
        out.append(record_shard(config, run, shift, task, [seed_fn(config, j, e) for e in eps]))
    return out


def eval_shards(config: BenchConfig, run: PolicyRun, shift: str) -> list[Shard]:
    """The shards of the evaluation set of ``shift``: ``eval_per_task`` seeds of every task."""
    return [s for task in run.tasks for s in shard_blocks(config, run, shift, task, range(config.eval_per_task), eval_seed)]


def start_pool(config: BenchConfig, run: PolicyRun, task: str) -> list[Shard]:
    """The first round of the in-distribution pool of ``task`` (sized for the expected success rate)."""
    need = config.ref_per_task + config.cal_per_task
    size = config.shard_size
    first = min(config.pool_max_per_task, size * math.ceil(need / _FIRST_ROUND_RATE / size))
    run.pool[task] = shard_blocks(config, run, "none", task, range(0, first), id_seed)
    run.pool_seeds[task] = first
    return list(run.pool[task])


def grow_pool(config: BenchConfig, run: PolicyRun, task: str) -> list[Shard]:
    """The next round of the pool of ``task`` (its recorded summaries loaded); none once it has enough successes."""
    need = config.ref_per_task + config.cal_per_task
    size = config.shard_size
    ran = run.pool_seeds[task]
    successes = sum(r["success"] for s in run.pool[task] for r in s.summary.values())
    if successes >= need or ran >= config.pool_max_per_task:
        return []
    rate = max(successes / ran, _MIN_RATE)
    more = min(config.pool_max_per_task - ran, size * math.ceil((need - successes) / rate / size))
    new = shard_blocks(config, run, "none", task, range(ran, ran + more), id_seed)
    run.pool[task] += new
    run.pool_seeds[task] = ran + more
    return new


def load_summaries(root: Path, shards: list[Shard]) -> None:
    """Read the outcome of every rollout of the recorded ``shards`` (under ``root``) not read yet."""
    for shard in shards:
        if not shard.summary:
            data = read_json(summary_path(Path(root) / shard.rel))
            shard.summary = {int(r["seed"]): r for r in data["rollouts"]}


# --------------------------------------------------------------------------- sets
def make_sets(config: BenchConfig, run: PolicyRun) -> None:
    """Draw ``run.sets`` from the recorded shards (their summaries loaded)."""
    cfg = config
    sets: dict[str, list[Member]] = {"reference": [], "calibration": [], "none": []}
    for task in run.tasks:
        members = [Member(s, seed, bool(r["success"]), int(r["inferences"]))
                   for s in run.pool[task] for seed, r in sorted(s.summary.items())]
        members.sort(key=lambda m: m.seed)
        ok = [m for m in members if m.success]
        ref, cal = ok[: cfg.ref_per_task], ok[cfg.ref_per_task: cfg.ref_per_task + cfg.cal_per_task]
        short = cfg.ref_per_task + cfg.cal_per_task - len(ref) - len(cal)
        if short > 0:
            run.shortfalls[task] = short
            warnings.warn(f"{run.name} / {task}: only {len(ok)} successful in-distribution rollouts in "
                          f"{run.pool_seeds[task]} seeds; the reference and calibration sets lack {short}")
        used = {m.seed for m in ref + cal}
        sets["reference"] += ref
        sets["calibration"] += cal
        sets["none"] += [m for m in members if m.seed not in used]
    for shift in cfg.shifts:
        members = [Member(s, seed, bool(r["success"]), int(r["inferences"]))
                   for s in run.evals[shift] for seed, r in sorted(s.summary.items())]
        sets[shift] = sets.get(shift, []) + members if shift == "none" else members
    if "none" not in cfg.shifts:
        sets.pop("none")
    need = min_calibration_rollouts(cfg.alpha)
    if len(sets["calibration"]) < need:
        raise ValueError(
            f"{run.name} on {run.suite}: {len(sets['calibration'])} successful calibration rollouts, fewer than "
            f"the {need} split conformal needs at alpha={cfg.alpha}; raise pool_max_per_task or cal_per_task"
        )
    run.sets = sets


def describe_sets(config: BenchConfig, run: PolicyRun) -> dict:
    """Sizes, outcomes, seeds and strength of every set, and how far the pool went (for results.json)."""
    out = {}
    for name, members in run.sets.items():
        per_task = defaultdict(lambda: [0, 0])
        for m in members:
            per_task[m.shard.task][0 if m.success else 1] += 1
        out[name] = {
            "rollouts": len(members),
            "successes": sum(m.success for m in members),
            "failures": sum(not m.success for m in members),
            "seeds": [m.seed for m in members],
            "per_task": {t: {"successes": a, "failures": b} for t, (a, b) in per_task.items()},
            "strength": None if name in ("reference", "calibration") else strength(config, name),
        }
    out["pool"] = {"seeds_run_per_task": dict(run.pool_seeds), "shortfalls": dict(run.shortfalls)}
    return out
