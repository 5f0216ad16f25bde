"""What the main tables are checked against: the control rows, the positive control, and the failure curves.

The ``length`` and ``null`` control rows (docs/method.md item 10) go through
the same window, threshold and metrics as every method (`pfd_gym.controls`);
the positive control asks whether u at a rollout's first inference sees the
shift and the failure; fixed-length runs report what the policy and PFD do
after the first success; the figure's score curves are a few failures'
U_t.  `Controls` is a part of `Bench`: its methods use the bench's
``config`` and its scores (`Scores`).
"""

from __future__ import annotations

import numpy as np

from .sets import PolicyRun


class Controls:
    """The length and null rows, the positive control, after-success scores and score curves (a part of `Bench`)."""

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
