"""Does PFD add information to RND, or to the policy's own sampling spread? Fused scores on a finished run.

    python experiments/fused_score/fused_score.py --full --policies smolvla_mw4 --fixed-length \
        --out ~/.cache/pfd_gym/bench/full_fixed_smolvla

Give the same pfd-bench options as the run (they select its stored files; nothing is recorded or scored
anew if the run finished). Prints the matched AUROC [95% bootstrap interval] of each set and mix for the
baseline-relative scores (`index:log_ratio:running_mean`) of PFD, Sampling and ACE, RND's paper score, and
fusions of them, each part standardized on the calibration set's inferences, through the same running
mean, threshold and metrics (`RelativeScores.evaluate`); then the paired p-value of each row's lead over
RND's paper score, and the correlation of PFD's and Sampling's relative log-ratios over inferences.
Exploration: several fusions on one run, no null control of their own.
"""

import numpy as np

from pfd_gym.bench.cli import build_parser, config_from_args
from pfd_gym.bench.protocol import Bench
from pfd_gym.bench.relative import RelativeScores, parse_variant

VARIANT = "index:log_ratio:running_mean"
METHODS = ("pfd", "sampling", "ace", "rnd")


def _z(traces: list[np.ndarray], ref: list[np.ndarray]) -> list[np.ndarray]:
    v = np.concatenate(ref)
    return [(t - v.mean()) / v.std() for t in traces]


def _log(traces: list[np.ndarray]) -> list[np.ndarray]:
    return [np.log(np.maximum(t, 1e-12)) for t in traces]


def _combine(op, *parts: dict) -> dict:
    return {n: [op(*rows) for rows in zip(*(p[n] for p in parts))] for n in parts[0]}


def stored_runs(argv: list[str] | None, methods=METHODS):
    """(config, run, its `RelativeScores`, {method: spec}) of each policy of a pfd-bench run's stored files."""
    args = build_parser().parse_args(argv)
    cfg = config_from_args(args)
    bench = Bench(cfg, args.out, workers=args.workers, progress=not args.quiet)
    bench.prepare()
    bench.record()
    for run in bench.runs:
        bench.make_sets(run)
        sigma, _ = bench.choose_sigma(run)
        spec = {m: bench.spec(run, m, sigma=sigma) for m in methods}
        bench.ensure_scores(run, list(spec.values()), ["reference", "calibration", *bench.eval_shifts(run)],
                            f"score {run.name}")
        yield cfg, run, RelativeScores(bench, run), spec


def main(argv: list[str] | None = None) -> dict:
    out = {}
    for cfg, run, rel, spec in stored_runs(argv):
        names = [*rel.shifts, *rel.mixes]
        sets = ["calibration", *names]
        agg = parse_variant(VARIANT)[1]
        relative = {m: rel.relative(spec[m], VARIANT, sets) for m in METHODS if m != "rnd"}
        rnd = {n: rel.raw(spec["rnd"], n) for n in sets}
        z = {m: {n: _z(t[n], t["calibration"]) for n in sets} for m, t in relative.items()}
        z["rnd"] = {n: _z(_log(rnd[n]), _log(rnd["calibration"])) for n in sets}
        scores = {
            f"PFD `{VARIANT}`": (relative["pfd"], agg),
            f"Sampling `{VARIANT}`": (relative["sampling"], agg),
            f"ACE `{VARIANT}`": (relative["ace"], agg),
            "RND, the paper's U_t": (rnd, cfg.aggregate),
            "PFD relative - Sampling relative (log(u_PFD / u_Sampling) against its baseline)":
                (_combine(np.subtract, relative["pfd"], relative["sampling"]), agg),
            "z(PFD relative) + z(Sampling relative)": (_combine(np.add, z["pfd"], z["sampling"]), agg),
            "max of z(PFD, Sampling, ACE relative)":
                (_combine(lambda *rows: np.max(rows, axis=0), z["pfd"], z["sampling"], z["ace"]), agg),
            "z(PFD relative) + z(log RND)": (_combine(np.add, z["pfd"], z["rnd"]), agg),
        }
        shown = [n for n in names if n != "none"]
        head = "| score | " + " | ".join(shown) + " |\n|---|" + "---|" * len(shown)
        print(f"\n{run.name}: matched AUROC [95% interval]\n\n{head}")
        for label, (traces, aggregate) in scores.items():
            m = rel.evaluate(traces["calibration"], {n: traces[n] for n in shown}, aggregate, True)
            out[run.name, label] = m
            print(f"| {label} | " + " | ".join(
                f"{m[n]['matched_auroc']:.3f} [{m[n]['matched_auroc_ci'][0]:.3f}, {m[n]['matched_auroc_ci'][1]:.3f}]"
                for n in shown) + " |")
        print(f"\n{run.name}: paired p-value of the row's matched AUROC > RND's paper score's\n\n{head}")
        for label, (traces, aggregate) in scores.items():
            if traces is not rnd:
                print(f"| {label} | " + " | ".join(
                    f"{rel.pvalue(traces[n], rnd[n], n, aggregate, cfg.aggregate):.3f}" for n in shown) + " |")
        a, b = (np.concatenate(relative[m]["calibration"]) for m in ("pfd", "sampling"))
        print(f"\n{run.name}: correlation of PFD's and Sampling's relative log-ratios over the calibration set's "
              f"{a.size} inferences: {np.corrcoef(a, b)[0, 1]:.3f}; over every inference of the mix "
              f"`{names[-1]}`: {np.corrcoef(*(np.concatenate(relative[m][names[-1]]) for m in ('pfd', 'sampling')))[0, 1]:.3f}")
    return out


if __name__ == "__main__":
    main()
