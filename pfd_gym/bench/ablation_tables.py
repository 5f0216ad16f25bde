"""The ablation sections of results.md: one table per setting varied on the main tables' rollouts.

K, sigma (sensitivity only), target sets, reductions, aggregations and the
perturbation family; each row a setting with its matched AUROC, 95% bootstrap
interval and paired p-value against the main setting
(`pfd_gym.bench.ablations` computes them), then the control rows.
"""

from __future__ import annotations

import re
from typing import Any

from .config import METHOD_LABELS
from .tables import CONTROL_LABELS, fmt, with_ci


def k_table(run: dict) -> str | None:
    """The K ablation: PFD and Sampling against K (length-controlled, same sigma and recordings)."""
    ks = run.get("k_ablation") or {}
    if not any(ks.values()):
        return None
    rows = [(f"{METHOD_LABELS.get(m, m)}, K={k}" + _main(entry), entry, False)
            for m, per_k in ks.items() for k, entry in sorted(per_k.items(), key=lambda kv: int(kv[0]))]
    return _ablation_table(run, rows + _control_rows(run.get("controls", {})))


def sensitivity_table(run: dict) -> str | None:
    """PFD at every sigma of the grid on the shifted sets (length-controlled; reported, never used to choose)."""
    sens = run.get("sigma_sensitivity")
    if not sens:
        return None
    rows = [(f"PFD, sigma={float(s):g}" + _main(entry), entry, False)
            for s, entry in sorted(sens.items(), key=lambda kv: float(kv[0]))]
    return _ablation_table(run, rows + _control_rows(run.get("controls", {})))


