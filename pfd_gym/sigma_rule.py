"""The label-free sigma rule: the largest sigma at which PFD's variants are still competent policies.

    pfd-choose-sigma --policy smolvla_mw4 --suite mw4 --episodes 80 --workers 2 --out sigma_rule/smolvla_mw4

The paper picks sigma on in-distribution rollouts with natural failures, which
most users do not have.  This rule needs none: each perturbed variant that PFD
compares is executed in closed loop, in distribution, on the same env seeds as
the base policy, and the chosen sigma is the largest one of the grid at which
the variants' success rate stays within ``tolerance`` of the base policy's (at
that sigma and at every smaller one).  The variants must be plausible
alternative models, not broken ones: past that point their disagreement
measures the damage done by the perturbation rather than the model's doubt.

Episode ``e`` of the ``j``-th task runs env seed ``first_seed + 1000 * j + e``
(``SIGMA_RULE_SEED_BASE`` = 5,000,000 by default, a range of its own); at every
sigma it executes perturbed variant ``1 + e % (K - 1)`` of the factors a PFD
monitor draws for that seed (`pfd_gym.policies.evaluate_success.variant_runner`),
and the base policy runs the same seeds.  The drop of each sigma is paired over
seeds (base success minus variant success), with a percentile bootstrap
interval (scipy, paired).

Writes ``sigma_rule.json`` (every episode, rewritten after every job, so an
interrupted run resumes; once complete also ``choice``: the chosen sigma, the
table and the settings), ``sigma_rule.md`` (the table) and ``sigma_rule.png``.
``pfd-bench --sigma rule --sigma-rule POLICY=DIR`` uses that choice
(:func:`load_choice`); the shipped reference policies' choices are in
``pfd_gym/assets/sigma_rule/<name>.json`` (:func:`shipped_choice`).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from .seeds import SIGMA_RULE_SEED_BASE

#: the largest drop of the variants' success rate, in points of rate (0.05 = 5 points), still "competent"
DEFAULT_TOLERANCE = 0.05
#: the rule's choices for the shipped reference policies (``choice`` of their sigma_rule.json, docs/sigma.md)
SHIPPED_DIR = Path(__file__).resolve().parent / "assets" / "sigma_rule"


def _outcomes(results: list[dict]) -> dict[int, bool]:
    return {int(e["seed"]): bool(e["success"]) for r in results for e in r["episodes"]}


def competence_table(base: list[dict], by_sigma: dict[float, list[dict]], n_boot: int = 1000,
                     seed: int = 0, confidence: float = 0.95) -> list[dict]:
    """One row per sigma (ascending): success rate of the variants, and their paired drop from the base.

    ``base`` and each ``by_sigma[s]`` are job results of
    `pfd_gym.policies.evaluate_success.evaluate` on the same seeds.  ``drop``
    is the mean over seeds of (base success - variant success), so a positive
    drop means the variants succeed less often; ``drop_low``/``drop_high`` is
    its paired percentile bootstrap interval.

    Example (4 seeds; the variant fails one the base solved):
        >>> base = [{"episodes": [{"seed": s, "success": True} for s in range(4)]}]
        >>> var = [{"episodes": [{"seed": s, "success": s != 0} for s in range(4)]}]
        >>> row = competence_table(base, {0.1: var}, n_boot=100)[0]
        >>> row["sigma"], row["rate"], row["base_rate"], row["drop"]
        (0.1, 0.75, 1.0, 0.25)
    """
    from scipy import stats

    base_out = _outcomes(base)
    rows = []
    for sigma in sorted(by_sigma):
        out = _outcomes(by_sigma[sigma])
        missing = sorted(set(out) - set(base_out))
        if missing:
            raise ValueError(f"sigma {sigma}: seeds {missing[:5]} have no base-policy episode; run both on the same seeds")
        seeds = sorted(out)
        a = np.array([base_out[s] for s in seeds], dtype=float)
        b = np.array([out[s] for s in seeds], dtype=float)
        drop = float(np.mean(a - b))
        if len(seeds) >= 2 and np.any(a != b):
            res = stats.bootstrap((a, b), lambda x, y, axis=-1: np.mean(x - y, axis=axis), paired=True,
                                  n_resamples=n_boot, method="percentile", confidence_level=confidence,
                                  rng=np.random.default_rng(seed))
            low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
        else:  # every resample gives the same difference
            low = high = drop
        rows.append(dict(sigma=float(sigma), episodes=len(seeds), rate=float(b.mean()), base_rate=float(a.mean()),
                         drop=drop, drop_low=low, drop_high=high))
    return rows


def choose_sigma(rows: list[dict], tolerance: float = DEFAULT_TOLERANCE) -> tuple[float | None, str]:
    """(sigma, where): the largest sigma whose drop, and every smaller sigma's, is at most ``tolerance``.

    ``where`` is ``"inside"`` when a larger sigma of the grid fails the
    tolerance, ``"upper edge"`` when even the largest passes (extend the grid
    upward), ``"lower edge"`` when the smallest already fails (sigma is
    ``None``; extend the grid downward).

    Example:
        >>> rows = [{"sigma": s, "drop": d} for s, d in [(0.1, 0.0), (0.2, 0.04), (0.5, 0.2), (1.0, 0.01)]]
        >>> choose_sigma(rows)  # 1.0 passes by chance, but 0.5 already broke the policy
        (0.2, 'inside')
    """
    if tolerance < 0:
        raise ValueError(f"tolerance must be >= 0, got {tolerance}")
    rows = sorted(rows, key=lambda r: r["sigma"])
    if not rows:
        raise ValueError("no sigma was evaluated")
    chosen = None
    for row in rows:
        if row["drop"] > tolerance:
            return (chosen, "inside") if chosen is not None else (None, "lower edge")
        chosen = row["sigma"]
    return chosen, "upper edge"


def markdown(rows: list[dict], sigma: float | None, where: str, tolerance: float, policy: str, suite: str) -> str:
    base = rows[0]["base_rate"] if rows else float("nan")
    n = rows[0]["episodes"] if rows else 0
    lines = [
        f"Perturbed variants of `{policy}` in closed loop on `{suite}` in distribution, {n} episodes per sigma "
        f"(the same seeds for every sigma and for the base policy, success {100 * base:.0f}%). "
        f"Drop = base success - variant success, in points, paired over seeds, 95% bootstrap interval.",
        "",
        "| sigma | variants' success (%) | drop (points) | 95% interval | within tolerance |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        ok = "yes" if r["drop"] <= tolerance else "no"
        lines.append(f"| {r['sigma']:g} | {100 * r['rate']:.0f} | {100 * r['drop']:+.1f} | "
                     f"[{100 * r['drop_low']:+.1f}, {100 * r['drop_high']:+.1f}] | {ok} |")
    lines.append("")
    if sigma is None:
        lines.append(f"No sigma keeps the drop within {100 * tolerance:g} points: extend the grid downward.")
    else:
        note = {"inside": "", "upper edge": " It is the grid's largest value: extend the grid upward."}[where]
        lines.append(f"Chosen sigma (tolerance {100 * tolerance:g} points): **{sigma:g}**.{note}")
    return "\n".join(lines)


def plot(rows: list[dict], sigma: float | None, tolerance: float, path: Path, title: str) -> Path:
    from .plotting import pyplot, save_figure

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.2))
    s = [r["sigma"] for r in rows]
    base = rows[0]["base_rate"]
    ax.plot(s, [100 * r["rate"] for r in rows], "o-", label="perturbed variants")
    ax.fill_between(s, [100 * (base - r["drop_high"]) for r in rows], [100 * (base - r["drop_low"]) for r in rows],
                    alpha=0.2, label="95% interval (paired)")
    ax.axhline(100 * base, color="k", lw=1, label="base policy")
    ax.axhline(100 * (base - tolerance), color="k", lw=1, ls=":", label=f"base - {100 * tolerance:g} points")
    if sigma is not None:
        ax.axvline(sigma, color="C3", ls="--", label=f"chosen sigma {sigma:g}")
    ax.set_xscale("log")
    ax.set_xlabel("sigma")
    ax.set_ylabel("success in distribution (%)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    return save_figure(fig, path)


def run(policy: str, suite: str, grid: list[float] | None = None, episodes: int = 80, num_variants: int = 5,
        rank: int = 64, targets="auto", monitor_seed: int = 0, tolerance: float = DEFAULT_TOLERANCE,
        first_seed: int = SIGMA_RULE_SEED_BASE, max_episode_steps: int = 200, workers: int = 1, threads: int = 1,
        out: str | Path | None = None, progress: bool = True) -> dict:
    """Evaluate the base policy and its variants at every sigma of ``grid``; apply :func:`choose_sigma`.

    ``grid`` defaults to the policy type's benchmark grid.  Returns a dict with
    ``rows`` (:func:`competence_table`), ``sigma``, ``where``, ``markdown``
    and, with ``out``, the paths written there.
    """
    from .files import write_json
    from .perturb.policy_types import POLICY_TYPES, known_type
    from .policies.checkpoints import load_reference_policy
    from .policies.evaluate_success import evaluate

    if num_variants < 2:
        raise ValueError(f"num_variants must be >= 2, got {num_variants}")
    if grid is None:
        preset = known_type(load_reference_policy(policy)[0])
        if preset is None:
            raise ValueError(f"{policy} has no preset sigma grid; pass grid=[...] (--grid) "
                             f"(known policy types: {', '.join(POLICY_TYPES)})")
        grid = list(preset.sigma_grid)
    grid = sorted({float(s) for s in grid})
    if any(s <= 0 for s in grid):
        raise ValueError(f"every sigma of the grid must be > 0, got {grid}")
    path = Path(out) / "sigma_rule.json" if out else None
    done = json.loads(path.read_text())["results"] if path and path.exists() else []
    results: list[dict] = list(done)

    def save(_=None, choice: dict | None = None):
        if path:
            write_json(path, {"policy": policy, "suite": suite, "results": results,
                              **({"choice": choice} if choice else {})})

    common = dict(suite=suite, shifts=["none"], episodes=episodes, first_seed=first_seed,
                  max_episode_steps=max_episode_steps, workers=workers, threads=threads, progress=progress)
    settings = [None] + [dict(sigma=s, num_variants=num_variants, rank=rank, targets=targets, seed=monitor_seed)
                         for s in grid]
    by_setting = {}
    for perturbation in settings:
        key = json.dumps(perturbation, sort_keys=True)
        mine = [r for r in results if json.dumps(r.get("perturbation"), sort_keys=True) == key]
        others = [r for r in results if r not in mine]

        def on_result(rs, others=others):
            results[:] = others + rs
            save()

        by_setting[key] = evaluate([policy], done=mine, on_result=on_result, perturbation=perturbation, **common)
        results[:] = others + by_setting[key]
    base = by_setting[json.dumps(None)]
    rows = competence_table(base, {p["sigma"]: by_setting[json.dumps(p, sort_keys=True)] for p in settings[1:]})
    sigma, where = choose_sigma(rows, tolerance)
    save(choice=dict(sigma=sigma, where=where, tolerance=tolerance, rows=rows,
                     settings=dict(grid=grid, episodes=episodes, num_variants=num_variants, rank=rank, targets=targets,
                                   monitor_seed=monitor_seed, first_seed=first_seed,
                                   max_episode_steps=max_episode_steps)))
    text = markdown(rows, sigma, where, tolerance, policy, suite)
    report = dict(policy=policy, suite=suite, tolerance=tolerance, rows=rows, sigma=sigma, where=where, markdown=text)
    if out:
        out = Path(out)
        (out / "sigma_rule.md").write_text(text + "\n")
        report["paths"] = [str(path), str(out / "sigma_rule.md"),
                           str(plot(rows, sigma, tolerance, out / "sigma_rule.png", f"{policy} on {suite}"))]
    return report


def load_choice(source: str | Path, policy: str | None = None) -> dict:
    """The rule's choice stored by :func:`run` (``source``: its ``--out`` directory or its sigma_rule.json).

    Returns the ``choice`` dict (``sigma``, ``where``, ``tolerance``, ``rows``,
    ``settings``) with ``policy``, ``suite`` and ``source`` added.  Raises when
    the run is incomplete, chose no sigma, or was made for another ``policy``.
    """
    path = Path(source).expanduser()
    if path.is_dir():
        path = path / "sigma_rule.json"
    if not path.is_file():
        raise FileNotFoundError(f"no pfd-choose-sigma result at {path}: run pfd-choose-sigma --policy ... --out DIR "
                                f"and pass that DIR")
    data = json.loads(path.read_text())
    if "choice" not in data:
        raise ValueError(f"{path} is an incomplete pfd-choose-sigma run (no 'choice'): run the same command again "
                         f"to finish it")
    if policy is not None and str(data["policy"]) != str(policy):
        raise ValueError(f"{path} is pfd-choose-sigma's result for {data['policy']!r}, not for {policy!r}")
    choice = data["choice"]
    if choice.get("sigma") is None:
        raise ValueError(f"{path}: the rule chose no sigma ({choice.get('where')}: even the smallest sigma of the "
                         f"grid broke the policy); rerun pfd-choose-sigma with a grid extended downward")
    return {**choice, "policy": data["policy"], "suite": data["suite"], "source": str(path)}


def shipped_choice(policy: str) -> dict | None:
    """The rule's choice for a shipped reference policy, or None for a policy without one."""
    path = SHIPPED_DIR / f"{policy}.json"
    return load_choice(path, policy) if path.is_file() else None


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", required=True, help="a shipped checkpoint name or a checkpoint directory")
    parser.add_argument("--suite", default="mw4")
    parser.add_argument("--grid", default=None, help="comma-separated sigmas (default: the policy type's grid)")
    parser.add_argument("--episodes", type=int, default=80, help="per sigma, split over the suite's tasks")
    parser.add_argument("--num-variants", type=int, default=5, help="K of PFD; variants 1..K-1 are executed in turn")
    parser.add_argument("--rank", type=int, default=64)
    parser.add_argument("--targets", default="auto", help="'auto' (the preset) or comma-separated glob patterns")
    parser.add_argument("--monitor-seed", type=int, default=0, help="PFD's seed (the factors of every episode)")
    parser.add_argument("--tolerance", type=float, default=DEFAULT_TOLERANCE,
                        help="largest drop of the success rate still competent (0.05 = 5 points)")
    parser.add_argument("--first-seed", type=int, default=SIGMA_RULE_SEED_BASE)
    parser.add_argument("--max-episode-steps", type=int, default=200)
    parser.add_argument("--workers", type=int, default=1, help="parallel processes")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per process")
    parser.add_argument("--out", default=None, help="directory for sigma_rule.json/.md/.png (resumes from its json)")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    report = run(
        args.policy, args.suite,
        grid=[float(s) for s in args.grid.split(",")] if args.grid else None,
        episodes=args.episodes, num_variants=args.num_variants, rank=args.rank,
        targets=args.targets if args.targets == "auto" else args.targets.split(","),
        monitor_seed=args.monitor_seed, tolerance=args.tolerance, first_seed=args.first_seed,
        max_episode_steps=args.max_episode_steps, workers=args.workers, threads=args.threads, out=args.out,
    )
    print(report["markdown"])
    for p in report.get("paths", []):
        print(f"wrote {p}")
    print(f"({time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()
