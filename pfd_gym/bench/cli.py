"""pfd-bench: failure detection under shift on the Meta-World suites, the PFD paper's protocol.

    pfd-bench                      # quick: suite mw4, SmolVLA, small sets (about 10 min on 2 cores)
    pfd-bench --full --workers 2   # docs/benchmark.md: both policies at the paper's set sizes
    pfd-bench --full --backend ray --ray-address auto --out /shared/bench   # the same on a Ray cluster
    pfd-bench --full --out ~/.cache/pfd_gym/bench/full --target-ablation preset,expert,vision,decoder,all \\
        --methods pfd,sampling,ace,pca_kmeans,rnd,activation_noise   # + target sets and families, same recordings
    pfd-bench --policies tiny-random-smolvla --tasks drawer-open-v3 --label-rule seed_parity \\
        --ref-per-task 2 --cal-per-task 19 --eval-per-task 2 --max-episode-steps 20   # protocol smoke test

Every rollout runs once with the base policy while its inputs are recorded;
every monitor scores those same inputs.  Work is split into shards (suite,
shift, task, seed block) whose files land in ``--out``: an interrupted run
resumes from them, a rerun recomputes nothing, and ``--workers`` only changes
how fast.  Writes ``results.json`` (every number), ``results.md`` (the
tables) and PNG figures to ``--out`` and prints the main table.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time
from pathlib import Path

from ..envs import SHIFTS
from ..perturb.activation import DEFAULT_SIGMA as NOISE_SIGMA
from ..perturb.policy_types import target_set_names
from ..scoring import AGGREGATES, REDUCTIONS
from .config import METHODS, OPTIONAL_METHODS, PRESETS, SIGMA_ALIASES, SIGMA_SETTINGS

DEFAULT_HOME = Path(os.environ.get("PFD_GYM_BENCH", Path.home() / ".cache" / "pfd_gym" / "bench"))


def _csv(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def _ints(text: str) -> list[int]:
    return [int(t) for t in _csv(text)] if text.strip().lower() not in ("", "none") else []


def _floats(text: str) -> list[float]:
    return [float(t) for t in _csv(text)] if text.strip().lower() not in ("", "none") else []


def _names(text: str) -> list[str]:
    return _csv(text) if text.strip().lower() not in ("", "none") else []


def _strengths(text: str) -> dict[str, float]:
    out = {}
    for item in _csv(text):
        key, _, value = item.partition("=")
        out[key.strip()] = float(value)
    return out


def _sigma(text: str):
    named = (*SIGMA_SETTINGS, *SIGMA_ALIASES)  # an old name as given: the results record what the command said
    if text in named:
        return text
    if "=" in text:
        return {k: (v if v in named else float(v)) for k, v in (i.split("=", 1) for i in _csv(text))}
    return float(text)


def _paths(text: str) -> dict[str, str]:
    out = {}
    for item in _csv(text):
        key, sep, value = item.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise argparse.ArgumentTypeError(f"expected POLICY=PATH[,POLICY=PATH...], got {item!r}")
        out[key.strip()] = value.strip()
    return out


def _member_lists(text: str) -> dict[str, list[str]]:
    return {k: [d for d in v.split(":") if d] for k, v in _paths(text).items()}


def _part(text: str) -> tuple[int, int]:
    i, _, n = text.partition("/")
    i, n = int(i), int(n)
    if not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"--part must be i/n with 0 <= i < n, got {text}")
    return i, n


#: exit status while other parts of a --part run are pending (EX_TEMPFAIL)
EXIT_PENDING = 75


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pfd-bench", description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog="\n".join(__doc__.splitlines()[2:]))
    p.add_argument("--full", action="store_true", help="the full configuration (docs/benchmark.md) instead of the quick one")
    p.add_argument("--out", type=Path, default=None, help=f"output directory (default {DEFAULT_HOME}/<quick|full>)")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="parallel worker processes")
    p.add_argument("--policies", type=_csv, help="comma-separated policy names; {suite} is replaced by the suite")
    p.add_argument("--suites", type=_csv)
    p.add_argument("--tasks", type=_csv, help="restrict the suite to these tasks")
    p.add_argument("--shifts", type=_csv, help=f"subset of {','.join(SHIFTS)}")
    p.add_argument("--strength", type=_strengths, help="e.g. pos=0.5,env=1.0 (default: the env's defaults)")
    p.add_argument("--methods", type=_csv,
                   help=f"subset of {','.join(METHODS)} (the default), and {','.join(OPTIONAL_METHODS)} "
                        f"when named (activation noise, the second perturbation family; STAC; the learned "
                        f"detector, trained on the other tasks' labelled rollouts; the deep ensemble of the "
                        f"policy's shipped members)")
    p.add_argument("--learned-inputs", type=_names,
                   help="also score the learned detector with these inputs: embedding, embedding+index (its "
                        "default), embedding+index+pfd ('none' for none)")
    p.add_argument("--ensemble-members", type=_member_lists, metavar="POLICY=DIR:DIR,...",
                   help="the ensemble's members of a policy, ':'-separated checkpoint directories (default: the "
                        "shipped ones, pfd_gym/assets/ensemble/<policy>)")
    p.add_argument("--ref-per-task", type=int)
    p.add_argument("--cal-per-task", type=int)
    p.add_argument("--eval-per-task", type=int)
    p.add_argument("--pool-max-per-task", type=int)
    p.add_argument("--shard-size", type=int)
    p.add_argument("--max-episode-steps", type=int)
    p.add_argument("--fixed-length", action="store_true", default=None,
                   help="every episode runs its max_episode_steps (no termination at success; success = achieved "
                        "at some step), which removes the episode-length confound")
    p.add_argument("--num-variants", type=int, help="K of every method")
    p.add_argument("--alpha", type=float)
    p.add_argument("--sigma", type=_sigma, help="'rule' (the label-free rule's, no labels: --sigma-rule, else the "
                   "shipped choice, else the preset), 'sweep' (the argmax AUROC of --sigma-grid on the "
                   "in-distribution set, which needs failures there; 'auto' is its deprecated name), 'preset' (the "
                   "policy type's), a float, or policy=value,...")
    p.add_argument("--sigma-rule", type=_paths, metavar="POLICY=DIR",
                   help="pfd-choose-sigma --out directories (or their sigma_rule.json) whose choice --sigma rule uses")
    p.add_argument("--sigma-grid", type=lambda t: [float(x) for x in _csv(t)], help="sigmas of the sweep, e.g. 0.05,0.1,0.2")
    p.add_argument("--sigma-sweep", type=_csv, help="policies to sweep sigma for ('' for none)")
    p.add_argument("--sigma-sensitivity", action=argparse.BooleanOptionalAction, default=None,
                   help="also report PFD's AUROC on the shifted sets for every sigma of the grid (never used to choose)")
    p.add_argument("--k-ablation", type=_ints, help="e.g. 2,3,4,5 ('none' for no ablation)")
    p.add_argument("--aggregate", choices=AGGREGATES,
                   help="how U_t is made from u_t over the window (default padded_mean, the paper's)")
    p.add_argument("--aggregate-ablation", type=_names,
                   help=f"also evaluate every method under these aggregations from the stored scores, e.g. "
                        f"{','.join(AGGREGATES)} ('none' for no ablation)")
    p.add_argument("--reduce-ablation", type=_names,
                   help=f"also re-score PFD and Sampling with these reductions, e.g. {','.join(REDUCTIONS)} "
                        f"('none' for no ablation)")
    p.add_argument("--target-ablation", type=_names,
                   help=f"also re-score PFD (and activation_noise, when a method) with these named target sets, "
                        f"e.g. preset,expert,vision,all (SmolVLA) or preset,decoder,all (ACT); a policy skips the "
                        f"names its type lacks; known: {','.join(target_set_names())} ('none' for no ablation)")
    p.add_argument("--noise-sigma", type=float,
                   help=f"sigma of the activation_noise method (relative to each token's activation RMS; default "
                        f"{NOISE_SIGMA:g}); not the scale of PFD's sigma")
    p.add_argument("--baseline-variants", type=_names,
                   help="baseline-relative scores of every method, BY:FORM:AGGREGATE with BY index, index_pooled or "
                        "embedding, FORM ratio, log_ratio or z, e.g. index:log_ratio:running_mean (the first is "
                        "the main one: intervals, null ranges, p-values; default: the grid of docs/benchmark.md; "
                        "'none' for none)")
    p.add_argument("--deployment-mix", action=argparse.BooleanOptionalAction, default=None,
                   help="the table that pools the none set with the shifted sets (default on)")
    p.add_argument("--mix-shares", type=_floats,
                   help="also weigh each mix to these shares of shifted rollouts, e.g. 0.1,0.25 (default 0.1: a "
                        "stream that is mostly familiar; 'none' for none)")
    p.add_argument("--monitor-seed", type=int)
    p.add_argument("--label-rule", choices=("env", "seed_parity"),
                   help="seed_parity: fake labels for untrained policies (protocol tests only)")
    p.add_argument("--part", type=_part, default=None,
                   help="i/n: run only part i of n of each stage's shards (n machines sharing --out); exits with "
                        "status 75 while other parts are pending: rerun until it exits 0")
    p.add_argument("--backend", choices=("processes", "ray"), default="processes",
                   help="where jobs run: worker processes on this machine, or Ray tasks (pip install 'pfd-gym[ray]'); "
                        "the numbers are the same")
    p.add_argument("--ray-address", default=None,
                   help="Ray cluster to use with --backend ray (default: RAY_ADDRESS, else a local Ray with "
                        "--workers CPUs); --out must then be on a filesystem every node sees")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


_FIELDS = {
    "policies": "policies", "suites": "suites", "tasks": "tasks", "shifts": "shifts", "strength": "strengths",
    "methods": "methods", "ref_per_task": "ref_per_task", "cal_per_task": "cal_per_task",
    "eval_per_task": "eval_per_task", "pool_max_per_task": "pool_max_per_task", "shard_size": "shard_size",
    "max_episode_steps": "max_episode_steps", "num_variants": "num_variants", "alpha": "alpha", "sigma": "sigma",
    "sigma_rule": "sigma_rule", "sigma_grid": "sigma_grid", "sigma_sweep": "sigma_sweep_policies",
    "sigma_sensitivity": "sigma_sensitivity", "k_ablation": "k_ablation", "monitor_seed": "monitor_seed",
    "label_rule": "label_rule", "fixed_length": "fixed_length",
    "aggregate": "aggregate", "aggregate_ablation": "aggregate_ablation", "reduce_ablation": "reduce_ablation",
    "target_ablation": "target_ablation", "noise_sigma": "noise_sigma",
    "baseline_variants": "baseline_variants", "deployment_mix": "deployment_mix",
    "mix_shares": "mix_shares",
    "learned_inputs": "learned_inputs", "ensemble_members": "ensemble_members",
}


def config_from_args(args):
    preset = PRESETS["full" if args.full else "quick"]
    changes = {field: getattr(args, arg) for arg, field in _FIELDS.items() if getattr(args, arg) is not None}
    if args.no_figures:
        changes["figures"] = False
    config = preset.replace(**changes)
    if changes and set(changes) - {"figures"}:
        config = config.replace(name=f"{preset.name}-custom")
    return config


def run(argv: list[str] | None = None) -> dict:
    """Parse ``argv``, run the benchmark, print the main table; returns the results."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    import warnings

    warnings.filterwarnings("ignore", category=DeprecationWarning)
    warnings.filterwarnings("ignore", category=FutureWarning)
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    config = config_from_args(args)
    settings = config.sigma.values() if isinstance(config.sigma, dict) else [config.sigma]
    for old in sorted({s for s in settings if isinstance(s, str) and s in SIGMA_ALIASES}):
        print(f"pfd-bench: --sigma {old} is deprecated (removed in 0.3.0): it is --sigma {SIGMA_ALIASES[old]}",
              file=sys.stderr)
    out = args.out or DEFAULT_HOME / config.name
    command = "pfd-bench " + " ".join(shlex.quote(a) for a in argv)
    from .report import summary_table
    from .run import run_benchmark

    start = time.perf_counter()
    print(f"pfd-bench ({config.name}) -> {out}", file=sys.stderr)
    results = run_benchmark(config, out, workers=args.workers, progress=not args.quiet, command=command,
                            part=args.part, backend=args.backend, ray_address=args.ray_address)
    print(summary_table(results))
    print(f"every number: {out / 'results.json'}; tables: {out / 'results.md'} "
          f"({time.perf_counter() - start:.0f} s)", file=sys.stderr)
    return results


def main(argv: list[str] | None = None) -> None:
    """The console script (exit status 0 when done, 75 while other --part runs are pending)."""
    from .executor import PartPending

    try:
        run(argv)
    except PartPending as exc:
        print(f"pfd-bench: this part is done; {exc}. Rerun when the other parts have written their files.",
              file=sys.stderr)
        raise SystemExit(EXIT_PENDING) from None


if __name__ == "__main__":
    main()
