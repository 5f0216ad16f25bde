"""Markdown tables of the deployment mix and the baseline-relative scores (`pfd_gym.bench.relative`)."""

from __future__ import annotations

import numpy as np

from ..metrics import format_detection_time
from .config import METHOD_LABELS, SHIFTED
from .relative import ORACLE, mix_names
from .tables import false_alarm_table, fmt, with_ci


def ordered(names) -> list[str]:
    """Set names in the tables' order: none, the shifts, each shift's mix, then none+all.

    A results.json read back from disk has its keys sorted, so the order cannot come from the dict.
    """
    canon = ["none", *SHIFTED, *mix_names(["none", *SHIFTED])]
    return sorted(names, key=lambda n: (canon.index(n) if n in canon else len(canon), n))


def _ci(row: dict) -> str:
    return with_ci(row, "matched_auroc")


def _null(row: dict) -> str:
    lo, hi = row.get("matched_auroc_range", [None, None])
    return f"{fmt(row.get('matched_auroc'))} ({fmt(lo)}-{fmt(hi)})"


def _header(names: list[str], sets: dict) -> list[str]:
    out = []
    for n in names:
        d = sets.get(n, {})
        share = d.get("shifted_share")
        extra = f", {100 * share:.0f}% shifted" if share not in (None, 0.0, 1.0) else ""
        out.append(f"{n} ({d.get('rollouts', '?')} rollouts, {d.get('failures', '?')} failures{extra})")
    return out


def _lines(header: list[str]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]


def mix_table(run: dict, methods: list[str]) -> str | None:
    """The paper's scores on the mixes: matched AUROC [95%] and matched Bal.Acc., with the three controls."""
    mix = run.get("deployment_mix")
    if not mix:
        return None
    names = ordered(mix["sets"])
    lines = _lines(["method"] + [f"{h} matched AUROC [95%] / Bal.Acc." for h in _header(names, mix["sets"])])
    for m in [m for m in methods if m in mix["methods"]]:
        rows = mix["methods"][m]["metrics"]
        lines.append(f"| {METHOD_LABELS.get(m, m)} | " + " | ".join(
            f"{_ci(rows[n])} / {fmt(rows[n].get('matched_balanced_accuracy'))}" for n in names) + " |")
    controls = mix["controls"]
    lines.append("| *length* (control) | " + " | ".join(
        f"{fmt(controls['length'][n].get('matched_auroc'))} / "
        f"{fmt(controls['length'][n].get('matched_balanced_accuracy'))}" for n in names) + " |")
    lines.append("| *null* (control), mean (95% range) | " + " | ".join(
        f"{_null(controls['null'][n])} / {fmt(controls['null'][n].get('matched_balanced_accuracy'))}"
        for n in names) + " |")
    lines.append("| *oracle shift* (control: 1 on shifted rollouts) | " + " | ".join(
        f"{_ci(controls[ORACLE][n])} / {fmt(controls[ORACLE][n].get('matched_balanced_accuracy'))}"
        for n in names) + " |")
    return "\n".join(lines)


def mix_pvalues(run: dict, methods: list[str]) -> str | None:
    """Paired bootstrap p-values of "PFD's matched AUROC > X's" on each mix (the paper's U_t of both)."""
    mix = run.get("deployment_mix")
    if not mix or not any("pfd_beats" in mix["methods"].get(m, {}) for m in methods):
        return None
    names = ordered(mix["sets"])
    lines = _lines(["method", *[f"p(PFD > it), {n}" for n in names]])
    for m in [m for m in methods if "pfd_beats" in mix["methods"].get(m, {})]:
        beats = mix["methods"][m]["pfd_beats"]
        lines.append(f"| {METHOD_LABELS.get(m, m)} | " + " | ".join(fmt(beats.get(n)) for n in names) + " |")
    return "\n".join(lines)


def leaders_table(run: dict) -> str | None:
    """The best method against the runner-up on each shifted set and mix, with the paired p-value."""
    rows = (run.get("deployment_mix") or {}).get("leaders")
    if not rows:
        return None
    lines = _lines(["set", "best (matched AUROC)", "runner-up (matched AUROC)", "p(best > runner-up)"])
    for n, r in ((n, rows[n]) for n in ordered(rows)):
        a, b = r["matched_auroc"]
        first, second = METHOD_LABELS.get(r["first"], r["first"]), METHOD_LABELS.get(r["second"], r["second"])
        lines.append(f"| {n} | {first} ({fmt(a)}) | {second} ({fmt(b)}) | {fmt(r['p'])} |")
    return "\n".join(lines)


