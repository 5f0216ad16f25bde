"""Policy against policy: the length-controlled metrics of several benchmark runs side by side.

Does PFD's matched AUROC grow with the policy's size and breadth?  Each run's
``results.json`` (written by ``pfd-bench``) holds, per policy, the matched
AUROC of every method with its bootstrap interval and the *null* control's
range; this module puts them in one table per question,
beside what each policy is (parameters, tasks and demonstrations, from the
checkpoint's ``training.json``).  Nothing is recomputed: two runs on
different rollouts are compared by their intervals, not by a paired test.

    python -m pfd_gym.bench.compare docs/bench/full_results.json ~/.cache/pfd_gym/bench/smolvla_mw10_on_mw4/results.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from .config import ALL_METHODS, METHOD_LABELS
from .tables import CONTROL_LABELS
from .tables import fmt as _fmt
from .tables import with_ci as _with_ci


def load_runs(paths: list[str | Path], policies: list[str] | None = None) -> list[dict]:
    """Every policy run of the given ``results.json`` files, in order (``policies``: keep these names only)."""
    runs = []
    for path in paths:
        results = json.loads(Path(path).read_text())
        for run in results["policies"].values():
            if policies is None or run["policy"] in policies:
                runs.append({**run, "_eval_per_task": results["config"]["eval_per_task"], "_source": str(path)})
    if not runs:
        raise ValueError(f"no policy runs {'named ' + ', '.join(policies) + ' ' if policies else ''}in {paths}")
    return runs


def describe(policy: str) -> dict[str, Any]:
    """Parameters and training data of a policy from its checkpoint's ``training.json`` (empty if it has none)."""
    from ..policies.checkpoints import training_record

    try:
        record = training_record(policy)
    except ValueError:
        return {}
    data = record.get("dataset", {})
    out = {"parameters": record.get("parameters")}
    if data:
        out["data"] = f"{data.get('name', '?')}: {len(data.get('tasks', []))} tasks, {data.get('episodes', '?')} demos"
    return out


def _shifts(runs: list[dict]) -> list[str]:
    return [s for s in runs[0]["shifts"] if all(s in r["shifts"] for r in runs)]


def _successes(run: dict, shift: str) -> str:
    s = run["sets"][shift]
    return f"{s['successes']} / {s['failures']}"


