"""Over time: is the running mean what the baseline-relative log-ratio should be aggregated with?

    python experiments/fused_score/aggregation.py --full --policies smolvla_mw4 --fixed-length \
        --out ~/.cache/pfd_gym/bench/full_fixed_smolvla

The same stored scores as fused_score.py. For PFD, Sampling and RND relative to the reference successes at
the same inference index (`index:log_ratio`), the matched AUROC [95% interval] of each set and mix under
aggregations of x_t = the log-ratio: the running mean (the main variant), CUSUM S_t = max(0, S_{t-1} + x_t
- k) for k = 0, 0.5 and 1 standard deviation of the calibration set's x, an exponentially weighted mean
(lambda 0.1 and 0.3), and x_t itself, each then through the maximum over time; the paired p-value of each
row's matched AUROC above the running mean's, and above RND's paper score's (U_t as the paper aggregates
it). Exploration: several aggregations on one run.
"""

import numpy as np
from fused_score import stored_runs

from pfd_gym.bench.cli import build_parser, config_from_args
from pfd_gym.scoring import sliding_window

VARIANT = "index:log_ratio:running_mean"


def ewma(x: np.ndarray, lam: float) -> np.ndarray:
    out = np.empty(len(x))
    for t, v in enumerate(x):
        out[t] = v if t == 0 else (1 - lam) * out[t - 1] + lam * v
    return out


def main(argv: list[str] | None = None) -> dict:
    out = {}
    asked = config_from_args(build_parser().parse_args(argv)).methods  # Sampling does not apply to ACT
    for _, run, rel, spec in stored_runs(argv, methods=tuple(m for m in ("pfd", "sampling", "rnd") if m in asked)):
        names = [*rel.shifts, *rel.mixes]
        sets = ["calibration", *names]
        shown = [n for n in names if n != "none"]
        rnd = {n: rel.raw(spec["rnd"], n) for n in shown}
        head = "| aggregation | " + " | ".join(shown) + " |\n|---|" + "---|" * len(shown)
        for method, s in spec.items():
            x = rel.relative(s, VARIANT, sets)
            sd = float(np.concatenate(x["calibration"]).std())
            rows = {"running mean (the main variant)": (x, "running_mean", None)}
            for k in (0.0, 0.5, 1.0):
                # CUSUM with drift k is the library's (k = 0) CUSUM of x_t - k
                rows[f"CUSUM, k = {k} sd"] = ({n: [sliding_window(t - k * sd, 1, "cusum") for t in x[n]] for n in sets},
                                              "max", 1)
            for lam in (0.1, 0.3):
                rows[f"EWMA, lambda = {lam}"] = ({n: [ewma(t, lam) for t in x[n]] for n in sets}, "max", 1)
            rows["x_t itself"] = (x, "max", 1)
            print(f"\n{run.name}, {method} relative: matched AUROC [95% interval]; paired p of > the running "
                  f"mean's; paired p of > RND's paper score's\n\n{head}")
            main = "running mean (the main variant)"
            main_traces, main_agg, _ = rows[main]
            for label, (traces, agg, window) in rows.items():
                m = rel.evaluate(traces["calibration"], {n: traces[n] for n in shown}, agg, True, window=window)
                out[run.name, method, label] = m
                cells = []
                for n in shown:
                    ci = m[n]["matched_auroc_ci"]
                    cell = f"{m[n]['matched_auroc']:.3f} [{ci[0]:.3f}, {ci[1]:.3f}]"
                    if label != main:
                        cell += f"; p {_pvalue(rel, traces[n], main_traces[n], n, agg, main_agg, window):.3f}"
                    cell += f"; p {_pvalue(rel, traces[n], rnd[n], n, agg, rel.cfg.aggregate, window):.3f}"
                    cells.append(cell)
                print(f"| {label} | " + " | ".join(cells) + " |", flush=True)
    return out


def _pvalue(rel, a, b, name, agg_a, agg_b, window_a) -> float:
    """Paired p of A > B, A through ``agg_a`` and ``window_a`` (None: the config's window), B the config's."""
    from pfd_gym.evaluation import windowed
    from pfd_gym.metrics import matched_auroc, paired_bootstrap_pvalue

    failed, groups, _ = rel.labels(name)
    return paired_bootstrap_pvalue(lambda u, f, g: matched_auroc(u, f, g, window=None),
                                   windowed(a, window_a or rel.cfg.window, agg_a), windowed(b, rel.cfg.window, agg_b),
                                   failed, groups, n_boot=rel.cfg.n_boot, seed=0)


if __name__ == "__main__":
    main()