def _ablation_table(run: dict, rows: list[tuple[str, dict, bool]], extra: tuple[str, Any] | None = None,
                    p_label: str = "p(> main)") -> str:
    """Rows = settings: per shift its matched AUROC with the 95% bootstrap interval and a paired p-value.

    ``rows``: (label, entry, is_control); an entry holds ``metrics`` per shift,
    ``average`` and, unless it is the main setting or a control,
    ``pvalue_vs_main`` per shift.  A control has no bootstrap interval: the
    *length* row shows its value, the *null* row its mean over the draws and,
    in brackets, the 2.5 / 97.5 percentiles across draws.  ``extra``: (header,
    function of the entry) for one more column after the label.
    """
    shifts = [s for s in run["shifts"] if any(s in e["metrics"] for _, e, _ in rows)]
    header = ["setting"] + ([extra[0]] if extra else [])
    header += [f"{s} {k}" for s in shifts for k in ("matched AUROC [95%]", p_label)] + ["Avg matched AUROC"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for label, entry, control in rows:
        cells = [label] + ([extra[1](entry)] if extra else [])
        for s in shifts:
            r = entry["metrics"].get(s, {})
            if not control:
                cell = with_ci(r, "matched_auroc")
            elif "matched_auroc_range" in r:
                cell = with_ci(r, "matched_auroc", "_range")
            else:
                cell = fmt(r.get("matched_auroc"))
            p = (entry.get("pvalue_vs_main") or {}).get(s)
            cells += [cell, "" if p is None else fmt(p)]
        cells.append(fmt(entry.get("average", {}).get("matched_auroc")))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _control_rows(controls: dict, suffix: str = "") -> list[tuple[str, dict, bool]]:
    return [(CONTROL_LABELS.get(name, name) + suffix, c, True) for name, c in controls.items()]


def _main(entry: dict) -> str:
    return " (main)" if entry.get("pvalue_vs_main") is None else ""


def _setting_rows(ablation: dict, methods: list[str], label) -> list[tuple[str, dict, bool]]:
    """One row per (method, setting) of a ``{setting: {method: entry}}`` ablation, methods in table order."""
    return [(label(m, setting) + _main(per_method[m]), per_method[m], False)
            for m in methods for setting, per_method in ablation.items() if m in per_method]


def layer_summary(names: list[str]) -> str:
    """Module names with their layer indices folded: ``a.layers.{1-3}.mlp.fc2, b.layers.{0}.linear2``."""
    groups: dict[str, list[int]] = {}
    for name in names:
        match = re.search(r"\.(\d+)\.", name)
        key = name if not match else name[:match.start()] + ".{}." + name[match.end():]
        groups.setdefault(key, []).extend([int(match.group(1))] if match else [])
    parts = []
    for key, idx in groups.items():
        if not idx:
            parts.append(f"`{key}`")
            continue
        idx = sorted(set(idx))
        text = f"{idx[0]}-{idx[-1]}" if len(idx) > 2 and idx == list(range(idx[0], idx[-1] + 1)) else \
            ",".join(map(str, idx))
        parts.append("`" + key.replace("{}", "{" + text + "}") + "`")
    return ", ".join(parts)


def target_table(run: dict, methods: list[str]) -> str | None:
    """The target ablation: PFD (and activation noise) with each named target set, same sigma and recordings."""
    ablation = run.get("target_ablation")
    if not ablation:
        return None
    rows = _setting_rows(ablation, methods, lambda m, t: f"{METHOD_LABELS.get(m, m)}, {t}")
    rows += _control_rows(run.get("controls", {}))
    table = _ablation_table(run, rows, ("layers", lambda e: str(len(e["targets"])) if "targets" in e else ""))
    sets = {t: next(iter(per.values()))["targets"] for t, per in ablation.items()}
    return table + "\n\n" + "; ".join(f"{t}: {layer_summary(names)}" for t, names in sets.items()) + "."


def reduce_table(run: dict, methods: list[str]) -> str | None:
    """The reduction ablation: the variance-based methods with each reduction of their K chunks' variance."""
    ablation = run.get("reduce_ablation")
    if not ablation:
        return None
    rows = _setting_rows(ablation, methods, lambda m, r: f"{METHOD_LABELS.get(m, m)}, reduce={r}")
    table = _ablation_table(run, rows + _control_rows(run.get("controls", {})),
                            ("rank correlation of u_t with the main's", lambda e: fmt(e.get("rank_correlation_vs_main"))
                             if "rank_correlation_vs_main" in e else ""))
    spreads = [(m, e["action_spread"]) for per in ablation.values() for m, e in per.items() if e.get("action_spread")]
    if spreads:
        table += "\n\nAction spread per dimension on the reference set (what `normalized` divides by): " + "; ".join(
            f"{METHOD_LABELS.get(m, m)} " + ", ".join(f"{x:.3f}" for x in spread) for m, spread in spreads) + "."
    return table


def aggregate_table(run: dict, methods: list[str]) -> str | None:
    """The aggregation ablation: every method and both controls under each aggregation of u_t over the window."""
    ablation = run.get("aggregate_ablation")
    if not ablation:
        return None
    per_setting = {agg: entry["methods"] for agg, entry in ablation.items()}
    rows = _setting_rows(per_setting, methods, lambda m, a: f"{METHOD_LABELS.get(m, m)}, {a}")
    for agg, entry in ablation.items():
        rows += _control_rows(entry["controls"], f", {agg}")
    return _ablation_table(run, rows)


def family_table(run: dict) -> str | None:
    """The perturbation families: the two perturbation families on the same rollouts, with p(PFD > activation noise)."""
    if "activation_noise" not in run["methods"]:
        return None
    beats = run.get("pfd_beats", {}).get("activation_noise", {})
    rows = []
    for m, what in (("pfd", "low-rank weights"), ("activation_noise", "activation noise")):
        entry = run["methods"][m]
        sigma = entry["spec"].get("sigma")
        rows.append((f"{METHOD_LABELS[m]} ({what}, sigma {sigma:g})",
                     {**entry, "pvalue_vs_main": beats if m == "activation_noise" else None}, False))
    rows += _control_rows(run.get("controls", {}))
    return _ablation_table(run, rows, p_label="p(PFD > it)")


def learned_table(run: dict) -> str | None:
    """The learned detector with other inputs: per shift as the other ablations, then its matched AUROC on the mixes."""
    ablation = run.get("learned_inputs")
    if not ablation or "learned" not in run.get("methods", {}):
        return None
    rows = [(f"Learned, {x}" + _main(per["learned"]), per["learned"], False) for x, per in ablation.items()]
    table = _ablation_table(run, rows + _control_rows(run.get("controls", {})))
    mix = (run.get("deployment_mix") or {}).get("methods", {}).get("learned")
    if not mix:
        return table
    names = list(mix["metrics"])
    lines = ["| inputs | " + " | ".join(f"{n} matched AUROC [95%]" for n in names) + " |",
             "|" + "---|" * (len(names) + 1)]
    for x, per in ablation.items():
        rows_mix = per["learned"].get("mix", {})
        lines.append(f"| {x}{_main(per['learned'])} | "
                     + " | ".join(with_ci(rows_mix.get(n, {}), "matched_auroc") for n in names) + " |")
    return table + "\n\nOn the deployment mixes:\n\n" + "\n".join(lines)


def folds_table(run: dict) -> str | None:
    """Which tasks trained the learned detector that scored each held-out task."""
    folds = run.get("methods", {}).get("learned", {}).get("folds")
    if not folds:
        return None
    lines = ["| held-out task (scored) | trained on | training rollouts (failures) | training inferences "
             "| training AUROC (in-sample, per inference) | rollouts scored |", "|---|---|---|---|---|---|"]
    for task, f in folds.items():
        lines.append(f"| {task} | {', '.join(f['train_tasks'])} | {f['train_rollouts']} ({f['train_failures']}) "
                     f"| {f['train_inferences']} | {fmt(f.get('train_auroc'))} | {f['scored_rollouts']} |")
    return "\n".join(lines)


def ablation_sections(run: dict, methods: list[str], cfg: dict) -> list[str]:
    """The Markdown of every ablation section a run has (none for a run without them)."""
    note = ("Shifted sets only, on the rollouts of the main tables. Matched AUROC with its 95% bootstrap interval "
            f"({cfg.get('n_boot', 1000)} resamples); p(> main): one-sided paired bootstrap p-value of this "
            "setting's matched AUROC above the main setting's, same method (small: this setting is higher); "
            "(main): the setting of the main tables. Control rows: *length* as in the main table, *null* its "
            "mean over the draws with the 2.5-97.5% range across draws in brackets; never ranked.")
    family = ("Both monitors at the same K with the same generation noise on the same recorded inferences; "
              "their sigmas are different scales (PFD: of the low-rank weight path; activation noise: relative "
              "to each token's activation RMS). p(PFD > it): one-sided paired bootstrap p-value of PFD's matched "
              "AUROC above activation noise's (small: PFD's is higher). Control rows as in the main table; "
              "*null* with the 2.5-97.5% range of its draws in brackets.")
    sections = [
        ("### Sensitivity: PFD against sigma on the shifted sets (reported, never used to choose sigma)",
         note + " (main): the sigma of the main tables.", sensitivity_table(run)),
        ("### How many variants: K (same sigma, same recordings)",
         note + " (main): the K of the main tables. Cost per inference grows about linearly with K "
         "(docs/engine.md, \"Cost: the overhead benchmark\").", k_table(run)),
        ("### Where to perturb: other target sets (same sigma, same recordings)",
         note + " Target sets are the policy type's (`pfd_gym.perturb.policy_types`); layers: the number "
         "of nn.Linear modules perturbed.", target_table(run, methods)),
        ("### What to compare: reductions of the variants' variance (same recordings)", note,
         reduce_table(run, methods)),
        ("### How to aggregate over time: U_t under other aggregations (from the stored raw scores)",
         note + " The controls go through each aggregation too.", aggregate_table(run, methods)),
        ("### The perturbation family: low-rank weights (PFD) against activation noise (same rollouts)", family,
         family_table(run)),
        ("### The learned detector: one held-out task at a time (it needs failure labels)",
         "Leave one task out (`pfd_gym.bench.crosstask`): every rollout of a task is scored by a detector trained "
         "on the labelled rollouts of the other tasks only (all sets and shifts), never on its own task's.",
         folds_table(run)),
        ("### The learned detector's inputs (same folds, same rollouts)", note, learned_table(run)),
    ]
    out = []
    for heading, intro, table in sections:
        if table:
            out += [heading, "", intro, "", table, ""]
    return out
