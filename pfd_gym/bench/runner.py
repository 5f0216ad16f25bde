"""The protocol, stage by stage, over shards that run anywhere and resume from their files.

1. record: the in-distribution pool (seeds in order until every task has
   ``ref_per_task + cal_per_task`` successes) and the evaluation sets
   (``eval_per_task`` seeds per task under each shift), every rollout once,
   with the base policy, its inputs recorded;
2. sets: the first successes of each task (by seed) form the reference set,
   the next ones the calibration set; every other in-distribution rollout
   joins the ``none`` evaluation set (natural failures);
3. sigma: PFD at every sigma of the grid on the ``none`` set; ``sigma="auto"``
   takes the one with the highest AUROC there (never a shifted set);
4. fit: ACE, PCA-KMeans and RND on the reference set;
5. score: every monitor on the same recorded inferences of the calibration and
   evaluation sets (and PFD / Sampling at every K of the ablation);
6. metrics through `pfd_gym.evaluation.calibrate_and_evaluate`.

Every shard is a file named by a hash of what it depends on; a stage skips
the shards whose file exists, so an interrupted run resumes where it stopped
and a rerun recomputes nothing.
"""

from __future__ import annotations

import hashlib
import math
import multiprocessing
import os
import time
import warnings
from collections import defaultdict
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..calibration import min_calibration_rollouts
from .config import BenchConfig, eval_seed, id_seed
from .jobs import init_worker, run_job, summary_path
from .policies import TINY_RANDOM, load_policy
from .store import digest, read_json, safe

#: expected in-distribution success rate for sizing the pool's first round
_FIRST_ROUND_RATE = 0.75
_MIN_RATE = 0.25


# --------------------------------------------------------------------------- jobs and their execution
@dataclass
class Job:
    kind: str
    params: dict
    rel: str  # output path relative to the root
    units: int = 1  # rollouts, for the progress bar

    def spec(self, root: Path) -> dict:
        return {"kind": self.kind, "params": {**self.params, "root": str(root)}, "out": str(root / self.rel)}


class PartPending(RuntimeError):
    """This process did its part of a stage; other parts (other machines) have not finished theirs yet."""


def in_part(rel: str, part: tuple[int, int] | None) -> bool:
    """Whether the job with output ``rel`` belongs to part ``i`` of ``n`` (a stable hash of its name)."""
    if part is None:
        return True
    i, n = part
    return int(hashlib.sha1(rel.encode()).hexdigest(), 16) % n == i


#: where jobs run: this process or spawned worker processes ("processes"), or Ray tasks ("ray")
BACKENDS = ("processes", "ray")


