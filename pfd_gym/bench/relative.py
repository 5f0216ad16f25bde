"""The deployment mix and the baseline-relative scores of pfd-bench (docs/method.md, items 11 and 12).

- *Deployment mix*: the ``none`` evaluation set pooled with one shifted set
  (``none+pos``, ...) or with all of them (``none+all``), pairs within a task,
  with the *length* and *null* controls and the *oracle shift* row (1 on
  shifted rollouts, 0 on in-distribution ones: the ceiling of a pure shift
  detector).  Every rollout of the sets enters once: the share of shifted
  rollouts is the sets' (stated in ``sets``), 50% for one shift, 75% for all
  three at the full configuration.  Each mix is also weighed to the shifted
  shares of ``mix_shares`` (``at_share``, :func:`share_weights`): the same
  rollouts, a shifted one counting as much less as a stream that is mostly
  familiar needs.
- *Baseline-relative scores*: each method's raw u_t relative to the reference
  set's u_t at the same point of the task (`pfd_gym.baseline`), fitted on the
  reference set only; the threshold stays on the calibration set.  A variant
  is ``BY:FORM:AGGREGATE`` (``index``, ``index_pooled`` or ``embedding``; a
  form of `pfd_gym.baseline.BASELINE_FORMS`; an aggregate of
  `pfd_gym.scoring.AGGREGATES`).  The main variant, fixed before these sets
  were scored, carries intervals, null ranges through the same path and paired
  p-values; the others carry point estimates.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..baseline import InferenceBaseline, parse_baseline
from ..files import read_pickle
from ..scoring import AGGREGATES, check_option
from .executor import Job
from .store import digest, safe

#: the variant the main rows use (`pfd_gym.bench.config.BASELINE_VARIANTS` puts it first)
MAIN_VARIANT = "index:log_ratio:running_mean"
ORACLE = "oracle_shift"


def parse_variant(text: str) -> tuple[dict, str]:
    """(InferenceBaseline keywords, aggregate) of ``BY:FORM:AGGREGATE``; a clear error otherwise."""
    parts = str(text).split(":")
    if len(parts) != 3:
        raise ValueError(f"a baseline variant is BY:FORM:AGGREGATE (e.g. {MAIN_VARIANT!r}), got {text!r}")
    return parse_baseline(":".join(parts[:2])), check_option("baseline variant's AGGREGATE", parts[2], AGGREGATES)


def mix_names(shifts: list[str]) -> list[str]:
    """The mixes a run's sets allow: ``none+<shift>`` for each shifted set and ``none+all`` when there are several."""
    shifted = [s for s in shifts if s != "none"]
    if "none" not in shifts or not shifted:
        return []
    return [f"none+{s}" for s in shifted] + (["none+all"] if len(shifted) > 1 else [])


def share_weights(shifted, share: float) -> np.ndarray:
    """Per-rollout weights under which shifted rollouts are ``share`` of the whole.

    In-distribution rollouts weigh 1, shifted ones ``share / (1 - share) *
    n_in / n_shifted``: the weighted matched metrics are those of a stream
    with that share of shifted rollouts (in expectation over drawing it from
    these sets), with every rollout used.

        >>> share_weights([False, False, False, True], 0.5)  # 3 familiar, 1 shifted: the shifted one counts 3
        array([1., 1., 1., 3.])
    """
    shifted = np.asarray(shifted, dtype=bool)
    if not 0 < share < 1:
        raise ValueError(f"a shifted share is between 0 and 1 (exclusive), got {share}")
    n_shift = int(shifted.sum())
    if n_shift == 0 or n_shift == len(shifted):
        raise ValueError(f"a share needs in-distribution and shifted rollouts, got {n_shift} of {len(shifted)} shifted")
    return np.where(shifted, share / (1 - share) * (len(shifted) - n_shift) / n_shift, 1.0)


def share_key(share: float) -> str:
    return f"{float(share):g}"


def _weighted_matched_auroc(data, failed, groups) -> float:
    """The matched AUROC of (U_t, weight) per rollout: a bootstrap resample keeps each rollout's weight."""
    from ..metrics import matched_auroc

    return matched_auroc([u for u, _ in data], failed, groups, window=None, weights=[w for _, w in data])


def mix_parts(name: str, shifts: list[str]) -> list[str]:
    rest = name.split("+", 1)[1]
    return ["none", *([s for s in shifts if s != "none"] if rest == "all" else [rest])]


