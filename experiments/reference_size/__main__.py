"""Is the reference set's size what limits the baseline-relative score within a shift?

    python -m experiments.reference_size --full --policies smolvla_mw4 --methods pfd,sampling,rnd --quiet \
        --out ~/.cache/pfd_gym/bench/full_smolvla

Give the pfd-bench options of a finished run (they select its stored files; nothing new is recorded or
scored if the run finished). The baseline of the main variant (`index:log_ratio:running_mean`) is fitted on
the run's reference set (5 successes per task at the full sizes) plus N more in-distribution successes per
task drawn from the `none` evaluation set, for N in --extra; then each shifted set's matched AUROC is
computed through the same running mean and metrics, on DRAWS draws of the extra rollouts (their mean and
range), with the 95% bootstrap interval of the first draw at the largest N and the paired p-value of
"largest N > the reference set alone" on it. `none` then serves as reference, so only the shifted sets are
scored (within a shift, the paper's question). The null row: i.i.d. u_t through the same path at the
largest N. Exploration of one question on one run's scores.
"""

from __future__ import annotations

import argparse

import numpy as np

from pfd_gym.baseline import InferenceBaseline
from pfd_gym.bench.relative import parse_variant
from pfd_gym.controls import null_control
from pfd_gym.evaluation import windowed
from pfd_gym.metrics import matched_auroc

from ..fused_score.fused_score import stored_runs

VARIANT = "index:log_ratio:running_mean"
SHIFTS = ("pos", "env", "obj")


def relative_sets(kw: dict, ref: list, ref_tasks: list, pool: list, pool_tasks: list, extra: list[int],
                  sets: dict[str, tuple[list, list]]) -> dict[str, list]:
    """Each set's relative traces, the baseline fitted on ``ref`` plus the ``extra`` members of ``pool``."""
    baseline = InferenceBaseline(**kw).fit(ref + [pool[i] for i in extra], ref_tasks + [pool_tasks[i] for i in extra])
    return {n: baseline.transform(traces, tasks) for n, (traces, tasks) in sets.items()}


def draws_of_extra(pool_tasks: list[str], n: int, draws: int) -> list[list[int]]:
    """``draws`` draws of ``n`` pool members per task (all of a task's when it has fewer), seeded by draw."""
    by_task: dict[str, list[int]] = {}
    for i, t in enumerate(pool_tasks):
        by_task.setdefault(t, []).append(i)
    out = []
    for d in range(draws):
        rng = np.random.default_rng(d)
        out.append(sorted(i for idx in by_task.values()
                          for i in rng.choice(idx, size=min(n, len(idx)), replace=False)))
    return out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--extra", default="0,5,15,45,100", help="extra reference successes per task, from `none`")
    p.add_argument("--draws", type=int, default=5)
    p.add_argument("--null-draws", type=int, default=20)
    p.add_argument("--methods", default="pfd,sampling,rnd")
    own, rest = p.parse_known_args(argv)
    extras = [int(x) for x in own.extra.split(",")]
    methods = tuple(own.methods.split(","))
    out: dict = {}
    for cfg, run, rel, spec in stored_runs([*rest, "--methods", own.methods], methods=methods):
        kw, agg = parse_variant(VARIANT)
        none_failed, pool_tasks, _ = rel.labels("none")
        keep = [i for i, f in enumerate(none_failed) if not f]  # successes only: a reference is of successes
        pool_tasks = [pool_tasks[i] for i in keep]
        ref_tasks = rel.labels("reference")[1]
        labels = {s: rel.labels(s)[:2] for s in SHIFTS}
        counts = {t: pool_tasks.count(t) for t in sorted(set(pool_tasks))}
        print(f"\n{run.name}: reference {len(ref_tasks)} rollouts, `none` successes per task {counts}; "
              f"matched AUROC, mean over {own.draws} draws (min-max)\n")
        head = ("| score | extra per task (reference in all) | " + " | ".join(SHIFTS)
                + " | within shift (avg) |\n|---|---|" + "---|" * (len(SHIFTS) + 1))
        print(head)

        def auc(traces: dict[str, list]) -> dict[str, float]:
            return {s: matched_auroc(windowed(traces[s], cfg.window, agg), *labels[s], window=None) for s in SHIFTS}

        for m in methods:
            ref = rel.raw(spec[m], "reference")
            none = rel.raw(spec[m], "none")
            pool = [none[i] for i in keep]
            sets = {s: (rel.raw(spec[m], s), labels[s][1]) for s in SHIFTS}
            per_n, first = {}, {}  # first: each N's first draw's traces, for the interval and the p-value
            for n in extras:
                rows = []
                for d, e in enumerate(draws_of_extra(pool_tasks, n, own.draws if n else 1)):
                    traces = relative_sets(kw, ref, ref_tasks, pool, pool_tasks, e, sets)
                    if d == 0:
                        first[n] = traces
                    rows.append(auc(traces))
                per_n[n] = {s: [r[s] for r in rows] for s in SHIFTS}
                cells = [f"{np.mean(v):.3f} ({min(v):.3f}-{max(v):.3f})" for v in per_n[n].values()]
                avg = np.mean([np.mean(v) for v in per_n[n].values()])
                total = len(ref_tasks) // len(counts) + min(n, min(counts.values()))
                print(f"| {m} | {n} ({total}) | " + " | ".join(cells) + f" | {avg:.3f} |")
            out[run.name, m] = per_n
            # the largest N's first draw against the reference alone: interval and paired p-value
            big = first[extras[-1]]
            small = first[0] if 0 in first else relative_sets(kw, ref, ref_tasks, pool, pool_tasks, [], sets)
            ci = {s: rel.matched_interval(big[s], *labels[s], agg) for s in SHIFTS}
            pv = {s: rel.pvalue(big[s], small[s], s, agg, agg) for s in SHIFTS}
            print(f"| {m}, {extras[-1]} extra, first draw: 95% interval / p(> reference alone) | | " + " | ".join(
                f"[{ci[s][0]:.3f}, {ci[s][1]:.3f}] / {pv[s]:.3f}" for s in SHIFTS) + " | |")
        # an i.i.d. score through the same path at the largest N
        names = ["reference", "none", *SHIFTS]
        lengths = [u for n in names for u in rel.raw_lengths(n)]
        nulls = {s: [] for s in SHIFTS}
        extra = draws_of_extra(pool_tasks, extras[-1], 1)[0]
        for draw in null_control(lengths, own.null_draws, seed=0):
            raw, i = {}, 0
            for n in names:
                k = len(rel.members(n))
                raw[n], i = draw[i: i + k], i + k
            pool = [raw["none"][j] for j in keep]
            r = auc(relative_sets(kw, raw["reference"], ref_tasks, pool, pool_tasks, extra,
                                  {s: (raw[s], labels[s][1]) for s in SHIFTS}))
            for s in SHIFTS:
                nulls[s].append(r[s])
        print(f"| *null* (i.i.d. u_t), {extras[-1]} extra, mean (95% range) | | " + " | ".join(
            f"{np.mean(v):.3f} ({np.quantile(v, 0.025):.3f}-{np.quantile(v, 0.975):.3f})" for v in nulls.values())
            + " | |")
        out[run.name, "null"] = nulls
    return out


if __name__ == "__main__":
    main()