def _paper_and_main(run: dict, methods: list[str]):
    """(label, the paper score's metrics per set and mix, the main relative variant's) of each method that has both."""
    rel = run["baseline_relative"]
    mix = run.get("deployment_mix") or {"methods": {}}
    for m in [m for m in methods if m in rel["variants"][rel["main"]]]:
        paper = {**run["methods"][m]["metrics"], **mix["methods"].get(m, {}).get("metrics", {})}
        yield METHOD_LABELS.get(m, m), paper, rel["variants"][rel["main"]][m]["metrics"]


def relative_table(run: dict, methods: list[str]) -> str | None:
    """Each method's paper score beside its main baseline-relative score, per shift and mix, with the null range."""
    rel = run.get("baseline_relative")
    if not rel:
        return None
    main = rel["main"]
    names = ordered(rel["sets"])
    lines = _lines(["method", "score"] + _header(names, rel["sets"]))
    for label, paper, rows in _paper_and_main(run, methods):
        lines.append(f"| {label} | the paper's U_t | " + " | ".join(_ci(paper[n]) if n in paper else "-"
                                                                   for n in names) + " |")
        lines.append(f"| {label} | `{main}` | " + " | ".join(_ci(rows[n]) for n in names) + " |")
    lines.append(f"| *null* (control) | `{main}`, mean (95% range) | " + " | ".join(
        _null(rel["null"][n]) for n in names) + " |")
    return "\n".join(lines)


def _alarms(row: dict | None) -> str:
    if not row:
        return "-"
    dt = format_detection_time(row.get("matched_detection_time"), row.get("matched_tpr"), row.get("tnr"))
    return f"{fmt(row.get('matched_balanced_accuracy'))} / {dt}"


def relative_alarms_table(run: dict, methods: list[str]) -> str | None:
    """Matched Bal.Acc. / matched detection time at the conformal threshold, paper's score beside the main variant."""
    rel = run.get("baseline_relative")
    if not rel:
        return None
    main = rel["main"]
    names = [n for n in ordered(rel["sets"]) if n != "none"]  # no failure in distribution: nothing to detect
    lines = _lines(["method", "score"] + _header(names, rel["sets"]))
    for label, paper, rows in _paper_and_main(run, methods):
        lines.append(f"| {label} | the paper's U_t | " + " | ".join(_alarms(paper.get(n)) for n in names) + " |")
        lines.append(f"| {label} | `{main}` | " + " | ".join(_alarms(rows.get(n)) for n in names) + " |")
    return "\n".join(lines)


def share_table(run: dict, methods: list[str], share: str) -> str | None:
    """Every method's matched AUROC [95%] on the mixes weighed to ``share`` shifted, paper's and relative."""
    mix = run.get("deployment_mix")
    if not mix or not any(share in e.get("at_share", {}) for e in mix["methods"].values()):
        return None
    rel = run.get("baseline_relative") or {}
    main = rel.get("main")
    relative = rel.get("variants", {}).get(main, {})
    names = [n for n in ordered(mix["sets"]) if "+" in n]
    lines = _lines(["method", "score", *[f"{n} ({mix['sets'][n].get('failures', '?')} failures)" for n in names]])

    def row(method: str, score: str, cells: dict) -> None:
        lines.append(f"| {method} | {score} | " + " | ".join(_ci(cells[n]) if n in cells else "-" for n in names) + " |")

    for m in [m for m in methods if m in mix["methods"]]:
        row(METHOD_LABELS.get(m, m), "the paper's U_t", mix["methods"][m].get("at_share", {}).get(share, {}))
        if share in relative.get(m, {}).get("at_share", {}):
            row(METHOD_LABELS.get(m, m), f"`{main}`", relative[m]["at_share"][share])
    key = f"matched_auroc_at_{share}"
    for label, null in (("the paper's U_t", mix["controls"]["null"]), (f"`{main}`", rel.get("null"))):
        if null and any(key in null.get(n, {}) for n in names):
            lines.append(f"| *null* (control), mean (95% range) | {label} | " + " | ".join(
                _null({"matched_auroc": null[n].get(key), "matched_auroc_range": null[n].get(f"{key}_range")})
                for n in names) + " |")
    oracle = mix["controls"][ORACLE]
    row("*oracle shift* (control)", "1 on shifted rollouts", {n: oracle[n]["at_share"][share] for n in names
                                                              if share in oracle[n].get("at_share", {})})
    pv = rel.get("pvalues") or {}
    if any(f"vs_paper_rnd_at_{share}" in pv.get(n, {}) for n in names):
        lines.append(f"| p(PFD `{main}` > RND, the paper's U_t) | paired bootstrap | " + " | ".join(
            fmt(pv.get(n, {}).get(f"vs_paper_rnd_at_{share}")) for n in names) + " |")
    return "\n".join(lines)