class RelativeScores:
    """Raw and baseline-relative traces of one policy run's sets, and their metrics, for one :class:`Bench`."""

    def __init__(self, bench, run):
        self.bench = bench
        self.run = run
        self.cfg = bench.config
        self.shifts = bench.eval_shifts(run)
        self.mixes = mix_names(self.shifts)
        self._embeddings: dict[tuple[str, int], np.ndarray] | None = None

    # ------------------------------------------------------------------ sets
    def members(self, name: str) -> list:
        if name in self.run.sets:
            return self.run.sets[name]
        return [m for part in mix_parts(name, self.shifts) for m in self.run.sets[part]]

    def labels(self, name: str) -> tuple[list[bool], list[str], list[bool]]:
        """(failed, task, shifted) per member of a set or mix."""
        members = self.members(name)
        shifted = [] if name in self.run.sets else [
            part != "none" for part in mix_parts(name, self.shifts) for _ in self.run.sets[part]]
        return [not m.success for m in members], [m.shard.task for m in members], shifted or [name != "none"] * len(members)

    def raw(self, spec: dict, name: str) -> list[np.ndarray]:
        if name in self.run.sets:
            return self.bench.raw_scores(self.run, spec, name)
        return [u for part in mix_parts(name, self.shifts) for u in self.bench.raw_scores(self.run, spec, part)]

    # ------------------------------------------------------------------ jobs
    def embed_jobs(self) -> list[Job]:
        shards = {m.shard.rel: m.shard for members in self.run.sets.values() for m in members}
        jobs = []
        for rel, shard in sorted(shards.items()):
            params = {"policy": self.run.name, "policy_id": self.run.fingerprint, "shard": rel,
                      "seeds": list(shard.seeds), "score_batch": self.cfg.score_batch, "threads": self.cfg.threads}
            stem = Path(rel).stem.rsplit("_", 1)[0]
            out = f"embeddings/{safe(self.run.name)}/{shard.shift}/{shard.task}/{stem}_{digest(params)}.pkl"
            jobs.append(Job("embed", params, out, units=len(shard.seeds)))
        return jobs

    def ensure(self, specs: list[dict], variants: list[str]) -> None:
        """Score the reference set with every spec; the embeddings of every set when a variant needs them."""
        self.bench.ensure_scores(self.run, specs, ["reference"], f"score reference {self.run.name}")
        if any(v.startswith("embedding:") for v in variants):
            self.bench.executor.run(self.embed_jobs(), f"embed {self.run.name}")

    def embeddings(self, name: str) -> list[np.ndarray]:
        return self.embedding_of(self.members(name))

    def embedding_of(self, members: list) -> list[np.ndarray]:
        """e_t (T, D) of each set member, from the embedding jobs' files."""
        if self._embeddings is None:
            self._embeddings = {}
            for job in self.embed_jobs():
                for seed, e in read_pickle(self.bench.root / job.rel).items():
                    self._embeddings[job.params["shard"], int(seed)] = e
        return [self._embeddings[m.shard.rel, m.seed] for m in members]

    # ------------------------------------------------------------------ scores
    def relative(self, spec: dict | None, variant: str, names: list[str], raw: dict | None = None) -> dict[str, list]:
        """Baseline-relative traces of ``names`` (sets or mixes), the baseline fitted on the reference set.

        ``raw`` (set name -> traces, the reference set's included) replaces
        the method's stored scores: the controls go through the same path.
        """
        kwargs, _ = parse_variant(variant)
        get = (lambda n: raw[n]) if raw is not None else (lambda n: self.raw(spec, n))
        by_embedding = kwargs["by"] == "embedding"
        baseline = InferenceBaseline(**kwargs).fit(
            get("reference"), self.labels("reference")[1], self.embeddings("reference") if by_embedding else None)
        return {n: baseline.transform(get(n), self.labels(n)[1], self.embeddings(n) if by_embedding else None)
                for n in names}

    def evaluate(self, cal: list, traces: dict[str, list], aggregate: str, intervals: bool,
                 window: int | None = None) -> dict[str, dict]:
        """Metrics of every set of ``traces`` at the threshold of ``cal`` (and their bootstrap intervals).

        ``window`` defaults to the config's; 1 (the identity) for traces that are already U_t.
        """
        from ..evaluation import calibrate_and_evaluate

        out = {}
        for name, tr in traces.items():
            failed, groups, _ = self.labels(name)
            out[name] = calibrate_and_evaluate(cal, tr, failed, alpha=self.cfg.alpha, window=window or self.cfg.window,
                                               groups=groups, aggregate=aggregate)
            if intervals:
                out[name]["matched_auroc_ci"] = self.matched_interval(tr, failed, groups, aggregate)
        return out

    def matched_interval(self, traces: list, failed: list, groups: list, aggregate: str) -> list[float]:
        """95% bootstrap interval of the matched AUROC (the length-confounded AUROC gets none here)."""
        from ..evaluation import windowed
        from ..metrics import bootstrap_ci, matched_auroc

        U = windowed(traces, self.cfg.window, aggregate)
        _, low, high = bootstrap_ci(lambda u, f, g: matched_auroc(u, f, g, window=None), U, failed, groups,
                                    n_boot=self.cfg.n_boot, seed=0)
        return [low, high]

    def at_shares(self, traces: dict[str, list], aggregate: str) -> dict[str, dict]:
        """Matched AUROC [95%] of each mix of ``traces`` weighed to every share of ``mix_shares`` (raw traces)."""
        from ..evaluation import windowed
        from ..metrics import bootstrap_ci

        out: dict[str, dict] = {}
        for share in self.cfg.mix_shares:
            out[share_key(share)] = rows = {}
            for name in [n for n in traces if n in self.mixes]:
                failed, groups, shifted = self.labels(name)
                data = list(zip(windowed(traces[name], self.cfg.window, aggregate), share_weights(shifted, share)))
                est, low, high = bootstrap_ci(_weighted_matched_auroc, data, failed, groups, n_boot=self.cfg.n_boot,
                                              seed=0)
                rows[name] = {"matched_auroc": est, "matched_auroc_ci": [low, high]}
        return out

    def false_alarm(self, cal: list, none_traces: list, aggregate: str, window: int | None = None) -> dict | None:
        """Held-out false alarms on the ``none`` set's successes (None without any); ``window`` as in :meth:`evaluate`."""
        from ..evaluation import heldout_false_alarm_rate

        held = [u for u, m in zip(none_traces, self.run.sets["none"]) if m.success]
        return heldout_false_alarm_rate(cal, held, alpha=self.cfg.alpha, window=window or self.cfg.window,
                                        aggregate=aggregate) if held else None

    def pvalue(self, a: list, b: list, name: str, agg_a: str, agg_b: str, share: float | None = None) -> float:
        """Paired bootstrap p-value of "A's matched AUROC > B's" on set ``name`` (A, B: raw-form traces).

        ``share``: on the mix ``name`` weighed to that share of shifted rollouts (:func:`share_weights`).
        """
        from ..evaluation import windowed
        from ..metrics import matched_auroc, paired_bootstrap_pvalue

        failed, groups, shifted = self.labels(name)
        A, B = windowed(a, self.cfg.window, agg_a), windowed(b, self.cfg.window, agg_b)
        metric = lambda u, f, g: matched_auroc(u, f, g, window=None)  # noqa: E731
        if share is not None:
            weights = share_weights(shifted, share)
            A, B, metric = list(zip(A, weights)), list(zip(B, weights)), _weighted_matched_auroc
        return paired_bootstrap_pvalue(metric, A, B, failed, groups, n_boot=self.cfg.n_boot, seed=0)

    # ------------------------------------------------------------------ controls
    def null_ranges(self, variant: str | None, names: list[str], draws: int) -> dict[str, dict]:
        """Mean and 2.5-97.5% range of an i.i.d. score's matched AUROC and Bal.Acc. through the same path."""
        from ..controls import null_control
        from ..evaluation import windowed
        from ..metrics import matched_auroc

        sets = ["reference", "calibration", *names]
        lengths = [u for n in sets for u in self.raw_lengths(n)]
        agg = parse_variant(variant)[1] if variant else self.cfg.aggregate
        values: dict[str, dict[str, list]] = {n: {"matched_auroc": [], "matched_balanced_accuracy": []} for n in names}
        weighed = {(n, share): (failed, groups, share_weights(shifted, share))
                   for n in names if n in self.mixes for failed, groups, shifted in [self.labels(n)]
                   for share in self.cfg.mix_shares}
        for draw in null_control(lengths, draws, seed=0):
            raw, i = {}, 0
            for n in sets:
                k = len(self.members(n))
                raw[n], i = draw[i: i + k], i + k
            traces = self.relative(None, variant, ["calibration", *names], raw) if variant else raw
            for n, row in self.evaluate(traces["calibration"], {n: traces[n] for n in names}, agg, False).items():
                for key in ("matched_auroc", "matched_balanced_accuracy"):
                    values[n][key].append(row[key])
            for (n, share), (failed, groups, w) in weighed.items():
                values[n].setdefault(f"matched_auroc_at_{share_key(share)}", []).append(
                    matched_auroc(windowed(traces[n], self.cfg.window, agg), failed, groups, window=None, weights=w))
        out = {}
        for n, per_key in values.items():
            out[n] = {}
            for key, v in per_key.items():
                v = np.asarray(v, dtype=float)
                v = v[~np.isnan(v)]
                out[n][key] = float(np.mean(v)) if len(v) else float("nan")
                out[n][f"{key}_range"] = ([float(np.quantile(v, 0.025)), float(np.quantile(v, 0.975))]
                                          if len(v) else [float("nan")] * 2)
        return out

    def raw_lengths(self, name: str) -> list[np.ndarray]:
        return [np.zeros(m.inferences) for m in self.members(name)]

    def length_and_oracle(self, names: list[str]) -> dict[str, dict[str, dict]]:
        """The *length* and *oracle shift* rows on the mixes, through the paper's path."""
        from ..controls import length_control

        cal = length_control(self.raw_lengths("calibration"))
        length = {n: length_control(self.raw_lengths(n)) for n in names}
        oracle = {n: [np.full(m.inferences, float(s)) for m, s in zip(self.members(n), self.labels(n)[2])]
                  for n in names}
        agg = self.cfg.aggregate
        oracle_rows = self.evaluate([np.zeros(len(c)) for c in cal], oracle, agg, True)
        for share, rows in self.at_shares(oracle, agg).items():
            for n, row in rows.items():
                oracle_rows[n].setdefault("at_share", {})[share] = row
        return {"length": self.evaluate(cal, length, agg, False), ORACLE: oracle_rows}

    def over_time(self, cal_raw: list, traces: dict[str, list], aggregate: str) -> dict:
        """Alarms at a time-varying threshold (`pfd_gym.calibration.functional_band`) on the same U_t.

        The calibration set is split by position (even members fit the band's
        shape, odd ones its height); per set the metrics at that band, and the
        held-out false alarms.
        """
        from ..calibration import functional_band, min_calibration_rollouts, normalize_by_band
        from ..evaluation import windowed

        need = min_calibration_rollouts(self.cfg.alpha)
        if len(cal_raw[1::2]) < need or len(cal_raw[0::2]) < 2:
            return {"skipped": f"{len(cal_raw)} calibration rollouts: half of them is below the {need} of split "
                               f"conformal at alpha={self.cfg.alpha}"}
        w = self.cfg.window
        cal = windowed(cal_raw, w, aggregate)
        band = functional_band(cal[0::2], cal[1::2], self.cfg.alpha)
        norm = lambda tr: [normalize_by_band(u, band) for u in windowed(tr, w, aggregate)]  # noqa: E731
        cal_q = norm(cal_raw[1::2])
        out = {"band": {"length": len(band["center"]), "q": band["q"]}, "metrics": {}}
        keys = ("matched_balanced_accuracy", "matched_tpr", "tnr", "balanced_accuracy", "tpr", "threshold")
        normalized = {n: norm(t) for n, t in traces.items()}
        for name, row in self.evaluate(cal_q, normalized, "padded_mean", False, window=1).items():
            out["metrics"][name] = {k: row.get(k) for k in keys}
        if "none" in normalized:
            fa = self.false_alarm(cal_q, normalized["none"], "padded_mean", window=1)
            if fa:
                out["false_alarm"] = fa
        return out

    def describe(self, names: list[str]) -> dict[str, dict]:
        out = {}
        for n in names:
            failed, _, shifted = self.labels(n)
            out[n] = {"rollouts": len(failed), "failures": int(sum(failed)),
                      "shifted_share": float(np.mean(shifted)) if shifted else 0.0,
                      "failures_shifted": int(sum(f and s for f, s in zip(failed, shifted)))}
        return out