class Executor:
    """Runs jobs in this process (``workers=1``) or in spawned worker processes; skips finished ones.

    With ``part=(i, n)`` it runs only the jobs of part i of n and raises
    :class:`PartPending` while jobs of other parts are missing: n machines
    sharing the output directory each rerun ``--part i/n`` until it exits
    cleanly.

    ``backend="ray"`` submits every job as a Ray task (one CPU each) instead:
    to the cluster at ``ray_address`` (or ``RAY_ADDRESS``), else to a local Ray
    with ``workers`` CPUs. A job writes its own file under ``root``, so on a
    cluster ``root`` must be a directory every node sees (a shared
    filesystem). The numbers do not depend on where a job ran.
    """

    def __init__(self, root: Path, workers: int = 1, progress: bool = True, part: tuple[int, int] | None = None,
                 backend: str = "processes", ray_address: str | None = None):
        if backend not in BACKENDS:
            raise ValueError(f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}")
        self.root = Path(root)
        self.workers = int(workers)
        self.progress = progress
        self.part = part
        self.backend = backend
        self.ray_address = ray_address
        self._ray_task = None
        self.computed: dict[str, list[str]] = defaultdict(list)
        self.seconds: dict[str, float] = defaultdict(float)
        self._pool: ProcessPoolExecutor | None = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None

    def done(self, job: Job) -> bool:
        out = self.root / job.rel
        return out.exists() and (job.kind != "record" or summary_path(out).exists())

    def run(self, jobs: list[Job], desc: str) -> None:
        from tqdm import tqdm

        todo, seen = [], set()
        for job in jobs:
            if job.rel not in seen and not self.done(job):
                todo.append(job)
                seen.add(job.rel)
        if not todo:
            return
        mine = [j for j in todo if in_part(j.rel, self.part)]
        self._run(mine, desc)
        missing = [j for j in todo if not self.done(j)]
        if missing:
            raise PartPending(f"{desc}: {len(missing)} job(s) of other parts are not finished yet")

    def _run(self, todo: list[Job], desc: str) -> None:
        from tqdm import tqdm

        if not todo:
            return
        bar = tqdm(total=sum(j.units for j in todo), desc=desc, unit="rollout", disable=not self.progress,
                   dynamic_ncols=True, leave=True, miniters=1, mininterval=0.5)
        try:
            if self.backend == "ray":
                self._run_ray(todo, bar)
            elif self.workers <= 1:
                for job in todo:
                    self._finish(job, run_job(job.spec(self.root)), bar)
            else:
                if self._pool is None:
                    self._pool = ProcessPoolExecutor(
                        max_workers=self.workers, mp_context=multiprocessing.get_context("spawn"),
                        initializer=init_worker,
                    )
                futures = {self._pool.submit(run_job, job.spec(self.root)): job for job in todo}
                try:
                    for future in as_completed(futures):
                        self._finish(futures[future], future.result(), bar)  # re-raises a job's error
                finally:
                    for future in futures:
                        future.cancel()  # after an error or Ctrl-C: drop what has not started
        finally:
            bar.close()

    def _run_ray(self, todo: list[Job], bar) -> None:
        try:
            import ray
        except ImportError:
            raise ImportError("backend 'ray' needs Ray: pip install 'pfd-gym[ray]' (or pip install ray)") from None
        if self._ray_task is None:
            if not ray.is_initialized():
                address = self.ray_address or os.environ.get("RAY_ADDRESS")
                local = {} if address else {"num_cpus": self.workers}
                # Ray's workers import pfd_gym from their own Python: every node needs pfd-gym installed
                ray.init(address=address, include_dashboard=False, log_to_driver=False,
                         runtime_env={"env_vars": {"HF_HUB_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false"}},
                         **local)
            self._ray_task = ray.remote(num_cpus=1, max_retries=0)(run_job)
        refs = {self._ray_task.remote(job.spec(self.root)): job for job in todo}
        pending = list(refs)
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                for ref in ready:
                    self._finish(refs[ref], ray.get(ref), bar)  # re-raises a job's error
        finally:
            for ref in pending:
                ray.cancel(ref)

    def _finish(self, job: Job, info: dict, bar) -> None:
        self.computed[job.kind].append(job.rel)
        self.seconds[job.kind] += info.get("seconds", 0.0)
        bar.update(job.units)


# --------------------------------------------------------------------------- sets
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


def policy_fingerprint(name: str) -> str:
    """What the recordings of a policy depend on besides their own parameters: its weights and versions."""
    import lerobot
    import torch

    h = hashlib.sha1(f"{name}|torch {torch.__version__}|lerobot {lerobot.__version__}".encode())
    if name not in TINY_RANDOM:
        from ..policies.checkpoints import reference_policy_dir

        root = reference_policy_dir(name)
        for f in sorted(root.iterdir()):
            if f.is_file():
                h.update(f.name.encode())
                h.update(f.read_bytes())
    return h.hexdigest()[:12]