def shares(run: dict) -> list[str]:
    """The shares a run weighed its mixes to, in its order."""
    mix = run.get("deployment_mix") or {}
    found: list[str] = []
    for entry in mix.get("methods", {}).values():
        found += [k for k in entry.get("at_share", {}) if k not in found]
    return sorted(found, key=float)


def relative_pvalues(run: dict) -> str | None:
    rel = run.get("baseline_relative") or {}
    pv = rel.get("pvalues")
    if not pv:
        return None
    names = ordered(pv)
    keys = [("vs_paper_pfd", "> PFD, the paper's U_t"), ("vs_paper_rnd", "> RND, the paper's U_t"),
            ("vs_relative_rnd", f"> RND, `{rel['main']}`")]
    lines = _lines(["PFD `" + rel["main"] + "`"] + names)
    for key, label in keys:
        if any(key in pv[n] for n in names):
            lines.append(f"| p({label}) | " + " | ".join(fmt(pv[n].get(key)) for n in names) + " |")
    return "\n".join(lines)


def relative_false_alarms(run: dict, methods: list[str]) -> str | None:
    rel = run.get("baseline_relative") or {}
    return false_alarm_table(rel.get("variants", {}).get(rel.get("main"), {}), methods)


def variant_table(run: dict, methods: list[str], order: list[str] | None = None) -> str | None:
    """Every variant: per method the matched AUROC averaged over the shifted sets, and on ``none+all``.

    ``order``: the variants in the run's order (its config's ``baseline_variants``; the main one first).
    """
    rel = run.get("baseline_relative")
    if not rel:
        return None
    shifted = [n for n in ordered(rel["sets"]) if n != "none" and "+" not in n]
    mix = "none+all" if "none+all" in rel["sets"] else next((n for n in ordered(rel["sets"]) if "+" in n), None)
    present = [m for m in methods if m in rel["variants"][rel["main"]]]
    header = ["variant"] + [f"{METHOD_LABELS.get(m, m)} {k}" for m in present
                            for k in ("within shift (avg)", mix or "mix")]
    lines = _lines(header)
    names = [rel["main"], *(v for v in order or [] if v != rel["main"])]
    names = [v for v in names if v in rel["variants"]] + sorted(set(rel["variants"]) - set(names))
    for variant, per_method in ((v, rel["variants"][v]) for v in names):
        cells = []
        for m in present:
            rows = per_method[m]["metrics"]
            vals = [rows[s]["matched_auroc"] for s in shifted if not np.isnan(rows[s]["matched_auroc"])]
            cells += [fmt(float(np.mean(vals)) if vals else None), fmt(rows[mix]["matched_auroc"] if mix else None)]
        lines.append(f"| `{variant}` | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def over_time_table(run: dict) -> str | None:
    """Matched Bal.Acc. at a constant threshold against a time-varying one, and the held-out false alarms."""
    rel = run.get("baseline_relative") or {}
    over = {m: e for m, e in (rel.get("over_time") or {}).items()
            if not any("skipped" in v for v in e.values())}
    if not over:
        return None
    names = ordered(rel["sets"])
    main = rel["main"]
    mix = run.get("deployment_mix") or {"methods": {}}
    lines = _lines(["method", "score", "threshold"] + names + ["held-out false alarms"])
    for m, per_score in over.items():
        label = METHOD_LABELS.get(m, m)
        constant = {
            "paper": ({**run["methods"][m]["metrics"], **mix["methods"].get(m, {}).get("metrics", {})},
                      run["methods"][m].get("false_alarm")),
            "relative": (rel["variants"][main][m]["metrics"], rel["variants"][main][m].get("false_alarm")),
        }
        for score, entry in per_score.items():
            score_label = "the paper's U_t" if score == "paper" else f"`{main}`"
            rows, fa = constant[score]
            lines.append(f"| {label} | {score_label} | constant | " + " | ".join(
                fmt(rows.get(n, {}).get("matched_balanced_accuracy")) for n in names) + f" | {_fa(fa)} |")
            lines.append(f"| {label} | {score_label} | functional band | " + " | ".join(
                fmt(entry["metrics"][n].get("matched_balanced_accuracy")) for n in names)
                + f" | {_fa(entry.get('false_alarm'))} |")
    return "\n".join(lines)


def _fa(fa: dict | None) -> str:
    if not fa:
        return "-"
    return f"{fa['flagged']} / {fa['num_rollouts']} ({fa['low']:.3f}-{fa['high']:.3f})"


def sections(run: dict, methods: list[str], variants: list[str] | None = None) -> list[str]:
    """The Markdown sections of one policy run (empty when the run has neither part).

    ``variants``: the baseline variants in the order the tables list them (the config's).
    """
    out: list[str] = []
    t = mix_table(run, methods)
    if t:
        out += ["### The deployment mix (the `none` set pooled with shifted sets; pairs within a task)", "",
                "The paper's U_t of every method on in-distribution and shifted rollouts together, as a robot in "
                "use meets them; the share of shifted rollouts is in each column's heading. *oracle shift* scores "
                "1 on shifted rollouts and 0 on in-distribution ones: the ceiling of a pure shift detector.", "",
                t, ""]
        t = mix_pvalues(run, methods)
        if t:
            out += ["One-sided paired bootstrap p-values on the same resampled rollouts (small: PFD's matched AUROC "
                    "is higher; near 1: the method's is).", "", t, ""]
        t = leaders_table(run)
        if t:
            out += ["The best method against the runner-up on each set (the paper's U_t of both; one-sided paired "
                    "bootstrap on the same rollouts, small: the lead is beyond sampling error).", "", t, ""]
    for share in shares(run):
        t = share_table(run, methods, share)
        if t:
            out += [f"### The deployment mix weighed to {100 * float(share):g}% shifted rollouts", "",
                    "The same rollouts, each shifted one weighed so that shifted rollouts are "
                    f"{100 * float(share):g}% of the whole (a stream that is mostly familiar; "
                    "`pfd_gym.bench.relative.share_weights`): every (failure, success) pair of a task weighs the "
                    "product of its rollouts' weights. Matched AUROC [95% bootstrap interval]; the null rows are an "
                    "i.i.d. score through the same path.", "", t, ""]
    t = relative_table(run, methods)
    if t:
        rel = run["baseline_relative"]
        out += ["### Baseline-relative scores (u_t against the reference set's successes at the same point)", "",
                f"Main variant `{rel['main']}` (BY:FORM:AGGREGATE, `pfd_gym.baseline`), fitted on the reference set "
                "only; the threshold is calibrated on the calibration set through the same transform. Matched "
                "AUROC [95% bootstrap interval]; the null row is an i.i.d. score through the same baseline, "
                "window and metrics.", "", t, ""]
        for title, table in (("Paired p-values", relative_pvalues(run)),
                             ("Matched Bal.Acc. / detection time at the conformal threshold (detection time: % "
                              "of the paired success's inferences at the first alarm; in parentheses where TPR or "
                              "TNR is below 0.4)", relative_alarms_table(run, methods)),
                             ("Held-out false alarms of the baseline-relative scores",
                              relative_false_alarms(run, methods)),
                             ("Thresholds over time: matched Bal.Acc. at a constant threshold and at a functional "
                              "conformal band (SAFE's; the calibration set split in two halves)", over_time_table(run)),
                             ("Every variant (point estimates of the matched AUROC)", variant_table(run, methods, variants))):
            if table:
                out += [f"#### {title}", "", table, ""]
    return out
