"""Stages 3-5 of the protocol (`pfd_gym.bench.protocol`): monitor specs, fit and score jobs, raw scores, metrics.

`Scores` is a part of `Bench`: its methods use the bench's ``config``,
``root``, ``executor`` and ``scores_cache``.  A monitor is a *spec* (a dict
naming the method and every setting it depends on); its fit job and score
jobs are files named by that spec (`pfd_gym.bench.store.digest`), so every
table, ablation and control that needs the same spec reads the same files.
The main tables' metrics (with bootstrap intervals), PFD's paired p-values
against each method and the held-out false-alarm rate come from here.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..files import read_json
from .config import SAMPLING_METHODS
from .crosstask import DEFAULT_INPUTS, CrossTask, is_cross_task
from .executor import Job
from .sets import PolicyRun
from .store import digest, safe


class Scores(CrossTask):
    """Monitor specs, the jobs that fit and score them, and the metrics of their raw scores (a part of `Bench`).

    The learned detector is fitted and scored one held-out task at a time (`pfd_gym.bench.crosstask`),
    not by fit and score jobs; `ensure_scores` and `raw_scores` take its spec as any other's.
    """

    def spec(self, run: PolicyRun, method: str, k: int | None = None, sigma: float | None = None,
             reduce: str | None = None, targets: str | None = None, inputs: str | None = None) -> dict:
        cfg = self.config
        k = cfg.num_variants if k is None else k
        extra = dict(cfg.monitor_options.get(method, {}))
        if reduce is not None:
            extra["reduce"] = reduce
        if extra.get("reduce") == "mean":  # the default: the spec (and the files named by it) of a run without it
            del extra["reduce"]
        if targets is not None:
            extra["targets"] = targets
        if inputs is not None:
            extra["inputs"] = inputs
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
        if method in SAMPLING_METHODS:
            return {"method": method, "num_samples": k, "seed": cfg.monitor_seed, **extra}
        if method == "ensemble":
            from ..policies.checkpoints import checkpoint_digest, ensemble_member_dir

            members = self.ensemble_members(run)
            return {"method": method, "members": members, **extra,  # the ids: a retrained member gets new files
                    "member_ids": [checkpoint_digest(ensemble_member_dir(m)) for m in members]}
        if method == "learned":
            out = {"method": method, "split": "task", "inputs": extra.pop("inputs", DEFAULT_INPUTS),
                   "seed": cfg.monitor_seed, **extra}
            if out["inputs"].endswith("+pfd"):
                out["pfd"] = self.spec(run, "pfd", sigma=sigma)
            return out
        return {"method": method, "seed": cfg.monitor_seed, **extra}

    def ensemble_members(self, run: PolicyRun) -> list[str]:
        from ..policies.checkpoints import ensemble_members

        return list(self.config.ensemble_members.get(run.name, ensemble_members(run.name)))

    def not_applicable(self, run: PolicyRun, method: str) -> str | None:
        """Why ``method`` is not scored on ``run``'s policy (None: it is)."""
        if method in SAMPLING_METHODS and not run.stochastic:
            return "deterministic policy: every sample would be the same chunk"
        if method == "learned" and len(run.tasks) < 2:
            return "one task: the learned detector is trained on other tasks than the one it scores"
        if method == "ensemble" and not self.ensemble_members(run):
            return "no ensemble members: none shipped for this policy and none in the config's ensemble_members"
        return None

    def applicable(self, run: PolicyRun, method: str) -> bool:
        return self.not_applicable(run, method) is None

    def fit_job(self, run: PolicyRun, spec: dict) -> Job:
        by_shard: dict[str, dict] = {}
        for m in run.sets["reference"]:
            by_shard.setdefault(m.shard.rel, {"path": m.shard.rel, "seeds": []})["seeds"].append(m.seed)
        from ..monitors import MONITORS

        params = {"policy": run.name, "policy_id": run.fingerprint, "spec": spec,
                  "reference": list(by_shard.values()), "threads": self.config.threads}
        version = MONITORS[spec["method"]].fit_version
        if version > 1:  # earlier stores' keys stay what they were for the monitors whose fit is unchanged
            params["fit_version"] = version
        return Job("fit", params, f"fits/{safe(run.name)}/{spec['method']}_{digest(params)}.pkl",
                   units=len(run.sets["reference"]))

    def needs_fit(self, spec: dict) -> bool:
        from ..monitors import MONITORS

        if is_cross_task(spec):
            return False
        return MONITORS[spec["method"]].needs_reference({k: v for k, v in spec.items() if k != "method"})

    def score_jobs(self, run: PolicyRun, spec: dict, set_names: list[str]) -> list[Job]:
        """One job per recording shard of the named sets: every rollout of it outside the reference set.

        ``["reference"]`` names the reference set's own rollouts, in jobs of
        their own (the baselines of `pfd_gym.bench.relative` are fitted on them),
        so that the other jobs stay what they were.
        """
        if is_cross_task(spec):
            return []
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
        for spec in specs:
            if is_cross_task(spec):
                self.ensure_cross_task(run, spec)

    def raw_scores(self, run: PolicyRun, spec: dict, set_name: str) -> list[np.ndarray]:
        """The raw u_t trace of every member of a set, in the set's order."""
        if is_cross_task(spec):
            return self.cross_task_scores(run, spec, set_name)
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
