"""The benchmark's figures (PNG): score curves next to frames, AUROC against K and against sigma."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..plotting import pyplot, save_figure
from .config import METHOD_LABELS
from .report import PAPER


def _frames(root: Path, curve: dict) -> np.ndarray | None:
    from .jobs import load_shard

    rollouts = load_shard(root / curve["shard"], [curve["seed"]])
    if not rollouts:
        return None
    frames = rollouts[0].meta.get("frames")
    return None if frames is None or len(frames) == 0 else np.asarray(frames)


def score_curves(results: dict, root: Path, path: Path, frames_per_row: int = 4) -> Path | None:
    """One row per failure: U_t with the threshold and the first crossing, then frames of the episode."""
    rows = [(key, c) for key, run in results["policies"].items() for c in run.get("curves", [])]
    if not rows:
        return None
    plt = pyplot()
    fig = plt.figure(figsize=(3.2 + 1.5 * frames_per_row, 2.1 * len(rows)), dpi=120)
    grid = fig.add_gridspec(len(rows), 1 + frames_per_row, width_ratios=[2.6] + [1] * frames_per_row)
    for i, (key, c) in enumerate(rows):
        trace = np.asarray(c["trace"])
        t = np.arange(1, len(trace) + 1)
        ax = fig.add_subplot(grid[i, 0])
        ax.plot(t, trace, color="C0", lw=1.5, label="U_t (PFD)")
        ax.axhline(c["threshold"], color="C3", ls="--", lw=1, label="threshold")
        if c["first_alarm"] is not None:
            ax.axvline(c["first_alarm"], color="C3", lw=0.8, alpha=0.6)
            ax.plot([c["first_alarm"]], [trace[c["first_alarm"] - 1]], "o", color="C3", ms=5, label="first alarm")
        ax.set_title(f"{key}: {c['task']} [{c['shift']}] seed {c['seed']}", fontsize=7)
        ax.set_xlabel("inference t", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-2, 3))
        ax.yaxis.get_offset_text().set_fontsize(6)
        if i == 0:
            ax.legend(fontsize=6, loc="upper left")
        frames = _frames(root, c)
        if frames is None:
            continue
        T = len(frames)
        picks = {1, T}
        if c["first_alarm"] is not None:
            picks.add(int(c["first_alarm"]))
        for x in np.linspace(1, T, frames_per_row + 2).round().astype(int)[1:-1]:
            if len(picks) < min(frames_per_row, T):
                picks.add(int(x))
        for j, tt in enumerate(sorted(picks)[:frames_per_row]):
            fa = fig.add_subplot(grid[i, 1 + j])
            fa.imshow(frames[tt - 1])
            alarm = c["first_alarm"] is not None and tt == c["first_alarm"]
            fa.set_title(f"t={tt}" + (" (alarm)" if alarm else ""), fontsize=7, color="C3" if alarm else "black")
            fa.axis("off")
    return save_figure(fig, path)


def k_ablation(results: dict, path: Path) -> Path | None:
    runs = [(key, run) for key, run in results["policies"].items() if any(run.get("k_ablation", {}).values())]
    if not runs:
        return None
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(4.6, 3.2), dpi=120)
    for i, (key, run) in enumerate(runs):
        for j, (method, per_k) in enumerate(run["k_ablation"].items()):
            ks = sorted(int(k) for k in per_k)
            ax.plot(ks, [per_k[str(k)]["average"]["matched_auroc"] for k in ks], marker="o", color=f"C{2 * i + j}",
                    label=f"{METHOD_LABELS[method]} ({key}), matched AUROC")
    paper = PAPER["k_ablation"]["pfd"]
    ks = sorted(int(k) for k in paper)
    ax.plot(ks, [paper[str(k)] for k in ks], ls="--", color="gray", marker="x", label="PFD (paper's AUROC, LIBERO-PRO)")
    ax.set_xlabel("K (variants / samples)")
    ax.set_ylabel("AUROC (average over shifts)")
    ax.axhline(0.5, color="black", lw=0.6, alpha=0.5)
    ax.set_xticks(sorted(set(ks) | {int(k) for _, run in runs for per_k in run["k_ablation"].values() for k in per_k}))
    ax.legend(fontsize=6)
    ax.grid(alpha=0.3)
    return save_figure(fig, path)


def sigma_sweep(results: dict, path: Path) -> Path | None:
    runs = [(key, run) for key, run in results["policies"].items()
            if run["sigma_selection"].get("sweep") or run.get("sigma_sensitivity")]
    if not runs:
        return None
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.2, 3.4), dpi=120)
    ticks: set[float] = set()
    for i, (key, run) in enumerate(runs):
        sel = run["sigma_selection"]
        ticks.update(float(s) for s in [*sel.get("sweep", {}), *(run.get("sigma_sensitivity") or {})])
        if sel.get("sweep"):
            sig = [float(s) for s in sel["sweep"]]
            auc = [r["auroc"] for r in sel["sweep"].values()]
            labels = sel.get("labels") or {"rule": "env", **sel.get("set", {})}
            why = "time-budget failures" if labels.get("rule") == "deadline" else "failures"
            role = "chooses sigma" if str(sel.get("rule", "")).startswith("argmax") else "the paper's rule; not used"
            ax.plot(sig, auc, marker="o", color=f"C{i}",
                    label=f"{key}: in-distribution ({labels.get('failures', '?')} {why}; {role})")
        sens = run.get("sigma_sensitivity")
        if sens:
            ax.plot([float(s) for s in sens], [v["average"]["matched_auroc"] for v in sens.values()], ls="--",
                    marker=".", color=f"C{i}", alpha=0.7, label=f"{key}: shifted sets, matched (sensitivity only)")
        used = float(run["sigma"])
        ax.axvline(used, color=f"C{i}", lw=0.8, alpha=0.5)
    ax.axhline(0.5, color="black", lw=0.6, alpha=0.5, label="an uninformative score (0.5)")
    ax.set_xscale("log")
    # the grid's own values as the ticks: the log axis' minor labels (2x10^-2, 3x10^-2, ...) overlap
    ax.set_xticks(sorted(ticks), [f"{t:g}" for t in sorted(ticks)])
    ax.xaxis.set_minor_formatter(plt.NullFormatter())
    ax.set_xlabel("sigma")
    ax.set_ylabel("AUROC")
    ax.set_title("PFD AUROC against sigma (vertical line: the sigma used)", fontsize=8)
    ax.legend(fontsize=6)
    ax.grid(alpha=0.3)
    return save_figure(fig, path)


def mix_shares(results: dict, path: Path, mix: str = "none+all") -> Path | None:
    """Matched AUROC in ``mix`` against the share of shifted rollouts: the sets' own and each weighed one."""
    runs = [(key, run) for key, run in results["policies"].items()
            if mix in ((run.get("deployment_mix") or {}).get("sets") or {})
            and any(e.get("at_share") for e in run["deployment_mix"]["methods"].values())]
    if not runs:
        return None
    plt = pyplot()
    fig, axes = plt.subplots(1, len(runs), figsize=(4.6 * len(runs), 4.4), dpi=120, squeeze=False)
    for ax, (key, run) in zip(axes[0], runs):
        dm, rel = run["deployment_mix"], run.get("baseline_relative") or {}
        own = dm["sets"][mix]["shifted_share"]

        def at(at_share: dict) -> dict[float, float]:
            return {float(share): rows[mix]["matched_auroc"] for share, rows in at_share.items() if mix in rows}

        colors = {m: f"C{i}" for i, m in enumerate(dict.fromkeys([*METHOD_LABELS, *dm["methods"]]))}  # every panel
        lines = [(METHOD_LABELS.get(m, m), e["metrics"][mix]["matched_auroc"], at(e.get("at_share", {})), colors[m], "-")
                 for m, e in dm["methods"].items()]
        main = rel.get("variants", {}).get(rel.get("main"), {}).get("pfd")
        if main and main.get("at_share"):
            lines.append((f"PFD, {rel['main']}", main["metrics"][mix]["matched_auroc"], at(main["at_share"]),
                          colors.get("pfd", "C0"), "--"))
        oracle = dm["controls"]["oracle_shift"][mix]
        lines.append(("oracle shift (control)", oracle["matched_auroc"],
                      {float(share): r["matched_auroc"] for share, r in oracle.get("at_share", {}).items()}, "gray", ":"))
        for label, value, by_share, color, ls in lines:
            xs = sorted({own: value, **by_share}.items())
            ax.plot([x for x, _ in xs], [y for _, y in xs], marker="o", ls=ls, color=color, label=label)
        ax.axhline(0.5, color="black", lw=0.6, alpha=0.5)
        ax.axvline(own, color="black", lw=0.6, alpha=0.3)
        ax.set_xlabel(f"shifted share of {mix} (thin line: the sets' own)")
        ax.set_ylabel("matched AUROC")
        ax.set_title(key, fontsize=8)
        ax.grid(alpha=0.3)
        # below the panel: inside it the legend covered the curves it names
        ax.legend(fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=2, frameon=False)
    return save_figure(fig, path)


def make_all(results: dict, root: Path, out_dir: Path, prefix: str = "bench_") -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    made = [
        score_curves(results, root, out_dir / f"{prefix}score_curves.png"),
        k_ablation(results, out_dir / f"{prefix}k_ablation.png"),
        sigma_sweep(results, out_dir / f"{prefix}sigma.png"),
        mix_shares(results, out_dir / f"{prefix}mix_shares.png"),
    ]
    return [p for p in made if p is not None]
