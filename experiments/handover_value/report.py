"""The study's Markdown report and plot, from `stages.measure`'s result."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

REPORT_FILE = "handover_value.md"
PLOT_FILE = "handover_value.png"
RESULT_FILE = "handover_value.json"


def _range(s: dict[str, float], digits: int = 1) -> str:
    return f"{s['mean']:.{digits}f} [{s['lo']:.0f}, {s['hi']:.0f}]"


def report(result: dict[str, Any]) -> str:
    """The Markdown report of `measure`'s result."""
    cfg = result["config"]
    pa = result["policy_alone"]
    n = result["episodes"]
    unc = result["uncertainty"]
    cal = result["calibration"]
    lines = [
        f"# Hand-over value: `{cfg['policy']}` on {', '.join(cfg['tasks'])}, shift `{cfg['shift']}`",
        "",
        f"{n} episodes ({cfg['episodes_per_task']} per task, seeds from {cfg['first_seed']}), at most "
        f"{result['scene']['max_episode_steps']} steps. Policy alone: {pa['successes']} successes, "
        f"**{pa['failures']} failures**, of which {result['rescuable_failures']} succeed after a hand-over at some "
        f"inference (the most any strategy can avoid; {result['rescuable_failures_at_first_frame']} when handed over "
        f"at frame 1).",
        "",
    ]
    if cal["source"] == "calibrated here":
        lines.append(
            f"Threshold {result['threshold']:.6g}: split conformal at alpha {cal['alpha']} on the U_max of the "
            f"{cal['successes']} successful of {cal['episodes']} in-distribution episodes "
            f"({cal['episodes_per_task']} per task, seeds from {cal['first_seed']})."
        )
    else:
        lines.append(f"Threshold {result['threshold']:.6g} ({cal['source']}).")
    lines += [
        "",
        f"Budget: **{result['budget']} hand-overs** (the uncertainty strategy's count); each random strategy makes "
        f"exactly as many, {result['draws']} seeded draws (seed {result['draw_seed']}), mean [2.5%, 97.5%].",
        "",
        "| strategy | hand-overs | failures avoided | successes lost | successes (of "
        f"{n}) | expert frames | expert frames / hand-over |",
        "|---|---|---|---|---|---|---|",
        f"| policy alone | 0 | - | - | {pa['successes']} | 0 | - |",
    ]
    per = unc["expert_frames"] / unc["handovers"] if unc["handovers"] else math.nan
    lines.append(
        f"| uncertainty (first alarm) | {unc['handovers']} | {unc['failures_avoided']} | {unc['successes_lost']} | "
        f"{unc['successes']} | {unc['expert_frames']} | {per:.1f} |"
    )
    for name, label in (("random-episode", "random episodes, uniform time"),
                        ("random-rate", "random alarm, constant rate")):
        r = result[name]
        per = r["expert_frames"]["mean"] / result["budget"] if result["budget"] else math.nan
        lines.append(
            f"| {label} | {result['budget']} | {_range(r['failures_avoided'])} | {_range(r['successes_lost'])} | "
            f"{_range(r['successes'])} | {_range(r['expert_frames'], 0)} | {per:.1f} |"
        )
    lines += [""]
    for name in ("random-episode", "random-rate"):
        p = result[name]["p_at_least_uncertainty"]
        lines.append(
            f"- `{name}`: P(random avoids at least as many failures as uncertainty) = {p['failures_avoided']:.3f}; "
            f"P(at least as many net, avoided minus lost) = {p['net']:.3f}"
            + (f"; alarm rate {result[name]['alarm_rate']:.4f} per inference" if "alarm_rate" in result[name] else "")
            + "."
        )
    lines += [
        "",
        "Per episode (uncertainty strategy; rescue rate: the share of its possible hand-over inferences after "
        "which the expert succeeds):",
        "",
        "| task | seed | frames | policy alone | U_max | first alarm | hand-over frame | after hand-over | "
        "expert frames | rescue rate |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["per_episode"]:
        lines.append(
            f"| {r['task']} | {r['seed']} | {r['frames']} | {'success' if r['policy_success'] else 'failure'} | "
            f"{r['u_max']:.4g} | {r['first_alarm'] or '-'} | {r['handover_frame'] or '-'} | "
            f"{'success' if r['success_after'] else 'failure'} | {r['expert_frames']} | {r['rescue_rate']:.2f} |"
        )
    s = result["seconds"]
    lines += [
        "",
        f"Env steps simulated: {result['env_steps']:,}. Seconds: "
        + ", ".join(f"{k} {v}" for k, v in s.items())
        + " (a reused stage counts its loading time).",
        "",
    ]
    return "\n".join(lines)


def plot_curves(result: dict[str, Any], path: str | Path) -> Path:
    """Failures avoided and expert frames against the number of hand-overs."""
    from pfd_gym.plotting import pyplot, save_figure

    plt = pyplot()
    curves = result["curves"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, key, label in ((axes[0], "failures_avoided", "failures avoided"), (axes[1], "expert_frames", "expert frames")):
        for name, color in (("random-episode", "tab:gray"), ("random-rate", "tab:orange")):
            pts = curves[name]
            m = [p["handovers"] for p in pts]  # the budget (every draw makes exactly that many)
            ax.plot(m, [p[key]["mean"] for p in pts], color=color, label=f"{name} (mean, 95% range)")
            ax.fill_between(m, [p[key]["lo"] for p in pts], [p[key]["hi"] for p in pts], color=color, alpha=0.2)
        unc = sorted(curves["uncertainty"], key=lambda p: (p["handovers"], p[key]))
        ax.plot([p["handovers"] for p in unc], [p[key] for p in unc], "o", ms=3, color="tab:blue",
                label="uncertainty, every threshold")
        u = result["uncertainty"]
        ax.plot([u["handovers"]], [u[key]], "*", ms=14, color="tab:red", label="uncertainty, calibrated threshold")
        if key == "failures_avoided":
            ax.axhline(result["rescuable_failures"], ls="--", color="k", lw=0.8, label="rescuable failures")
        ax.set_xlabel("hand-overs")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="upper left")
    cfg = result["config"]
    fig.suptitle(f"{cfg['policy']}, shift {cfg['shift']}: {result['episodes']} episodes, "
                 f"{result['policy_alone']['failures']} failures of the policy alone", fontsize=10)
    return save_figure(fig, path, dpi=120)
