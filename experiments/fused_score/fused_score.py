"""Does PFD add information to RND? A fused score on the stored scores of a finished pfd-bench run.

    python experiments/fused_score/fused_score.py --full --policies smolvla_mw4 --fixed-length \
        --out ~/.cache/pfd_gym/bench/full_fixed_smolvla

Give the same pfd-bench options as the run (they select its stored files; nothing is recorded or scored
anew if the run finished). Prints the matched AUROC [95% bootstrap interval] of each set and mix for PFD
relative to the reference successes at the same inference index (`index:log_ratio:running_mean`), RND's
paper score, and their fusion: z(PFD relative) + z(log RND), each standardized on the calibration set's
inferences, through the same running mean, threshold and metrics (`RelativeScores.evaluate`).
Exploration: one fusion, point estimates with intervals, no null control of its own.
"""

import numpy as np

from pfd_gym.bench.cli import build_parser, config_from_args
from pfd_gym.bench.protocol import Bench
from pfd_gym.bench.relative import RelativeScores, parse_variant

VARIANT = "index:log_ratio:running_mean"


def _z(traces: list[np.ndarray], ref: list[np.ndarray]) -> list[np.ndarray]:
    v = np.concatenate(ref)
    return [(t - v.mean()) / v.std() for t in traces]


def _log(traces: list[np.ndarray]) -> list[np.ndarray]:
    return [np.log(np.maximum(t, 1e-12)) for t in traces]


def main(argv: list[str] | None = None) -> dict:
    args = build_parser().parse_args(argv)
    cfg = config_from_args(args)
    bench = Bench(cfg, args.out, workers=args.workers, progress=not args.quiet)
    bench.prepare()
    bench.record()
    out = {}
    for run in bench.runs:
        bench.make_sets(run)
        sigma, _ = bench.choose_sigma(run)
        spec = {m: bench.spec(run, m, sigma=sigma) for m in ("pfd", "rnd")}
        bench.ensure_scores(run, list(spec.values()), ["reference", "calibration", *bench.eval_shifts(run)],
                            f"score {run.name}")
        rel = RelativeScores(bench, run)
        names = [*rel.shifts, *rel.mixes]
        agg = parse_variant(VARIANT)[1]
        pfd = rel.relative(spec["pfd"], VARIANT, ["calibration", *names])
        rnd = {n: rel.raw(spec["rnd"], n) for n in ["calibration", *names]}
        fused = {n: [a + b for a, b in zip(_z(pfd[n], pfd["calibration"]), _z(_log(rnd[n]), _log(rnd["calibration"])))]
                 for n in ["calibration", *names]}
        scores = {f"PFD `{VARIANT}`": (pfd, agg), "RND, the paper's U_t": (rnd, cfg.aggregate),
                  "fused: z(PFD relative) + z(log RND)": (fused, agg)}
        shown = [n for n in names if n != "none"]
        print(f"\n{run.name}\n\n| score | " + " | ".join(shown) + " |\n|---|" + "---|" * len(shown))
        for label, (traces, aggregate) in scores.items():
            m = rel.evaluate(traces["calibration"], {n: traces[n] for n in shown}, aggregate, True)
            out[run.name, label] = m
            print(f"| {label} | " + " | ".join(
                f"{m[n]['matched_auroc']:.3f} [{m[n]['matched_auroc_ci'][0]:.3f}, {m[n]['matched_auroc_ci'][1]:.3f}]"
                for n in shown) + " |")
    return out


if __name__ == "__main__":
    main()
