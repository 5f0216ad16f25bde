"""Tables of the paper from a benchmark's results: bold best, underlined second, averages.

Detection time follows docs/method.md item 9: shown in parentheses and
left out of averages when TPR < 0.4 or TNR < 0.4
(`pfd_gym.metrics.format_detection_time`).  Higher is better for AUROC and
balanced accuracy, lower (earlier) for detection time; only reportable
detection times compete for bold and underline.
"""

from __future__ import annotations

import math

import numpy as np

from ..files import to_jsonable  # noqa: F401  (re-exported: its home was here)
from ..metrics import detection_time_is_reportable, format_detection_time
from . import tables
from .ablation_tables import ablation_sections
from .config import METHOD_LABELS, SHIFTED
from .mix_tables import ordered
from .mix_tables import sections as mix_sections
from .tables import CONTROL_LABELS, fmt, with_ci

#: The paper's own numbers (PFD on LIBERO-PRO with pi0.5, K = 5; docs/method.md, last section). Theirs, not ours.
PAPER = {
    "setting": "LIBERO-PRO, pi0.5, K = 5 (the PFD paper)",
    "average": {
        "pfd": {"auroc": 0.866, "balanced_accuracy": 0.760, "detection_time": 55.65},
        "sampling": {"auroc": 0.814, "balanced_accuracy": 0.712, "detection_time": 49.34},
        "ace": {"auroc": 0.843, "balanced_accuracy": 0.706, "detection_time": 56.81},
        "rnd": {"auroc": 0.736, "balanced_accuracy": 0.630, "detection_time": None},
        "pca_kmeans": {"auroc": 0.625, "balanced_accuracy": 0.568, "detection_time": None},
    },
    "k_ablation": {"pfd": {"2": 0.852, "3": 0.860, "4": 0.863, "5": 0.866}},
}

SHIFT_LABELS = {"none": "none (in-distribution)", "pos": "position", "env": "environment", "obj": "object"}


def _nanmean(values) -> float:
    vals = [v for v in values if v is not None and not math.isnan(v)]
    return float(np.mean(vals)) if vals else float("nan")


def average(metrics: dict[str, dict], shifts) -> dict[str, float]:
    """Mean over shifts of the AUROCs and balanced accuracies; detection times over reportable shifts only."""
    rows = [metrics[s] for s in shifts if s in metrics]
    dts = [r["detection_time"] for r in rows if detection_time_is_reportable(r["tpr"], r["tnr"])]
    matched_dts = [r.get("matched_detection_time", float("nan")) for r in rows
                   if detection_time_is_reportable(r.get("matched_tpr", float("nan")), r["tnr"])]
    return {
        "auroc": _nanmean(r["auroc"] for r in rows),
        "matched_auroc": _nanmean(r.get("matched_auroc", float("nan")) for r in rows),
        "balanced_accuracy": _nanmean(r["balanced_accuracy"] for r in rows),
        "matched_balanced_accuracy": _nanmean(r.get("matched_balanced_accuracy", float("nan")) for r in rows),
        "detection_time": _nanmean(dts),
        "matched_detection_time": _nanmean(matched_dts),
        "detection_time_shifts": len([d for d in dts if not math.isnan(d)]),
        "shifts": [s for s in shifts if s in metrics],
    }


def assemble(results: dict) -> dict:
    """Add averages (per policy over the shifted sets, and over suites per policy family)."""
    for run in results["policies"].values():
        shifts = [s for s in SHIFTED if any(s in m["metrics"] for m in run["methods"].values())]
        run["shifts"] = shifts
        for method in [*run["methods"].values(), *run.get("controls", {}).values()]:
            method["average"] = average(method["metrics"], shifts)
    results["paper"] = PAPER
    return results


# --------------------------------------------------------------------------- formatting
def _mark(cells: list[dict], higher_better: bool) -> None:
    """Bold the best, underline the second best of a column (by the displayed value)."""
    scored = [c for c in cells if c.get("rank_value") is not None]
    values = sorted({c["rank_value"] for c in scored}, reverse=higher_better)
    for c in scored:
        if values and c["rank_value"] == values[0]:
            c["text"] = f"**{c['text']}**"
        elif len(values) > 1 and c["rank_value"] == values[1]:
            c["text"] = f"<u>{c['text']}</u>"


def _cell(value, digits=3, rankable=True) -> dict:
    text = fmt(value, digits)
    ok = rankable and text != "-"
    return {"text": text, "rank_value": round(value, digits) if ok else None}