def deployment_mix(bench, run, main: dict[str, dict]) -> dict | None:
    """The paper's scores of every main method on the mixes, with the controls (``None`` without a mix)."""
    rel = RelativeScores(bench, run)
    if not rel.mixes:
        return None
    agg = bench.config.aggregate
    methods = {}
    for name, spec in main.items():
        cal = bench.raw_scores(run, spec, "calibration")
        traces = {n: rel.raw(spec, n) for n in rel.mixes}
        methods[name] = {"metrics": rel.evaluate(cal, traces, agg, True), "at_share": rel.at_shares(traces, agg)}
    if "pfd" in main:  # paired p-values of "PFD's matched AUROC > X's" on each mix, as pfd_beats per shift
        ours = {n: rel.raw(main["pfd"], n) for n in rel.mixes}
        for name, spec in main.items():
            if name != "pfd":
                methods[name]["pfd_beats"] = {n: rel.pvalue(ours[n], rel.raw(spec, n), n, agg, agg) for n in rel.mixes}
    controls = rel.length_and_oracle(rel.mixes)
    controls["null"] = rel.null_ranges(None, rel.mixes, bench.config.null_draws)
    names = [s for s in rel.shifts if s != "none"] + rel.mixes
    return {"sets": rel.describe(rel.mixes), "methods": methods, "controls": controls,
            "leaders": leaders(rel, main, names, agg)}


