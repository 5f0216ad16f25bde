"""The protocol, stage by stage, over shards that run anywhere and resume from their files.

1. record: the in-distribution pool (seeds in order until every task has
   ``ref_per_task + cal_per_task`` successes) and the evaluation sets
   (``eval_per_task`` seeds per task under each shift), every rollout once,
   with the base policy, its inputs recorded;
2. sets: the first successes of each task (by seed) form the reference set,
   the next ones the calibration set; every other in-distribution rollout
   joins the ``none`` evaluation set (natural failures);
3. sigma (`pfd_gym.bench.selection`): PFD at every sigma of the grid on the
   ``none`` set; ``sigma="sweep"`` takes the one with the highest AUROC there
   (never a shifted set), ``"rule"`` the label-free rule's;
4. fit: ACE, PCA-KMeans and RND on the reference set;
5. score (`pfd_gym.bench.scores`): every monitor on the same recorded
   inferences of the calibration and evaluation sets;
6. metrics through `pfd_gym.evaluation.calibrate_and_evaluate`, beside the
   controls (`pfd_gym.bench.controls`), the baseline-relative scores and the
   deployment mix (`pfd_gym.bench.relative`) and the ablations
   (`pfd_gym.bench.ablations`) a config asks for: :meth:`Bench.evaluate`.

Every shard is a file named by a hash of what it depends on; a stage skips
the shards whose file exists, so an interrupted run resumes where it stopped
and a rerun recomputes nothing.  The shards and sets are `pfd_gym.bench.sets`,
where the jobs run is `pfd_gym.bench.executor`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..policies.loading import load_policy, policy_fingerprint
from .ablations import Ablations
from .config import BenchConfig
from .controls import Controls
from .crosstask import is_cross_task
from .executor import Executor
from .relative import baseline_relative, deployment_mix
from .scores import Scores
from .selection import SigmaSelection
from .sets import PolicyRun, describe_sets, eval_shards, grow_pool, load_summaries, make_sets, start_pool


class Bench(Scores, SigmaSelection, Ablations, Controls):
    """One benchmark run over the suites and policies of a config, in ``root``.

    The stages are here, and :meth:`evaluate` assembles a policy's results;
    the methods it calls live by topic: `Scores` (specs, jobs, raw scores,
    the main metrics), `SigmaSelection`, `Controls` and `Ablations`.
    """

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
    def record(self) -> None:
        """Record the first round of every pool and every evaluation set, then grow the pools until they suffice."""
        cfg = self.config
        jobs = []
        for run in self.runs:
            for task in run.tasks:
                jobs += [s.job for s in start_pool(cfg, run, task)]
            for shift in cfg.shifts:
                run.evals[shift] = eval_shards(cfg, run, shift)
                jobs += [s.job for s in run.evals[shift]]
        self.executor.run(jobs, "record")
        for round_ in range(1, 1000):
            jobs = []
            for run in self.runs:
                load_summaries(self.root, run.shards())
                for task in run.tasks:
                    jobs += [s.job for s in grow_pool(cfg, run, task)]
            if not jobs:
                break
            self.executor.run(jobs, f"record pool (round {round_ + 1})")

    # ------------------------------------------------------------------ 2. sets
    def make_sets(self, run: PolicyRun) -> None:
        """Reference, calibration and evaluation sets of ``run`` from its recorded shards (`sets.make_sets`)."""
        make_sets(self.config, run)

    def eval_shifts(self, run: PolicyRun) -> list[str]:
        return [s for s in self.config.shifts if s in run.sets]

    # ------------------------------------------------------------------ 3.-6. one policy's results
    def evaluate(self, run: PolicyRun) -> dict:
        """Every number of one policy: sigma, the main tables with their controls and checks, then what the config adds.

        PFD is a method of every run (`BenchConfig.validate`), so its rows, the
        controls (on PFD's rollouts), the p-values against it and the score
        curves are always there.
        """
        cfg = self.config
        sigma, sigma_info = self.choose_sigma(run)
        shifts = self.eval_shifts(run)
        methods = [m for m in cfg.methods if self.applicable(run, m)]
        main = {m: self.spec(run, m, sigma=sigma) for m in methods}
        # the ablations are reported on the shifted sets only (the none set is the sigma sweep's)
        shifted = [s for s in shifts if s != "none"] or shifts
        self.ensure_scores(run, list(main.values()), ["calibration", *shifts], f"score {run.name}")
        result: dict[str, Any] = {
            "policy": run.name, "suite": run.suite, "tasks": run.tasks, "policy_type": run.type,
            "stochastic": run.stochastic, "fingerprint": run.fingerprint, "image_size": run.image_size,
            "sigma": sigma, "sigma_selection": sigma_info,
            "methods": {m: {"spec": spec, "metrics": self.metrics(run, spec, shifts, intervals=True)}
                        for m, spec in main.items()},
            # the controls need only the rollouts' lengths and outcomes: those of PFD's scores
            "controls": {name: {"metrics": per_shift}
                         for name, per_shift in self.controls(run, main["pfd"], shifts).items()},
            "not_applicable": {m: self.not_applicable(run, m) for m in cfg.methods if not self.applicable(run, m)},
            "k_ablation": self.k_ablation(run, main, sigma, [m for m in ("pfd", "sampling") if m in methods], shifted),
            "sets": describe_sets(cfg, run),
            "pfd_beats": self.pfd_beats(run, main, shifts),
        }
        for name, spec in main.items():
            if is_cross_task(spec):  # which tasks trained the detector that scored each held-out task
                result["methods"][name]["folds"] = self.cross_task_folds(run, spec)
        if "none" in shifts:  # held-out successes, and the positive control's reference, are the none set's
            for name, spec in main.items():
                result["methods"][name]["false_alarm"] = self.false_alarm(run, spec)
            if shifted != ["none"]:
                result["shift_detection"] = self.shift_detection(run, main, shifted)
        if cfg.deployment_mix:
            result["deployment_mix"] = deployment_mix(self, run, main)
        if cfg.baseline_variants:
            result["baseline_relative"] = baseline_relative(self, run, main, cfg.baseline_variants)
        result.update(self.configured_ablations(run, main, sigma, shifted))
        if cfg.fixed_length:
            result["after_success"] = self.after_success(run, main["pfd"], shifts)
        result["curves"] = self.curves(run, main["pfd"], shifts)  # the figure's data, kept with or without the figure
        return result