class Bench:
    """One benchmark run over the suites and policies of a config, in ``root``."""

    def __init__(self, config: BenchConfig, root: str | Path, workers: int = 1, progress: bool = True,
                 log: Callable[[str], None] | None = None, part: tuple[int, int] | None = None,
                 backend: str = "processes", ray_address: str | None = None):
        self.config = config
        self.root = Path(root)
        self.workers = workers
        self.progress = progress
        self.log = log or (lambda msg: None)
        self.executor = Executor(self.root, workers, progress, part, backend=backend, ray_address=ray_address)
        self.runs: list[PolicyRun] = []
        self.scores_cache: dict[str, dict[str, list[float]]] = {}

    # ------------------------------------------------------------------ entry point
    def run(self) -> dict:
        from .report import assemble

        start = time.perf_counter()
        with self.executor:
            self.prepare()
            self.record()
            for run in self.runs:
                self.make_sets(run)
            results = {"policies": {}}
            for run in self.runs:
                results["policies"][f"{run.suite}/{run.name}"] = self.evaluate(run)
        results["config"] = self.config.to_dict()
        results["timing"] = {
            "wall_seconds": time.perf_counter() - start,
            "job_seconds": dict(self.executor.seconds),
            "jobs_computed": {k: len(v) for k, v in self.executor.computed.items()},
            "workers": self.workers,
        }
        return assemble(results)

    # ------------------------------------------------------------------ 0. policies
    def prepare(self) -> None:
        from ..envs import suite_tasks

        cfg = self.config
        cfg.validate()
        for suite in cfg.suites:
            tasks = list(cfg.tasks or suite_tasks(suite))
            cfg.validate(len(tasks))
            for name in cfg.policy_names(suite):
                loaded = load_policy(name)
                self.runs.append(PolicyRun(
                    name=name, suite=suite, tasks=tasks, type=loaded.type, stochastic=loaded.stochastic,
                    fingerprint=policy_fingerprint(name), image_size=int(cfg.image_size or loaded.image_size),
                ))

    # ------------------------------------------------------------------ 1. record
    def _strength(self, shift: str) -> float:
        from ..envs import DEFAULT_STRENGTH

        return 0.0 if shift == "none" else float(self.config.strengths.get(shift, DEFAULT_STRENGTH[shift]))

    def _record_shard(self, run: PolicyRun, shift: str, task: str, seeds: list[int]) -> Shard:
        cfg = self.config
        params = {
            "policy": run.name, "policy_id": run.fingerprint, "suite": run.suite, "task": task, "shift": shift,
            "strength": self._strength(shift), "seeds": [int(s) for s in seeds],
            "max_episode_steps": cfg.max_episode_steps, "image_size": run.image_size,
            "label_rule": cfg.label_rule, "threads": cfg.threads,
        }
        rel = f"rec/{safe(run.name)}/{shift}/{task}/{seeds[0]}-{seeds[-1]}_{digest(params)}.pt"
        return Shard(run.name, shift, task, list(seeds), Job("record", params, rel, units=len(seeds)))

    def _blocks(self, run, shift, task, episodes: range, seed_fn) -> list[Shard]:
        size = self.config.shard_size
        j = run.tasks.index(task)
        out = []
        for start in range(episodes.start, episodes.stop, size):
            eps = range(start, min(start + size, episodes.stop))
            out.append(self._record_shard(run, shift, task, [seed_fn(self.config, j, e) for e in eps]))
        return out

    def _load_summaries(self, shards: list[Shard]) -> None:
        for shard in shards:
            if not shard.summary:
                data = read_json(summary_path(self.root / shard.rel))
                shard.summary = {int(r["seed"]): r for r in data["rollouts"]}

    def record(self) -> None:
        cfg = self.config
        need = cfg.ref_per_task + cfg.cal_per_task
        size = cfg.shard_size
        first = min(cfg.pool_max_per_task, size * math.ceil(need / _FIRST_ROUND_RATE / size))
        jobs = []
        for run in self.runs:
            for task in run.tasks:
                run.pool[task] = self._blocks(run, "none", task, range(0, first), id_seed)
                run.pool_seeds[task] = first
                jobs += [s.job for s in run.pool[task]]
            for shift in cfg.shifts:
                run.evals[shift] = [s for task in run.tasks
                                    for s in self._blocks(run, shift, task, range(cfg.eval_per_task), eval_seed)]
                jobs += [s.job for s in run.evals[shift]]
        self.executor.run(jobs, "record")
        for round_ in range(1, 1000):
            jobs = []
            for run in self.runs:
                self._load_summaries(run.shards())
                for task in run.tasks:
                    ran = run.pool_seeds[task]
                    successes = sum(r["success"] for s in run.pool[task] for r in s.summary.values())
                    if successes >= need or ran >= cfg.pool_max_per_task:
                        continue
                    rate = max(successes / ran, _MIN_RATE)
                    more = min(cfg.pool_max_per_task - ran, size * math.ceil((need - successes) / rate / size))
                    new = self._blocks(run, "none", task, range(ran, ran + more), id_seed)
                    run.pool[task] += new
                    run.pool_seeds[task] = ran + more
                    jobs += [s.job for s in new]
            if not jobs:
                break
            self.executor.run(jobs, f"record pool (round {round_ + 1})")

    # ------------------------------------------------------------------ 2. sets
    def make_sets(self, run: PolicyRun) -> None:
        cfg = self.config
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

    def eval_shifts(self, run: PolicyRun) -> list[str]:
        return [s for s in self.config.shifts if s in run.sets]

    # ------------------------------------------------------------------ 3.-5. monitors
    def spec(self, run: PolicyRun, method: str, k: int | None = None, sigma: float | None = None) -> dict:
        cfg = self.config
        k = cfg.num_variants if k is None else k
        extra = dict(cfg.monitor_options.get(method, {}))
        if method == "pfd":
            return {"method": "pfd", "sigma": float(sigma), "num_variants": k, "rank": cfg.rank,
                    "seed": cfg.monitor_seed, **extra}
        if method in ("sampling", "ace"):
            return {"method": method, "num_samples": k, "seed": cfg.monitor_seed, **extra}
        return {"method": method, "seed": cfg.monitor_seed, **extra}

    def applicable(self, run: PolicyRun, method: str) -> bool:
        return run.stochastic or method not in ("sampling", "ace")

    def fit_job(self, run: PolicyRun, spec: dict) -> Job:
        by_shard: dict[str, dict] = {}
        for m in run.sets["reference"]:
            by_shard.setdefault(m.shard.rel, {"path": m.shard.rel, "seeds": []})["seeds"].append(m.seed)
        params = {"policy": run.name, "policy_id": run.fingerprint, "spec": spec,
                  "reference": list(by_shard.values()), "threads": self.config.threads}
        return Job("fit", params, f"fits/{safe(run.name)}/{spec['method']}_{digest(params)}.pkl",
                   units=len(run.sets["reference"]))

    def needs_fit(self, spec: dict) -> bool:
        from ..monitors import MONITORS

        return MONITORS[spec["method"]].requires_reference

    def score_jobs(self, run: PolicyRun, spec: dict, set_names: list[str]) -> list[Job]:
        """One job per recording shard of the named sets: every rollout of it outside the reference set."""
        fit = self.fit_job(run, spec).rel if self.needs_fit(spec) else None
        reference = {m.seed for m in run.sets["reference"]}
        shards = {m.shard.rel: m.shard for name in set_names for m in run.sets[name]}
        key = f"{spec['method']}_{digest({'spec': spec, 'fit': fit})}"
        jobs = []
        for rel, shard in sorted(shards.items()):
            seeds = [s for s in shard.seeds if s not in reference]
            if not seeds:
                continue
            params = {"policy": run.name, "policy_id": run.fingerprint, "spec": spec, "fit": fit, "shard": rel,
                      "seeds": seeds, "score_batch": self.config.score_batch, "threads": self.config.threads}
            stem = Path(rel).stem.rsplit("_", 1)[0]
            out = f"scores/{safe(run.name)}/{key}/{shard.shift}/{shard.task}/{stem}_{digest(params)}.json"
            jobs.append(Job("score", params, out, units=len(seeds)))
        return jobs

    def ensure_scores(self, run: PolicyRun, specs: list[dict], set_names: list[str], desc: str) -> None:
        fits = [self.fit_job(run, s) for s in specs if self.needs_fit(s)]
        self.executor.run(fits, f"fit {run.name}")
        jobs = [j for s in specs for j in self.score_jobs(run, s, set_names)]
        self.executor.run(jobs, desc)

    def raw_scores(self, run: PolicyRun, spec: dict, set_name: str) -> list[np.ndarray]:
        """The raw u_t trace of every member of a set, in the set's order."""
        names = [set_name] if set_name != "calibration" else ["calibration"]
        lookup: dict[tuple[str, int], list[float]] = {}
        for job in self.score_jobs(run, spec, names):
            path = self.root / job.rel
            if job.rel not in self.scores_cache:
                self.scores_cache[job.rel] = read_json(path)["scores"]
            for seed, trace in self.scores_cache[job.rel].items():
                lookup[job.params["shard"], int(seed)] = trace
        return [np.asarray(lookup[m.shard.rel, m.seed], dtype=float) for m in run.sets[set_name]]

    def metrics(self, run: PolicyRun, spec: dict, shifts: list[str]) -> dict[str, dict]:
        from ..evaluation import calibrate_and_evaluate

        cal = self.raw_scores(run, spec, "calibration")
        out = {}
        for shift in shifts:
            members = run.sets[shift]
            raw = self.raw_scores(run, spec, shift)
            failed = [not m.success for m in members]
            out[shift] = calibrate_and_evaluate(cal, raw, failed, alpha=self.config.alpha, window=self.config.window)
        return out

    # ------------------------------------------------------------------ per policy
    def choose_sigma(self, run: PolicyRun) -> tuple[float, dict]:
        from ..perturb.policy_types import POLICY_TYPES

        cfg = self.config
        setting = cfg.sigma_for(run.name)
        sweep = run.name in cfg.sweep_policy_names(run.suite) and "none" in run.sets
        info: dict[str, Any] = {"setting": setting, "grid": [], "sweep": {},
                                "set": {"failures": sum(not m.success for m in run.sets.get("none", [])),
                                        "successes": sum(m.success for m in run.sets.get("none", []))}}
        preset = POLICY_TYPES[run.type].sigma if run.type in POLICY_TYPES else 0.1
        labels = self.sweep_labels(run) if sweep else None
        if sweep and labels is None:
            sweep = False
            info["skipped"] = (f"the in-distribution set has {info['set']['failures']} failures and "
                               f"{info['set']['successes']} successes: no AUROC to sweep")
        if sweep:
            failed, lengths, info["labels"] = labels
            grid = cfg.grid_for(run.type)
            info["grid"] = grid
            specs = [self.spec(run, "pfd", sigma=s) for s in grid]
            self.ensure_scores(run, specs, ["calibration", "none"], f"sigma sweep {run.name}")
            from ..evaluation import calibrate_and_evaluate

            for sigma, spec in zip(grid, specs):
                cal = self.raw_scores(run, spec, "calibration")
                raw = [r[:n] for r, n in zip(self.raw_scores(run, spec, "none"), lengths)]
                info["sweep"][repr(float(sigma))] = calibrate_and_evaluate(
                    cal, raw, failed, alpha=cfg.alpha, window=cfg.window)
        if setting != "auto":
            return float(setting), {**info, "chosen": float(setting), "rule": "fixed by the config"}
        aurocs = {float(s): v["auroc"] for s, v in info["sweep"].items() if not math.isnan(v["auroc"])}
        if not aurocs:
            why = info.get("skipped") or "no finite AUROC in the sweep"
            return float(preset), {**info, "chosen": float(preset), "rule": f"the {run.type} preset ({why})"}
        best = max(aurocs.values())
        chosen = min(s for s, a in aurocs.items() if a == best)  # ties: the smallest sigma
        return chosen, {**info, "chosen": chosen, "rule": "argmax AUROC on the in-distribution (none) set"}

    def sweep_labels(self, run: PolicyRun) -> tuple[list[bool], list[int], dict] | None:
        """Failure labels and score lengths of the in-distribution set for the sigma sweep.

        With natural failures and successes there, the env's labels and whole
        rollouts. A policy that never fails in distribution leaves nothing to
        rank, so then a rollout counts as failed when it has not succeeded by
        its task's median number of inferences over the set's successful
        rollouts (a time budget, as a shorter ``max_episode_steps`` would
        impose), and it is scored on the inferences before that deadline only:
        what a run with that time limit would have seen. Only in-distribution
        rollouts are used, never a shifted set. None when even that has one
        class only.
        """
        members = run.sets["none"]
        fails = sum(not m.success for m in members)
        if fails and fails < len(members):
            return ([not m.success for m in members], [m.inferences for m in members],
                    {"rule": "env", "failures": fails, "successes": len(members) - fails})
        deadline = {}
        for task in run.tasks:
            ok = [m.inferences for m in members if m.success and m.shard.task == task]
            if ok:
                deadline[task] = int(np.median(ok))
        failed, lengths = [], []
        for m in members:
            d = deadline.get(m.shard.task, m.inferences)
            failed.append(not m.success or m.inferences > d)
            lengths.append(min(m.inferences, d))
        n = sum(failed)
        if not n or n == len(failed):
            return None
        return failed, lengths, {"rule": "deadline", "deadline_inferences": deadline, "failures": n,
                                 "successes": len(failed) - n}

    def evaluate(self, run: PolicyRun) -> dict:
        cfg = self.config
        sigma, sigma_info = self.choose_sigma(run)
        shifts = self.eval_shifts(run)
        methods = [m for m in cfg.methods if self.applicable(run, m)]
        main = {m: self.spec(run, m, sigma=sigma) for m in methods}
        ablation_methods = [m for m in ("pfd", "sampling") if m in methods]
        ablation = {(m, k): self.spec(run, m, k=k, sigma=sigma) for m in ablation_methods for k in cfg.k_ablation}
        # the ablations are reported on the shifted sets only (the none set is the sigma sweep's)
        shifted = [s for s in shifts if s != "none"] or shifts
        self.ensure_scores(run, list(main.values()), ["calibration", *shifts], f"score {run.name}")
        extra = [s for s in ablation.values() if s not in main.values()]
        self.ensure_scores(run, extra, ["calibration", *shifted], f"K ablation {run.name}")
        result: dict[str, Any] = {
            "policy": run.name, "suite": run.suite, "tasks": run.tasks, "policy_type": run.type,
            "stochastic": run.stochastic, "fingerprint": run.fingerprint, "image_size": run.image_size,
            "sigma": sigma, "sigma_selection": sigma_info,
            "methods": {m: {"spec": spec, "metrics": self.metrics(run, spec, shifts)} for m, spec in main.items()},
            "not_applicable": {m: "deterministic policy: every sample would be the same chunk"
                               for m in cfg.methods if not self.applicable(run, m)},
            "k_ablation": {m: {str(k): {s: v["auroc"] for s, v in self.metrics(run, spec, shifted).items()}
                               for (mm, k), spec in ablation.items() if mm == m} for m in ablation_methods},
            "sets": self.describe_sets(run),
        }
        if cfg.sigma_sensitivity:
            grid = cfg.grid_for(run.type)
            specs = [self.spec(run, "pfd", sigma=s) for s in grid]
            self.ensure_scores(run, specs, ["calibration", *shifted], f"sigma sensitivity {run.name}")
            result["sigma_sensitivity"] = {
                repr(float(s)): {sh: v["auroc"] for sh, v in self.metrics(run, spec, shifted).items()}
                for s, spec in zip(grid, specs)
            }
        if "pfd" in main:  # the figure's data, kept in the results with or without the figure
            result["curves"] = self.curves(run, main["pfd"], shifts)
        return result

    def describe_sets(self, run: PolicyRun) -> dict:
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
                "strength": None if name in ("reference", "calibration") else self._strength(name),
            }
        out["pool"] = {"seeds_run_per_task": dict(run.pool_seeds), "shortfalls": dict(run.shortfalls)}
        return out

    def curves(self, run: PolicyRun, spec: dict, shifts: list[str]) -> list[dict]:
        """Score curves of a few failures (one per shift in turn) for the figure."""
        from ..evaluation import max_scores, windowed
        from ..metrics import first_alarm

        cal = self.raw_scores(run, spec, "calibration")
        from ..calibration import conformal_threshold

        threshold = conformal_threshold(max_scores(windowed(cal, self.config.window)), self.config.alpha)
        candidates: dict[str, list] = {}
        for shift in [s for s in shifts if s != "none"] or shifts:
            traces = windowed(self.raw_scores(run, spec, shift), self.config.window)
            fails = [(m, t) for m, t in zip(run.sets[shift], traces) if not m.success and len(t)]
            flagged = [(m, t) for m, t in fails if first_alarm(t, threshold) is not None]
            candidates[shift] = flagged + [x for x in fails if x not in flagged]
        picked = []
        while len(picked) < self.config.num_curves and any(candidates.values()):
            for shift in list(candidates):
                if candidates[shift] and len(picked) < self.config.num_curves:
                    m, trace = candidates[shift].pop(0)
                    picked.append({"shift": shift, "task": m.shard.task, "seed": m.seed, "shard": m.shard.rel,
                                   "trace": [float(x) for x in trace], "threshold": threshold,
                                   "first_alarm": first_alarm(trace, threshold)})
        return picked
