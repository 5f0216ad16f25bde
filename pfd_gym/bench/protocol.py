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
and a rerun recomputes nothing.  The shards and sets are `pfd_gym.bench.sets`,
where the jobs run is `pfd_gym.bench.executor`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .config import BenchConfig
from .executor import Executor, Job
from .policies import load_policy, policy_fingerprint
from .relative import baseline_relative, deployment_mix
from .sets import PolicyRun, describe_sets, eval_shards, grow_pool, load_summaries, make_sets, start_pool
from .store import digest, read_json, safe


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

    # ------------------------------------------------------------------ 3.-5. monitors
    def spec(self, run: PolicyRun, method: str, k: int | None = None, sigma: float | None = None,
             reduce: str | None = None, targets: str | None = None) -> dict:
        cfg = self.config
        k = cfg.num_variants if k is None else k
        extra = dict(cfg.monitor_options.get(method, {}))
        if reduce is not None:
            extra["reduce"] = reduce
        if extra.get("reduce") == "mean":  # the default: the spec (and the files named by it) of a run without it
            del extra["reduce"]
        if targets is not None:
            extra["targets"] = targets
        if extra.get("targets") in ("auto", "preset"):  # the default, as for reduce
            del extra["targets"]
        if method == "pfd":
            return {"method": "pfd", "sigma": float(sigma), "num_variants": k, "rank": cfg.rank,
                    "seed": cfg.monitor_seed, **extra}
        if method == "activation_noise":
            from ..perturb.activation import DEFAULT_SIGMA

            noise = DEFAULT_SIGMA if cfg.noise_sigma is None else cfg.noise_sigma
            return {"method": method, "sigma": float(extra.pop("sigma", noise)), "num_variants": k,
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

        return MONITORS[spec["method"]].needs_reference({k: v for k, v in spec.items() if k != "method"})

    def score_jobs(self, run: PolicyRun, spec: dict, set_names: list[str]) -> list[Job]:
        """One job per recording shard of the named sets: every rollout of it outside the reference set.

        ``["reference"]`` names the reference set's own rollouts, in jobs of
        their own (the baselines of `pfd_gym.bench.relative` are fitted on them),
        so that the other jobs stay what they were.
        """
        fit = self.fit_job(run, spec).rel if self.needs_fit(spec) else None
        reference = {m.seed for m in run.sets["reference"]}
        shards = {m.shard.rel: m.shard for name in set_names for m in run.sets[name]}
        key = f"{spec['method']}_{digest({'spec': spec, 'fit': fit})}"
        jobs = []
        for rel, shard in sorted(shards.items()):
            seeds = [s for s in shard.seeds if (s in reference) == (set_names == ["reference"])]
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
        names = [set_name]
        lookup: dict[tuple[str, int], list[float]] = {}
        for job in self.score_jobs(run, spec, names):
            path = self.root / job.rel
            if job.rel not in self.scores_cache:
                self.scores_cache[job.rel] = read_json(path)["scores"]
            for seed, trace in self.scores_cache[job.rel].items():
                lookup[job.params["shard"], int(seed)] = trace
        return [np.asarray(lookup[m.shard.rel, m.seed], dtype=float) for m in run.sets[set_name]]

    def metrics(self, run: PolicyRun, spec: dict, shifts: list[str], intervals: bool = False,
                aggregate: str | None = None) -> dict[str, dict]:
        """The metrics of ``spec`` per shift; with ``intervals``, also their bootstrap intervals.

        ``aggregate`` (default: the config's) makes U_t from the stored raw scores.
        """
        from ..evaluation import calibrate_and_evaluate

        aggregate = aggregate or self.config.aggregate
        cal = self.raw_scores(run, spec, "calibration")
        out = {}
        for shift in shifts:
            members = run.sets[shift]
            raw = self.raw_scores(run, spec, shift)
            failed = [not m.success for m in members]
            groups = [m.shard.task for m in members]
            out[shift] = calibrate_and_evaluate(cal, raw, failed, alpha=self.config.alpha, window=self.config.window,
                                                groups=groups, aggregate=aggregate)
            if intervals:
                out[shift].update(self.intervals(raw, failed, groups, aggregate))
        return out

    def intervals(self, raw: list, failed: list[bool], groups: list[str], aggregate: str | None = None) -> dict:
        """95% bootstrap intervals of the AUROC and the matched AUROC (rollouts resampled within class and task)."""
        from ..evaluation import max_scores, windowed
        from ..metrics import auroc, bootstrap_ci, matched_auroc

        U = windowed(raw, self.config.window, aggregate or self.config.aggregate)
        n = self.config.n_boot
        _, a_lo, a_hi = bootstrap_ci(auroc, max_scores(U), failed, n_boot=n, seed=0)
        _, m_lo, m_hi = bootstrap_ci(lambda u, f, g: matched_auroc(u, f, g, window=None), U, failed, groups,
                                     n_boot=n, seed=0)
        return {"auroc_ci": [a_lo, a_hi], "matched_auroc_ci": [m_lo, m_hi]}

    def pfd_beats(self, run: PolicyRun, main: dict[str, dict], shifts: list[str]) -> dict[str, dict[str, float]]:
        """One-sided paired bootstrap p-values of "PFD's matched AUROC > method X's" on the same rollouts."""
        from ..evaluation import windowed
        from ..metrics import matched_auroc, paired_bootstrap_pvalue

        out: dict[str, dict[str, float]] = {}
        for shift in [s for s in shifts if s != "none"]:
            members = run.sets[shift]
            failed, groups = [not m.success for m in members], [m.shard.task for m in members]
            ours = windowed(self.raw_scores(run, main["pfd"], shift), self.config.window, self.config.aggregate)
            for name, spec in main.items():
                if name == "pfd":
                    continue
                theirs = windowed(self.raw_scores(run, spec, shift), self.config.window, self.config.aggregate)
                out.setdefault(name, {})[shift] = paired_bootstrap_pvalue(
                    lambda u, f, g: matched_auroc(u, f, g, window=None), ours, theirs, failed, groups,
                    n_boot=self.config.n_boot, seed=0)
        return out

    def false_alarm(self, run: PolicyRun, spec: dict) -> dict | None:
        """The conformal false-alarm rate on the in-distribution evaluation set's successes (held out from calibration)."""
        from ..evaluation import heldout_false_alarm_rate

        held = [u for u, m in zip(self.raw_scores(run, spec, "none"), run.sets["none"]) if m.success]
        if not held:
            return None
        return heldout_false_alarm_rate(self.raw_scores(run, spec, "calibration"), held,
                                        alpha=self.config.alpha, window=self.config.window,
                                        aggregate=self.config.aggregate)

    def shift_detection(self, run: PolicyRun, main: dict[str, dict], shifts: list[str]) -> dict[str, dict]:
        """The positive control: does a method's u at a rollout's first inference see the shift, and the failure?

        Only the first inference counts, so episode length plays no part.  Per
        method and shifted set: ``shift``, the AUROC of u_0 with the shifted
        set's rollouts as positives against the ``none`` set's, pairs within a
        task (:func:`pfd_gym.metrics.matched_auroc` on one-step traces); and
        ``failure``, the same with the shifted set's failures against its
        successes.  Each as ``{"auroc", "ci", "null_range"}``: the 95% bootstrap
        interval and the 2.5-97.5% range of ``config.null_draws`` i.i.d. scores
        through the same path.  ``{method: {shift: {"shift": ..., "failure": ...}}}``.
        """
        from ..controls import null_control
        from ..metrics import bootstrap_ci, matched_auroc

        cfg = self.config

        def first(traces):
            return [np.asarray(t, dtype=float).ravel()[:1] for t in traces]

        def entry(u0, positive, groups):
            metric = lambda u, f, g: matched_auroc(u, f, g, window=None)  # noqa: E731
            value, low, high = bootstrap_ci(metric, u0, positive, groups, n_boot=cfg.n_boot, seed=0)
            null = [metric(draw, positive, groups) for draw in null_control(u0, cfg.null_draws, seed=0)]
            return {"auroc": value, "ci": [low, high],
                    "null_range": [float(np.nanquantile(null, 0.025)), float(np.nanquantile(null, 0.975))]}

        out: dict[str, dict] = {}
        for name, spec in main.items():
            reference = first(self.raw_scores(run, spec, "none"))
            ref_groups = [m.shard.task for m in run.sets["none"]]
            per_shift = {}
            for shift in shifts:
                members = run.sets[shift]
                u0 = first(self.raw_scores(run, spec, shift))
                groups = [m.shard.task for m in members]
                per_shift[shift] = {
                    "shift": entry(u0 + reference, [True] * len(u0) + [False] * len(reference), groups + ref_groups),
                    "failure": entry(u0, [not m.success for m in members], groups),
                }
            out[name] = per_shift
        return out

    def controls(self, run: PolicyRun, spec: dict, shifts: list[str],
                 aggregate: str | None = None) -> dict[str, dict[str, dict]]:
        """The `length` and `null` rows (docs/method.md item 10) on the rollouts of ``spec``, same path.

        ``null`` is the mean over ``config.null_draws`` draws of an i.i.d. score, with the 2.5 / 97.5
        percentiles of its AUROC and matched AUROC across draws; ``aggregate`` as in :meth:`metrics`.
        """
        from ..controls import evaluate_with_controls

        cal = self.raw_scores(run, spec, "calibration")
        out: dict[str, dict[str, dict]] = {"length": {}, "null": {}}
        for shift in shifts:
            members = run.sets[shift]
            rows = evaluate_with_controls(
                cal, self.raw_scores(run, spec, shift), [not m.success for m in members],
                groups=[m.shard.task for m in members], alpha=self.config.alpha, window=self.config.window,
                aggregate=aggregate or self.config.aggregate,
                draws=self.config.null_draws, seed=0,
            )
            out["length"][shift] = rows["length"]
            null = dict(rows["null"]["mean"])
            for key in ("auroc", "matched_auroc", "matched_balanced_accuracy"):
                null[f"{key}_range"] = [rows["null"]["low"].get(key), rows["null"]["high"].get(key)]
            out["null"][shift] = null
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
                    cal, raw, failed, alpha=cfg.alpha, window=cfg.window, aggregate=cfg.aggregate)
        if setting == "rule":
            return self.rule_sigma(run, preset, info)
        if setting == "preset":
            return float(preset), {**info, "chosen": float(preset), "rule": f"the {run.type} preset"}
        if setting != "auto":
            return float(setting), {**info, "chosen": float(setting), "rule": "fixed by the config"}
        aurocs = {float(s): v["auroc"] for s, v in info["sweep"].items() if not math.isnan(v["auroc"])}
        if not aurocs:
            why = info.get("skipped") or "no finite AUROC in the sweep"
            return float(preset), {**info, "chosen": float(preset), "rule": f"the {run.type} preset ({why})"}
        best = max(aurocs.values())
        chosen = min(s for s, a in aurocs.items() if a == best)  # ties: the smallest sigma
        return chosen, {**info, "chosen": chosen, "rule": "argmax AUROC on the in-distribution (none) set"}

    def rule_sigma(self, run: PolicyRun, preset: float, info: dict) -> tuple[float, dict]:
        """The label-free rule's sigma (`pfd_gym.sigma_rule`): from ``config.sigma_rule`` or the shipped choice.

        A policy without either gets its type's preset, and the results say so.
        """
        from ..sigma_rule import load_choice, shipped_choice

        source = self.config.sigma_rule.get(run.name)
        choice = load_choice(source, run.name) if source else shipped_choice(run.name)
        if choice is None:
            return float(preset), {**info, "chosen": float(preset),
                                   "rule": f"the {run.type} preset (no pfd-choose-sigma result for {run.name}; "
                                           f"--sigma-rule {run.name}=DIR gives one)"}
        sigma = float(choice["sigma"])
        rule = (f"pfd-choose-sigma's label-free rule on {choice['suite']}: the largest sigma whose variants keep the "
                f"base policy's in-distribution success within {100 * choice['tolerance']:g} points")
        return sigma, {**info, "chosen": sigma, "rule": rule, "sigma_rule": choice}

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
            "not_applicable": {m: "deterministic policy: every sample would be the same chunk"
                               for m in cfg.methods if not self.applicable(run, m)},
            "k_ablation": self.k_ablation(run, main, sigma, ablation_methods, shifted),
            "sets": describe_sets(cfg, run),
        }
        if "pfd" in main:
            result["pfd_beats"] = self.pfd_beats(run, main, shifts)
        if "none" in shifts:
            for name, spec in main.items():
                result["methods"][name]["false_alarm"] = self.false_alarm(run, spec)
            if shifted != ["none"]:
                result["shift_detection"] = self.shift_detection(run, main, shifted)
        if cfg.deployment_mix and "pfd" in main:
            result["deployment_mix"] = deployment_mix(self, run, main)
        if cfg.baseline_variants:
            result["baseline_relative"] = baseline_relative(self, run, main, cfg.baseline_variants)
        if cfg.sigma_sensitivity and "pfd" in main:
            result["sigma_sensitivity"] = self.sigma_sensitivity(run, main, shifted)
        if cfg.aggregate_ablation and "pfd" in main:
            result["aggregate_ablation"] = self.aggregate_ablation(run, main, shifted)
        if cfg.reduce_ablation:
            result["reduce_ablation"] = self.reduce_ablation(run, main, sigma, shifted)
        if cfg.target_ablation and "pfd" in main:
            result["target_ablation"] = self.target_ablation(run, main, sigma, shifted)
        if cfg.fixed_length and "pfd" in main:
            result["after_success"] = self.after_success(run, main["pfd"], shifts)
        if "pfd" in main:  # the figure's data, kept in the results with or without the figure
            result["curves"] = self.curves(run, main["pfd"], shifts)
        return result

    def k_ablation(self, run: PolicyRun, main: dict[str, dict], sigma: float, methods: list[str],
                   shifts: list[str]) -> dict[str, dict]:
        """Issue 13 point 7: PFD and Sampling with K of ``config.k_ablation``, same sigma and recordings.

        ``{method: {str(K): entry}}``, each entry as :meth:`rescore`'s (length-controlled
        metrics with intervals, ``pvalue_vs_main`` against the main table's K).
        """
        specs = {(str(k), m): self.spec(run, m, k=k, sigma=sigma) for m in methods for k in self.config.k_ablation}
        out: dict[str, dict] = {m: {} for m in methods}
        for k, per_method in self.rescore(run, main, specs, shifts, f"K ablation {run.name}").items():
            for m, entry in per_method.items():
                out[m][k] = entry
        return out

    def sigma_sensitivity(self, run: PolicyRun, main: dict[str, dict], shifts: list[str]) -> dict[str, dict]:
        """PFD at every sigma of the policy type's grid on the shifted sets: reported, never used to choose.

        ``{repr(sigma): entry}``, each entry as :meth:`rescore`'s, ``pvalue_vs_main``
        against the sigma the main table used.
        """
        grid = self.config.grid_for(run.type)
        specs = {(repr(float(s)), "pfd"): self.spec(run, "pfd", sigma=s) for s in grid}
        return {s: per_method["pfd"]
                for s, per_method in self.rescore(run, main, specs, shifts, f"sigma sensitivity {run.name}").items()}

    def aggregate_ablation(self, run: PolicyRun, main: dict[str, dict], shifts: list[str]) -> dict[str, dict]:
        """Every main method and both controls under each aggregation of ``config.aggregate_ablation``.

        U_t is made from the raw scores the main table stored, so no policy
        runs.  Per aggregation: ``methods`` and ``controls`` as in the main
        results (metrics per shift with intervals, their average), and
        ``pvalue_vs_main`` per method and shift: the paired bootstrap p-value
        of "its matched AUROC under this aggregation > under ``config.aggregate``".
        """
        from .report import average

        out: dict[str, dict] = {}
        for aggregate in self.config.aggregate_ablation:
            methods = {}
            for name, spec in main.items():
                metrics = self.metrics(run, spec, shifts, intervals=True, aggregate=aggregate)
                methods[name] = {"spec": spec, "metrics": metrics, "average": average(metrics, shifts),
                                 "pvalue_vs_main": self.matched_pvalues(run, (spec, aggregate),
                                                                        (spec, self.config.aggregate), shifts)}
            controls = {name: {"metrics": per_shift, "average": average(per_shift, shifts)}
                        for name, per_shift in self.controls(run, main["pfd"], shifts, aggregate).items()}
            out[aggregate] = {"methods": methods, "controls": controls}
        return out

    def reduce_ablation(self, run: PolicyRun, main: dict[str, dict], sigma: float, shifts: list[str]) -> dict[str, dict]:
        """PFD and Sampling (and activation noise) re-scored with each ``reduce`` of ``config.reduce_ablation``.

        On the same recordings; per reduction and method as :meth:`rescore`, with
        ``rank_correlation_vs_main`` (Spearman's, over every u_t of the shifted
        sets, against the main table's reduction) and, for ``"normalized"``,
        the ``action_spread`` it fitted on the reference set.
        """
        from scipy.stats import spearmanr

        from .config import VARIANCE_METHODS
        from .store import read_pickle

        specs = {(r, m): self.spec(run, m, sigma=sigma, reduce=r)
                 for r in self.config.reduce_ablation for m in VARIANCE_METHODS if m in main}
        out = self.rescore(run, main, specs, shifts, f"reduce ablation {run.name}")

        def every_u(spec):
            return np.concatenate([np.ravel(u) for s in shifts for u in self.raw_scores(run, spec, s)])

        # a reduction that orders the u_t as the main one does cannot change an AUROC: say how close they are
        main_u = {m: every_u(main[m]) for _, m in specs}
        for (r, m), spec in specs.items():
            entry = out[r][m]
            entry["rank_correlation_vs_main"] = float(spearmanr(every_u(spec), main_u[m]).statistic)
            if self.needs_fit(spec):
                spread = read_pickle(self.root / self.fit_job(run, spec).rel).get("action_spread_")
                entry["action_spread"] = None if spread is None else [float(x) for x in np.ravel(spread)]
        return out

    def target_ablation(self, run: PolicyRun, main: dict[str, dict], sigma: float, shifts: list[str]) -> dict[str, dict]:
        """PFD (and activation noise) re-scored with each named target set of ``config.target_ablation``.

        The sets are the policy type's (`pfd_gym.perturb.policy_types`); a
        name the type does not define is left out (``config.target_ablation``
        serves several policy types).  Same sigma, same recordings; per set
        and method as :meth:`rescore`, plus ``targets``: the layers it selects.
        """
        from ..perturb.policy_types import POLICY_TYPES
        from ..perturb.targets import resolve_targets
        from .config import TARGET_METHODS

        info = POLICY_TYPES.get(run.type)
        names = [n for n in self.config.target_ablation if info is not None and n in info.target_set_names]
        policy = load_policy(run.name).policy
        layers = {n: resolve_targets(policy, n) for n in names}  # a pattern that matches nothing fails here
        specs = {(n, m): self.spec(run, m, sigma=sigma, targets=n) for n in names for m in TARGET_METHODS if m in main}
        out = self.rescore(run, main, specs, shifts, f"target ablation {run.name}")
        for name, per_method in out.items():
            for entry in per_method.values():
                entry["targets"] = layers[name]
        return out

    def rescore(self, run: PolicyRun, main: dict[str, dict], specs: dict[tuple[str, str], dict],
                shifts: list[str], desc: str) -> dict[str, dict]:
        """Score ``specs`` ((setting, method) -> spec) on the recordings and compare each with the main table.

        Per setting and method: its spec, metrics per shift with intervals (at
        ``config.aggregate``), their average and ``pvalue_vs_main``, the
        paired p-value of its matched AUROC above the main table's spec of that
        method (None for the main spec itself).
        """
        from .report import average

        self.ensure_scores(run, [s for s in specs.values() if s not in main.values()], ["calibration", *shifts], desc)
        out: dict[str, dict] = {}
        for (setting, name), spec in specs.items():
            metrics = self.metrics(run, spec, shifts, intervals=True)
            out.setdefault(setting, {})[name] = {
                "spec": spec, "metrics": metrics, "average": average(metrics, shifts),
                "pvalue_vs_main": self.matched_pvalues(run, (spec, None), (main[name], None), shifts)}
        return out

    def matched_pvalues(self, run: PolicyRun, a: tuple[dict, str | None], b: tuple[dict, str | None],
                        shifts: list[str]) -> dict[str, float] | None:
        """Per shift, the paired bootstrap p-value of "A's matched AUROC > B's"; A, B = (spec, aggregate or None).

        None when A is B (an ablation's entry for the main setting).
        """
        from ..evaluation import windowed
        from ..metrics import matched_auroc, paired_bootstrap_pvalue

        if a[0] == b[0] and (a[1] or self.config.aggregate) == (b[1] or self.config.aggregate):
            return None  # the main setting itself
        out = {}
        for shift in shifts:
            members = run.sets[shift]
            failed, groups = [not m.success for m in members], [m.shard.task for m in members]
            ours, theirs = (windowed(self.raw_scores(run, spec, shift), self.config.window, agg or self.config.aggregate)
                            for spec, agg in (a, b))
            out[shift] = paired_bootstrap_pvalue(lambda u, f, g: matched_auroc(u, f, g, window=None), ours, theirs,
                                                 failed, groups, n_boot=self.config.n_boot, seed=0)
        return out

    def after_success(self, run: PolicyRun, spec: dict, shifts: list[str]) -> dict[str, dict]:
        """Fixed-length episodes: what the policy does after its first success, and the scores then.

        Per shift, over the successful rollouts: the mean share of steps after
        the first success at which the task is still achieved, the share still
        successful at the last step, and the mean windowed U_t of ``spec``
        (PFD) over the inferences up to the first success and after it, beside
        the failures' mean U_t.
        """
        from ..evaluation import windowed

        out = {}
        for shift in shifts:
            members = run.sets[shift]
            traces = windowed(self.raw_scores(run, spec, shift), self.config.window, self.config.aggregate)
            kept, final, before, after, failures = [], [], [], [], []
            for m, U in zip(members, traces):
                record = m.shard.summary.get(m.seed, {})
                first = record.get("first_success_step")
                if not m.success or first is None:
                    failures.extend(U.tolist())
                    continue
                final.append(bool(record.get("final_success")))
                if record.get("success_kept") is not None:
                    kept.append(record["success_kept"])
                cut = (int(first) - 1) * len(U) // max(int(record.get("steps") or len(U)), 1) + 1
                before.extend(U[:cut].tolist())
                after.extend(U[cut:].tolist())
            mean = lambda v: float(np.mean(v)) if v else float("nan")  # noqa: E731
            out[shift] = {"successes": len(final), "success_kept": mean(kept), "final_success": mean(final),
                          "u_before": mean(before), "u_after": mean(after), "u_failures": mean(failures)}
        return out

    def curves(self, run: PolicyRun, spec: dict, shifts: list[str]) -> list[dict]:
        """Score curves of a few failures (one per shift in turn) for the figure."""
        from ..evaluation import max_scores, windowed
        from ..metrics import first_alarm

        cal = self.raw_scores(run, spec, "calibration")
        from ..calibration import conformal_threshold

        threshold = conformal_threshold(max_scores(windowed(cal, self.config.window, self.config.aggregate)),
                                        self.config.alpha)
        candidates: dict[str, list] = {}
        for shift in [s for s in shifts if s != "none"] or shifts:
            traces = windowed(self.raw_scores(run, spec, shift), self.config.window, self.config.aggregate)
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