def policy_table(runs: list[dict], method: str = "pfd") -> str:
    """One row per policy: what it is, and ``method``'s matched AUROC [95%] per shift, the null range beside it."""
    shifts = _shifts(runs)
    header = ["policy", "parameters", "training data", "eval seeds / task"]
    for s in shifts:
        header += [f"{s} successes / failures", f"{s} matched AUROC [95%]", f"{s} null range"]
    header.append("avg matched AUROC")
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for run in runs:
        info = describe(run["policy"])
        params = info.get("parameters")
        cells = [f"`{run['policy']}`", f"{params / 1e6:.2f} M" if params else "-", info.get("data", "-"),
                 str(run["_eval_per_task"])]
        m = run["methods"][method]
        null = run.get("controls", {}).get("null", {}).get("metrics", {})
        for s in shifts:
            lo, hi = null.get(s, {}).get("matched_auroc_range", [None, None])
            cells += [_successes(run, s), _with_ci(m["metrics"][s], "matched_auroc"), f"{_fmt(lo)}-{_fmt(hi)}"]
        cells.append(_fmt(m["average"]["matched_auroc"]))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def method_table(runs: list[dict]) -> str:
    """Every method and both controls of every run: matched AUROC [95%] per shift and the average."""
    shifts = _shifts(runs)
    header = ["policy", "method"] + [f"{s} matched AUROC [95%]" for s in shifts] + ["avg"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for run in runs:
        for name in [m for m in ALL_METHODS if m in run["methods"]]:
            m = run["methods"][name]
            cells = [_with_ci(m["metrics"][s], "matched_auroc") for s in shifts]
            lines.append(f"| `{run['policy']}` | {METHOD_LABELS.get(name, name)} | " + " | ".join(cells)
                         + f" | {_fmt(m['average']['matched_auroc'])} |")
        for name, c in run.get("controls", {}).items():
            cells = []
            for s in shifts:
                r = c["metrics"][s]
                lo, hi = r.get("matched_auroc_range", [None, None])
                cells.append(_fmt(r["matched_auroc"]) + (f" ({_fmt(lo)}-{_fmt(hi)})" if lo is not None else ""))
            lines.append(f"| `{run['policy']}` | {CONTROL_LABELS.get(name, name)} | " + " | ".join(cells)
                         + f" | {_fmt(c['average']['matched_auroc'])} |")
    return "\n".join(lines)


def plot(runs: list[dict], path: Path) -> Path:
    """Matched AUROC with its 95% interval, per shift, method and policy; each policy's null range shaded in its colour."""
    from ..plotting import pyplot, save_figure

    plt = pyplot()
    shifts = _shifts(runs)
    methods = [m for m in ALL_METHODS if any(m in r["methods"] for r in runs)]
    fig, axes = plt.subplots(1, len(shifts), figsize=(4.2 * len(shifts), 3.6), sharey=True, squeeze=False)
    width = 0.8 / len(runs)
    for ax, s in zip(axes[0], shifts):
        for i, run in enumerate(runs):
            xs = [j - 0.4 + width * (i + 0.5) for j in range(len(methods))]
            lo, hi = run.get("controls", {}).get("null", {}).get("metrics", {}).get(s, {}).get(
                "matched_auroc_range", [None, None])
            if lo is not None:
                ax.fill_between([xs[0] - width / 2, xs[-1] + width / 2], lo, hi, color=f"C{i}", alpha=0.12, lw=0)
            for x, m in zip(xs, methods):
                r = run["methods"].get(m, {}).get("metrics", {}).get(s)
                if r is None or r.get("matched_auroc") is None:
                    continue
                v, (a, b) = r["matched_auroc"], r["matched_auroc_ci"]
                ax.errorbar(x, v, yerr=[[v - a], [b - v]], fmt="o", color=f"C{i}", capsize=3,
                            label=run["policy"] if (s == shifts[0] and m == methods[0]) else None)
        ax.axhline(0.5, color="k", lw=0.8, ls=":")
        ax.set_xticks(range(len(methods)), [METHOD_LABELS.get(m, m) for m in methods], rotation=30)
        ax.set_title(f"{s}: matched AUROC [95%]")
    axes[0][0].set_ylabel("matched AUROC")
    fig.suptitle("shaded: each policy's null-control 95% range; dotted: 0.5 (no information)", fontsize=9)
    axes[0][0].legend(loc="upper left", fontsize=8)
    return save_figure(fig, path)


def markdown(runs: list[dict], method: str = "pfd") -> str:
    sources = sorted({r["_source"] for r in runs})
    return "\n".join([
        f"{METHOD_LABELS.get(method, method)}'s length-controlled AUROC by policy (from {', '.join(sources)}):", "",
        policy_table(runs, method), "",
        "Every method, and the controls (*null*: mean of its draws, its 95% range in parentheses):", "",
        method_table(runs), "",
    ])


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m pfd_gym.bench.compare", description=__doc__.split("\n\n")[0])
    p.add_argument("results", nargs="+", type=Path, help="results.json files of pfd-bench runs")
    p.add_argument("--policies", type=lambda t: [x for x in t.split(",") if x],
                   help="comma-separated policy names to keep (default: every policy of every file)")
    p.add_argument("--method", default="pfd", help="the method of the first table (default pfd)")
    p.add_argument("--out", type=Path, help="also write the tables to this Markdown file")
    p.add_argument("--plot", type=Path, help="also draw every method's matched AUROC per policy to this PNG")
    args = p.parse_args(argv)
    runs = load_runs(args.results, args.policies)
    text = markdown(runs, args.method)
    print(text)
    if args.out:
        args.out.write_text(text)
    if args.plot:
        print(f"figure: {plot(runs, args.plot)}")


if __name__ == "__main__":
    main()