def leaders(rel: RelativeScores, main: dict[str, dict], names: list[str], aggregate: str) -> dict[str, dict]:
    """Per shifted set and mix: the two methods of the highest matched AUROC and p(first > second).

    Whether the best alarm is ahead of the runner-up or within its sampling
    error, on the same rollouts (one-sided paired bootstrap, the paper's U_t
    of both; a method whose matched AUROC is undefined is left out).
    """
    from ..evaluation import windowed
    from ..metrics import matched_auroc

    out = {}
    for n in names:
        failed, groups, _ = rel.labels(n)
        est = {name: matched_auroc(windowed(rel.raw(spec, n), rel.cfg.window, aggregate), failed, groups,
                                   window=None) for name, spec in main.items()}
        ranked = sorted((m for m in est if not np.isnan(est[m])), key=lambda m: -est[m])
        if len(ranked) < 2:
            continue
        first, second = ranked[:2]
        out[n] = {"first": first, "second": second, "matched_auroc": [est[first], est[second]],
                  "p": rel.pvalue(rel.raw(main[first], n), rel.raw(main[second], n), n, aggregate, aggregate)}
    return out


def baseline_relative(bench, run, main: dict[str, dict], variants: list[str]) -> dict | None:
    """Every main method under every baseline variant, per shift and on the mixes, beside the paper's scores.

    ``variants[0]`` is the main variant: intervals, the held-out false-alarm
    rate, the null range through the same path and the paired p-values of
    PFD's relative score against the paper's PFD and against RND (paper's and
    relative); every other variant carries point estimates.
    """
    if not variants or "reference" not in run.sets:
        return None
    rel = RelativeScores(bench, run)
    rel.ensure(list(main.values()), variants)
    names = [s for s in rel.shifts] + rel.mixes
    main_variant = variants[0]
    out: dict = {"main": main_variant, "variants": {}, "sets": rel.describe(names)}
    kept: dict[str, dict] = {}
    for variant in variants:
        agg = parse_variant(variant)[1]
        is_main = variant == main_variant
        per_method = {}
        for name, spec in main.items():
            traces = rel.relative(spec, variant, ["calibration", *names])
            entry = {"metrics": rel.evaluate(traces["calibration"], {n: traces[n] for n in names}, agg, is_main)}
            if is_main:
                entry["at_share"] = rel.at_shares(traces, agg)
                kept[name] = traces
                if "none" in names:
                    entry["false_alarm"] = rel.false_alarm(traces["calibration"], traces["none"], agg)
            per_method[name] = entry
        out["variants"][variant] = per_method
    out["null"] = rel.null_ranges(main_variant, names, max(20, bench.config.null_draws // 4))
    # constant against time-varying thresholds on the same scores: PFD and RND, paper's and relative
    main_agg = parse_variant(main_variant)[1]
    out["over_time"] = {}
    for name in [m for m in ("pfd", "rnd") if m in kept]:
        paper = {n: rel.raw(main[name], n) for n in ["calibration", *names]}
        out["over_time"][name] = {
            "paper": rel.over_time(paper["calibration"], {n: paper[n] for n in names}, bench.config.aggregate),
            "relative": rel.over_time(kept[name]["calibration"], {n: kept[name][n] for n in names}, main_agg),
        }
    paper_agg = bench.config.aggregate
    if "pfd" in kept:
        pv: dict[str, dict] = {}
        for n in [s for s in names if s != "none"]:
            ours = kept["pfd"][n]
            pv[n] = {"vs_paper_pfd": rel.pvalue(ours, rel.raw(main["pfd"], n), n, main_agg, paper_agg)}
            if "rnd" in main:
                rnd = rel.raw(main["rnd"], n)
                pv[n]["vs_paper_rnd"] = rel.pvalue(ours, rnd, n, main_agg, paper_agg)
                pv[n]["vs_relative_rnd"] = rel.pvalue(ours, kept["rnd"][n], n, main_agg, main_agg)
                for share in bench.config.mix_shares if n in rel.mixes else []:
                    pv[n][f"vs_paper_rnd_at_{share_key(share)}"] = rel.pvalue(ours, rnd, n, main_agg, paper_agg,
                                                                              share=share)
        out["pvalues"] = pv
    return out
