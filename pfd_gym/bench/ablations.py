"""The ablations: the main tables' rollouts re-scored or re-evaluated with one setting varied.

K (PFD and Sampling), sigma on the shifted sets (sensitivity only, never used
to choose), the aggregation of u_t over the window, the reduction of the
variants' variance, and PFD's target layers.  Each entry is compared with the
main setting by a paired bootstrap p-value of the matched AUROC
(:meth:`Ablations.matched_pvalues`); the tables are `pfd_gym.bench.ablation_tables`.
`Ablations` is a part of `Bench`: its methods use the bench's ``config``,
``root`` and its scores (`Scores`).
"""

from __future__ import annotations

import numpy as np

from ..policies.loading import load_policy
from .sets import PolicyRun


class Ablations:
    """K, sigma-sensitivity, aggregation, reduction and target ablations on the main tables' rollouts (a part of `Bench`)."""

    def configured_ablations(self, run: PolicyRun, main: dict[str, dict], sigma: float,
                             shifts: list[str]) -> dict[str, dict]:
        """The ablations besides K that the config asks for, by their key in the results (none asked: ``{}``)."""
        cfg = self.config
        out: dict[str, dict] = {}
        if cfg.sigma_sensitivity:
            out["sigma_sensitivity"] = self.sigma_sensitivity(run, main, shifts)
        if cfg.aggregate_ablation:
            out["aggregate_ablation"] = self.aggregate_ablation(run, main, shifts)
        if cfg.reduce_ablation:
            out["reduce_ablation"] = self.reduce_ablation(run, main, sigma, shifts)
        if cfg.target_ablation:
            out["target_ablation"] = self.target_ablation(run, main, sigma, shifts)
        if cfg.learned_inputs and "learned" in main:
            out["learned_inputs"] = self.learned_inputs(run, main, sigma, shifts)
        return out

    def learned_inputs(self, run: PolicyRun, main: dict[str, dict], sigma: float, shifts: list[str]) -> dict[str, dict]:
        """The learned detector with each input set of ``config.learned_inputs``, per shift and on the mixes.

        Same folds (one held-out task at a time), same rollouts; per input set (the main
        table's first) as :meth:`rescore`, plus ``mix``: its metrics on the deployment mixes.
        """
        from .relative import RelativeScores

        inputs = dict.fromkeys([main["learned"]["inputs"], *self.config.learned_inputs])  # the main row first
        specs = {(x, "learned"): self.spec(run, "learned", sigma=sigma, inputs=x) for x in inputs}
        out = self.rescore(run, main, specs, shifts, f"learned detector's inputs {run.name}")
        rel = RelativeScores(self, run)
        for (x, _), spec in specs.items():
            cal = self.raw_scores(run, spec, "calibration")
            out[x]["learned"]["mix"] = rel.evaluate(cal, {n: rel.raw(spec, n) for n in rel.mixes},
                                                    self.config.aggregate, True)
        return out

    def k_ablation(self, run: PolicyRun, main: dict[str, dict], sigma: float, methods: list[str],
                   shifts: list[str]) -> dict[str, dict]:
        """The K ablation: PFD and Sampling with K of ``config.k_ablation``, same sigma and recordings.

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

        from ..files import read_pickle
        from .config import VARIANCE_METHODS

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