def _dt_cell(row: dict) -> dict:
    text = format_detection_time(row["detection_time"], row["tpr"], row["tnr"])
    ok = text != "-" and not text.startswith("(")
    return {"text": text, "rank_value": round(row["detection_time"], 2) if ok else None}


def _table(header: list[str], rows: list[list[dict]], directions: list[bool | None]) -> str:
    for col, direction in enumerate(directions):
        if direction is not None:
            _mark([r[col] for r in rows], direction)
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(c["text"] for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _label(method: str) -> dict:
    return {"text": METHOD_LABELS.get(method, method), "rank_value": None}


def _matched_dt_cell(row: dict) -> dict:
    value, tpr, tnr = row.get("matched_detection_time", float("nan")), row.get("matched_tpr", float("nan")), row["tnr"]
    text = format_detection_time(value, tpr, tnr)
    ok = text != "-" and not text.startswith("(")
    return {"text": text, "rank_value": round(value, 2) if ok else None}


def _rows(run: dict, methods: list[str], cells, width: int) -> list[list[dict]]:
    """One row per method (n/a where it does not apply), then the control rows, never ranked."""
    rows = []
    for method in methods:
        if method in run.get("not_applicable", {}):
            rows.append([_label(method)] + [{"text": "n/a", "rank_value": None}] * width)
        elif method in run["methods"]:
            rows.append([_label(method)] + cells(run["methods"][method], True))
    for name, control in run.get("controls", {}).items():
        rows.append([{"text": CONTROL_LABELS.get(name, name), "rank_value": None}] + cells(control, False))
    return rows


def _unranked(cell: dict, rankable: bool) -> dict:
    return cell if rankable else {**cell, "rank_value": None}


def main_table(run: dict, methods: list[str]) -> str:
    """The headline: per shift the length-controlled metrics (matched AUROC, matched balanced
    accuracy at the conformal threshold, matched detection time), then their averages, for every
    method and both controls.  The controls are never ranked: a method is worth reading only
    where it beats them.
    """
    shifts = run["shifts"]
    header = ["method"]
    for s in shifts:
        header += [f"{s} matched AUROC", f"{s} matched Bal.Acc.", f"{s} matched Det.T."]
    header += ["Avg matched AUROC", "Avg matched Bal.Acc.", "Avg matched Det.T."]
    directions: list[bool | None] = [None] + [True, True, False] * (len(shifts) + 1)

    def cells(m: dict, rankable: bool) -> list[dict]:
        row = []
        for s in shifts:
            r = m["metrics"][s]
            row += [_cell(r.get("matched_auroc"), rankable=rankable),
                    _cell(r.get("matched_balanced_accuracy"), rankable=rankable),
                    _unranked(_matched_dt_cell(r), rankable)]
        a = m["average"]
        return row + [_cell(a.get("matched_auroc"), rankable=rankable),
                      _cell(a.get("matched_balanced_accuracy"), rankable=rankable),
                      _cell(a.get("matched_detection_time"), 2, rankable)]

    return _table(header, _rows(run, methods, cells, 3 * len(shifts) + 3), directions)


def plain_table(run: dict, methods: list[str]) -> str:
    """The paper's metrics as they are (AUROC, balanced accuracy, detection time): confounded by episode length
    unless every episode runs to the limit (``plain_heading``)."""
    shifts = run["shifts"]
    header = ["method"]
    for s in shifts:
        header += [f"{s} AUROC", f"{s} Bal.Acc.", f"{s} Det.T."]
    header += ["Avg AUROC", "Avg Bal.Acc.", "Avg Det.T."]
    directions: list[bool | None] = [None] + [True, True, False] * (len(shifts) + 1)

    def cells(m: dict, rankable: bool) -> list[dict]:
        row = []
        for s in shifts:
            r = m["metrics"][s]
            row += [_cell(r["auroc"], rankable=rankable), _cell(r["balanced_accuracy"], rankable=rankable),
                    _unranked(_dt_cell(r), rankable)]
        a = m["average"]
        return row + [_cell(a["auroc"], rankable=rankable), _cell(a["balanced_accuracy"], rankable=rankable),
                      _cell(a["detection_time"], 2, rankable)]

    return _table(header, _rows(run, methods, cells, 3 * len(shifts) + 3), directions)


def null_ranges(run: dict) -> str:
    """One line: the 95% range of the null control's matched AUROC, matched balanced accuracy and AUROC per shift."""
    null = run.get("controls", {}).get("null", {}).get("metrics", {})
    parts = []
    for s in run["shifts"]:
        r = null.get(s, {})
        a, m = r.get("auroc_range", [None, None]), r.get("matched_auroc_range", [None, None])
        b = r.get("matched_balanced_accuracy_range", [None, None])
        parts.append(f"`{s}` matched AUROC {fmt(m[0])}-{fmt(m[1])}, matched Bal.Acc. {fmt(b[0])}-{fmt(b[1])}, "
                     f"AUROC {fmt(a[0])}-{fmt(a[1])}")
    return "95% range of the null control across its draws: " + "; ".join(parts) + "." if parts else ""


def interval_table(run: dict, methods: list[str]) -> str:
    """Per method and shift: AUROC and matched AUROC with their 95% bootstrap intervals, and p(PFD > method)."""
    shifts = [s for s in run["shifts"]]
    header = ["method"] + [f"{s} {k}" for s in shifts for k in ("AUROC [95%]", "matched [95%]", "p(PFD > it)")]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]

    beats = run.get("pfd_beats", {})
    for m in methods:
        if m not in run["methods"]:
            continue
        cells = []
        for s in shifts:
            r = run["methods"][m]["metrics"][s]
            p = beats.get(m, {}).get(s)
            cells += [with_ci(r, "auroc"), with_ci(r, "matched_auroc"), "" if p is None else fmt(p)]
        lines.append(f"| {METHOD_LABELS.get(m, m)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def shift_detection_table(run: dict, methods: list[str]) -> str | None:
    """Per method and shifted set: u at the first inference against the shift and against the failure."""
    detection = run.get("shift_detection")
    if not detection:
        return None
    shifts = [s for s in run["shifts"] if any(s in per for per in detection.values())]
    header = ["method"] + [f"{s} {k}" for s in shifts for k in ("shift AUROC [95%] (null range)",
                                                                 "failure AUROC [95%] (null range)")]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for m in [m for m in methods if m in detection]:
        cells = [METHOD_LABELS.get(m, m)]
        for s in shifts:
            for key in ("shift", "failure"):
                e = detection[m].get(s, {}).get(key, {})
                lo, hi = e.get("ci", [None, None])
                nlo, nhi = e.get("null_range", [None, None])
                cells.append(f"{fmt(e.get('auroc'))} [{fmt(lo)}, {fmt(hi)}] ({fmt(nlo)}-{fmt(nhi)})")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def false_alarm_table(run: dict, methods: list[str]) -> str | None:
    """Per method: the share of held-out in-distribution successes the conformal threshold flags, with its 95% interval."""
    return tables.false_alarm_table(run["methods"], methods)


def none_table(run: dict, methods: list[str]) -> str | None:
    if not any("none" in m["metrics"] for m in run["methods"].values()):
        return None
    header = ["method", "AUROC", "Bal.Acc.", "TPR", "TNR", "Det.T."]
    rows = []
    for method in methods:
        m = run["methods"].get(method)
        if m is None or "none" not in m["metrics"]:
            continue
        r = m["metrics"]["none"]
        rows.append([_label(method), _cell(r["auroc"]), _cell(r["balanced_accuracy"]), _cell(r["tpr"], 2, False),
                     _cell(r["tnr"], 2, False), _dt_cell(r)])
    return _table(header, rows, [None, True, True, None, None, False])


def after_success_table(run: dict) -> str | None:
    """Fixed-length runs: whether the task stays achieved after the first success, and PFD's U_t before and after."""
    rows = run.get("after_success")
    if not rows:
        return None
    lines = ["| shift | successes | steps after the first success still successful | successful at the end "
             "| PFD mean U_t up to the first success | after it | in failures |", "|---|---|---|---|---|---|---|"]
    for shift, r in ((s, rows[s]) for s in ordered(rows)):
        lines.append(f"| {shift} | {r['successes']} | {fmt(r['success_kept'], 2)} | {fmt(r['final_success'], 2)} "
                     f"| {fmt(r['u_before'], 4)} | {fmt(r['u_after'], 4)} | {fmt(r['u_failures'], 4)} |")
    return "\n".join(lines)


def sets_table(run: dict) -> str:
    header = ["set", "strength", "rollouts", "successes", "failures", "success rate"]
    rows = []
    for name in ("reference", "calibration", "none", *SHIFTED):
        s = run["sets"].get(name)
        if s is None:
            continue
        rate = s["successes"] / s["rollouts"] if s["rollouts"] else float("nan")
        strength = "-" if s["strength"] is None else f"{s['strength']:g}"
        rows.append([{"text": t, "rank_value": None} for t in
                     (name, strength, str(s["rollouts"]), str(s["successes"]), str(s["failures"]), f"{100 * rate:.0f}%")])
    return _table(header, rows, [None] * len(header))


def sigma_table(run: dict) -> str | None:
    info = run.get("sigma_selection", {})
    sweep = info.get("sweep") or {}
    if not sweep:
        return None
    header = ["sigma", "AUROC (none)", "Bal.Acc. (none)", "failures / successes"]
    rows = []
    for sigma, r in sweep.items():
        mark = " (chosen)" if float(sigma) == float(info.get("chosen", math.nan)) else ""
        rows.append([{"text": f"{float(sigma):g}{mark}", "rank_value": None}, _cell(r["auroc"]),
                     _cell(r["balanced_accuracy"]),
                     {"text": f"{r['num_failures']} / {r['num_successes']}", "rank_value": None}])
    return _table(header, rows, [None, True, True, None])


def sweep_rule(info: dict) -> str:
    """What counts as a failure in the sigma sweep (see `Bench.sweep_labels`)."""
    labels = info.get("labels") or {}
    if labels.get("rule") != "deadline":
        return "Failures: the in-distribution rollouts that did not succeed (the env's labels)."
    per_task = ", ".join(f"{t} {d}" for t, d in labels["deadline_inferences"].items())
    return ("The policy succeeded in every in-distribution rollout, so a time budget supplies the failures: a "
            "rollout counts as failed when it has not succeeded by its task's median number of inferences "
            f"over the set's successes ({per_task}), and is scored up to that deadline only.")


def paper_table(results: dict, methods: list[str]) -> str:
    """Our averages per policy beside the paper's own (LIBERO-PRO, pi0.5) -- theirs, clearly labelled."""
    runs = list(results["policies"].items())
    header = ["method"]
    for key, _ in runs:
        header += [f"ours {key} AUROC", "Bal.Acc.", "Det.T."]
    header += ["paper's AUROC", "paper's Bal.Acc.", "paper's Det.T."]
    rows = []
    for method in methods:
        row = [_label(method)]
        for _, run in runs:
            m = run["methods"].get(method)
            if m is None:
                row += [{"text": "n/a", "rank_value": None}] * 3
            else:
                a = m["average"]
                row += [{"text": fmt(a["auroc"]), "rank_value": None},
                        {"text": fmt(a["balanced_accuracy"]), "rank_value": None},
                        {"text": fmt(a["detection_time"], 2), "rank_value": None}]
        p = PAPER["average"].get(method, {})
        row += [{"text": fmt(p.get("auroc")), "rank_value": None},
                {"text": fmt(p.get("balanced_accuracy")), "rank_value": None},
                {"text": fmt(p.get("detection_time"), 2), "rank_value": None}]
        rows.append(row)
    return _table(header, rows, [None] * len(header))


def plain_heading(cfg: dict) -> list[str]:
    """The heading of the paper's metrics: whole episodes are length-free only when every one runs to the limit."""
    what = ("AUROC of U_max, balanced accuracy at the conformal threshold, detection time (% of the episode's "
            "inferences at the first alarm) over whole episodes")
    if cfg.get("fixed_length"):
        return ["### The paper's metrics as they are (every episode runs to the time limit)", "",
                f"{what}: with `--fixed-length` every rollout has the same number of inferences, so these are "
                "free of the length confound; they differ from the matched metrics in pairing failures with the "
                "successes of every task, not of the same task only.", ""]
    return ["### The paper's metrics as they are (confounded by episode length)", "",
            f"{what}: a failure runs to the time limit and so has more inferences to peak on than a success; "
            "compare with the control rows.", ""]


def markdown(results: dict, command: str | None = None) -> str:
    """Every table of a run as one Markdown document."""
    cfg = results["config"]
    methods = list(cfg["methods"])
    out = [f"# pfd-bench results ({cfg['name']})", ""]
    if command:
        out += ["```bash", command, "```", ""]
    out += [
        f"alpha = {cfg['alpha']}, K = {cfg['num_variants']}, window T_w = {cfg['window']}, rank r = {cfg['rank']}, "
        f"max {cfg['max_episode_steps']} env steps per episode; reference / calibration: {cfg['ref_per_task']} / "
        f"{cfg['cal_per_task']} successful in-distribution rollouts per task; {cfg['eval_per_task']} evaluation "
        f"seeds per task and shift; seeds from {cfg['id_seed_base']} (in-distribution pool) and "
        f"{cfg['eval_seed_base']} (evaluation); monitor seed {cfg['monitor_seed']}"
        + ("; **labels by seed parity (a protocol test: the numbers mean nothing)**"
           if cfg["label_rule"] == "seed_parity" else "") + ".",
        "",
        "The headline metrics are length-controlled (docs/method.md item 10): each failure is paired with each "
        "success of the same task and seen over the success's length L only. *matched AUROC*: the share of "
        "pairs in which the failure's windowed maximum over its first L inferences is higher; *matched "
        "Bal.Acc.*: the mean of the matched TPR (pairs in which the failure alarmed within its first L "
        "inferences, at the conformal threshold) and the TNR (successes that never alarmed); *matched Det.T.*: "
        "100 x first alarm / L over detected pairs. Both are 0.5 for any score without information about the "
        "outcome, whatever the episode lengths. "
        "Bold: best, underlined: second (by the shown value); a detection time is in parentheses and left out "
        "of the average when its TPR < 0.4 or TNR < 0.4; n/a: the method does not apply (Sampling and ACE need "
        "a stochastic policy). "
        "The two control rows go through the same window, threshold and metrics: *length* scores a rollout by "
        "its number of inferences, *null* is an i.i.d. score (mean of "
        f"{cfg.get('null_draws', 200)} draws); they are never ranked. A method carries information beyond "
        "episode length only where it beats both.",
        "",
    ]
    for key, run in results["policies"].items():
        sel = run["sigma_selection"]
        out += [f"## {key}", "",
                f"Policy `{run['policy']}` ({run['policy_type']}), suite `{run['suite']}` "
                f"({', '.join(run['tasks'])}); PFD sigma = {run['sigma']:g} ({sel['rule']}).", ""]
        out += ["### Failure detection under shift (length-controlled)", "", main_table(run, methods), "",
                null_ranges(run), ""]
        out += plain_heading(cfg) + [plain_table(run, methods), ""]
        out += ["### 95% bootstrap intervals, and paired p-values of PFD's matched AUROC above each method's", "",
                f"Rollouts resampled with replacement within class (and within task for the matched AUROC), "
                f"{cfg.get('n_boot', 1000)} resamples; the threshold stays fixed. p(PFD > it): one-sided paired "
                "bootstrap p-value on the same resampled rollouts (small: PFD's matched AUROC is higher).", "",
                interval_table(run, methods), ""]
        t = none_table(run, methods)
        if t:
            out += ["### In-distribution (natural failures; sigma is chosen here; not in the averages)", "", t, ""]
        t = false_alarm_table(run, methods)
        if t:
            out += ["### Conformal false alarms on held-out in-distribution successes (at most alpha up to "
                    "sampling error)", "", t, ""]
        t = shift_detection_table(run, methods)
        if t:
            out += ["### The positive control: does u see the shift at the first inference, and the failure?", "",
                    "u at each rollout's first inference only, so episode length plays no part. *shift AUROC*: "
                    "the shifted set's rollouts against the in-distribution `none` set's; *failure AUROC*: the "
                    "shifted set's failures against its successes; pairs within a task in both. 95% bootstrap "
                    "interval in brackets; in parentheses the 2.5-97.5% range of an i.i.d. score through the "
                    "same path. A method can see a shift (first column) without telling which shifted rollouts "
                    "will fail (second).", "", t, ""]
        out += mix_sections(run, methods, cfg.get("baseline_variants"))
        t = after_success_table(run)
        if t:
            out += ["### After success (fixed-length episodes run on to the time limit)", "", t, ""]
        out += ["### Sets", "", sets_table(run), ""]
        t = sigma_table(run)
        if t:
            out += ["### AUROC against sigma (in-distribution set)", "", sweep_rule(sel), "", t, ""]
        out += ablation_sections(run, methods, cfg)
    out += ["## Beside the paper's own numbers", "",
            f"Averages over the shifts. The paper's columns are **theirs** ({PAPER['setting']}), not a run of "
            "this benchmark: another simulator, other tasks, a 3B-parameter policy.", "",
            paper_table(results, methods), ""]
    timing = results.get("timing", {})
    if timing:
        out += [f"Wall time {timing['wall_seconds']:.0f} s with {timing['workers']} worker(s); jobs computed: "
                + ", ".join(f"{k} {v}" for k, v in sorted(timing["jobs_computed"].items())) + ".", ""]
    return "\n".join(out)


def summary_table(results: dict) -> str:
    """The main table(s) only, for the terminal."""
    methods = list(results["config"]["methods"])
    parts = []
    for key, run in results["policies"].items():
        parts += [f"{key} (sigma {run['sigma']:g})", "", main_table(run, methods), ""]
    return "\n".join(parts)
