"""Success rates of the reference policies per suite and shift, as a Markdown table.

    pfd-eval-success --policies smolvla_mw4,act_mw4 --suite mw4 --episodes 60
    pfd-eval-success --policies smolvla_mw4 --shifts none,pos --strength pos=0.5 --episodes 20

``--episodes`` is per suite and shift, split evenly over the suite's tasks
(rounded up). Episode ``e`` of the ``j``-th task of the suite uses env seed
``first_seed + 1000 * j + e`` (default first seed ``SUCCESS_SEED_BASE`` =
1_000_000 of `pfd_gym.seeds`, disjoint from the demonstration seeds of
`pfd_gym.data.record` and from the benchmark's) under every shift, so for a given
seed ``env`` and ``obj`` show the scene of ``none`` with other looks. The
policy's own randomness (SmolVLA's flow-matching noise) is seeded with the
same number through ``torch.manual_seed`` at every reset.

Prints one table of suite averages (policy x shift) and one per-task table,
and with ``--json`` writes every episode's outcome. The JSON file is rewritten
after every (policy, shift, task) job; a rerun with the same arguments and the
same ``--json`` skips the jobs it already holds, so an interrupted run resumes.
"""

from __future__ import annotations

import argparse
import json
import math
import time
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np

from pfd_gym.envs import ENV_ID, SHIFTS
from pfd_gym.seeds import SEEDS_PER_TASK, SUCCESS_SEED_BASE

_POLICY_CACHE: dict = {}


def success_seed(task_number: int, episode: int, first_seed: int = SUCCESS_SEED_BASE) -> int:
    """Env seed of success-table `episode` of the `task_number`-th task of a suite."""
    return first_seed + SEEDS_PER_TASK * task_number + episode


def _get_policy(name: str):
    if name not in _POLICY_CACHE:
        from pfd_gym.policies.checkpoints import load_reference_policy

        _POLICY_CACHE[name] = load_reference_policy(name)
    return _POLICY_CACHE[name]


def run_episode(env, policy, preprocessor, postprocessor, seed: int) -> tuple[bool, int]:
    """One closed-loop episode of a lerobot policy on a pfd_gym env; (success, steps)."""
    import torch

    from pfd_gym.policies import to_policy_batch

    obs, info = env.reset(seed=seed)
    policy.reset()
    torch.manual_seed(seed)
    task = env.unwrapped.task_description
    steps = 0
    success = False
    while True:
        batch = to_policy_batch({k: v[None] for k, v in obs.items()}, preprocessor, task)
        with torch.inference_mode():
            action = postprocessor(policy.select_action(batch))
        obs, _, terminated, truncated, info = env.step(action[0].cpu().numpy())
        steps += 1
        success = success or bool(info["is_success"])
        if terminated or truncated:
            return success, steps


def variant_runner(policy, perturbation: dict):
    """``run(seed, k)``: a context in which ``policy`` acts as PFD's perturbed variant k of episode ``seed``.

    ``perturbation`` holds PFD's settings (sigma, num_variants, rank, targets,
    seed); the factors are the ones a PFD monitor draws for that episode, so
    the policy executed is one of the variants the monitor compares.  The
    low-rank paths are hooks removed when the block ends, even on an
    exception; the weights are never written.
    """
    from pfd_gym.monitors import PFD
    from pfd_gym.perturb.lowrank import perturbed

    monitor = PFD(policy, **perturbation)

    def run(seed: int, k: int):
        if not 1 <= k < monitor.num_variants:
            raise ValueError(f"variant {k} out of range 1..{monitor.num_variants - 1}")
        monitor.reset(seed=seed)
        return perturbed(policy, monitor.factors, range(k, k + 1), batch_dim=monitor.batch_dims)

    return run


def evaluate_job(job: dict) -> dict:
    """Evaluate one (policy, task, shift) over its seeds; returns per-episode results.

    With ``job["perturbation"]`` (PFD's settings, see :func:`variant_runner`)
    episode i runs perturbed variant ``1 + i % (K - 1)`` of its seed's
    factors instead of the policy itself.
    """
    import gymnasium as gym
    import torch

    import pfd_gym.envs  # noqa: F401

    warnings.filterwarnings("ignore")
    torch.set_num_threads(job["threads"])
    policy, pre, post = _get_policy(job["policy"])
    perturbation = job.get("perturbation")
    variant = variant_runner(policy, perturbation) if perturbation else None
    env = gym.make(
        ENV_ID,
        task=job["task"],
        shift=job["shift"],
        strength=job["strength"],
        image_size=job["image_size"],
        max_episode_steps=job["max_episode_steps"],
    )
    results = []
    try:
        for i, seed in enumerate(job["seeds"]):
            if variant is None:
                ok, steps = run_episode(env, policy, pre, post, seed)
                results.append({"seed": seed, "success": ok, "steps": steps})
                continue
            k = 1 + i % (int(perturbation["num_variants"]) - 1)
            with variant(seed, k):
                ok, steps = run_episode(env, policy, pre, post, seed)
            results.append({"seed": seed, "success": ok, "steps": steps, "variant": k})
    finally:
        env.close()
    return {**{k: v for k, v in job.items() if k != "seeds"}, "episodes": results}


def evaluate(
    policies: list[str],
    suite: str = "mw4",
    shifts: list[str] = list(SHIFTS),
    episodes: int = 60,
    strengths: dict[str, float] | None = None,
    first_seed: int = SUCCESS_SEED_BASE,
    max_episode_steps: int = 200,
    workers: int = 1,
    threads: int = 1,
    progress: bool = True,
    done: list[dict] | None = None,
    on_result=None,
    perturbation: dict | None = None,
) -> list[dict]:
    """Run every (policy, shift, task) job; returns the job results (see `evaluate_job`).

    ``perturbation`` (PFD's settings) runs perturbed variants instead of the
    policies (`pfd_gym.sigma_rule`).

    `done` holds results of an earlier, interrupted run: jobs found there (same
    policy, task, shift, strength, seeds, sizes) are not run again. `on_result`
    is called with the results so far after every finished job.
    """
    from tqdm import tqdm

    from pfd_gym.envs import DEFAULT_STRENGTH, suite_tasks
    from pfd_gym.policies.checkpoints import training_record

    tasks = suite_tasks(suite)
    per_task = math.ceil(episodes / len(tasks))
    strengths = dict(strengths or {})
    jobs = []
    for name in policies:
        image_size = 64
        rec = training_record(name)
        if rec.get("image_size"):
            image_size = int(rec["image_size"])
        for shift in shifts:
            strength = 0.0 if shift == "none" else strengths.get(shift, DEFAULT_STRENGTH[shift])
            for j, task in enumerate(tasks):
                jobs.append(
                    dict(
                        policy=name,
                        suite=suite,
                        task=task,
                        shift=shift,
                        strength=strength,
                        image_size=image_size,
                        max_episode_steps=max_episode_steps,
                        threads=threads,
                        seeds=[success_seed(j, e, first_seed) for e in range(per_task)],
                        **({"perturbation": dict(perturbation)} if perturbation else {}),
                    )
                )
    previous = {_job_key(r): r for r in done or []}
    keys = [_job_key(j) for j in jobs]
    out = [previous[k] for k in keys if k in previous]
    jobs = [j for j, k in zip(jobs, keys) if k not in previous]
    bar = tqdm(total=(len(jobs) + len(out)) * per_task, initial=len(out) * per_task, desc="episodes",
               unit="ep", disable=not progress)
    if workers <= 1:
        for job in jobs:
            bar.set_postfix(policy=job["policy"], shift=job["shift"], task=job["task"])
            res = evaluate_job(job)
            out.append(res)
            bar.update(len(res["episodes"]))
            if on_result:
                on_result(out)
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(workers) as pool:
            for res in pool.imap_unordered(evaluate_job, jobs):
                out.append(res)
                bar.update(len(res["episodes"]))
                bar.set_postfix(policy=res["policy"], shift=res["shift"], task=res["task"])
                if on_result:
                    on_result(out)
    bar.close()
    return out


def _job_key(job: dict) -> tuple:
    seeds = job["seeds"] if "seeds" in job else [e["seed"] for e in job["episodes"]]
    return (job["policy"], job["task"], job["shift"], float(job["strength"]), int(job["image_size"]),
            int(job["max_episode_steps"]), tuple(seeds), json.dumps(job.get("perturbation"), sort_keys=True))


def _rate(episodes: list[dict]) -> float:
    return 100.0 * float(np.mean([e["success"] for e in episodes])) if episodes else float("nan")


def markdown_tables(results: list[dict]) -> str:
    """Suite-average table (policy x shift, with episode counts) and a per-task table."""
    by_cell: dict = defaultdict(list)
    by_task: dict = defaultdict(list)
    strengths: dict = {}
    policies, shifts, tasks = [], [], []
    for r in results:
        for lst, v in ((policies, r["policy"]), (shifts, r["shift"]), (tasks, r["task"])):
            if v not in lst:
                lst.append(v)
        by_cell[r["policy"], r["shift"]].extend(r["episodes"])
        by_task[r["policy"], r["shift"], r["task"]].extend(r["episodes"])
        strengths[r["shift"]] = r["strength"]
    shifts.sort(key=lambda s: SHIFTS.index(s) if s in SHIFTS else 99)
    suite = results[0]["suite"] if results else "?"
    head = [f"{s} ({strengths[s]:g})" if s != "none" else s for s in shifts]
    lines = [f"Success rate (%) on suite `{suite}`, shift (strength); episodes per cell in brackets.", ""]
    lines.append("| policy | " + " | ".join(head) + " |")
    lines.append("|---|" + "---|" * len(shifts))
    for p in policies:
        cells = []
        for s in shifts:
            eps = by_cell[p, s]
            cells.append(f"{_rate(eps):.0f} [{len(eps)}]")
        lines.append(f"| {p} | " + " | ".join(cells) + " |")
    lines += ["", "Per task (%):", ""]
    lines.append("| policy | task | " + " | ".join(shifts) + " |")
    lines.append("|---|---|" + "---|" * len(shifts))
    for p in policies:
        for t in tasks:
            cells = [f"{_rate(by_task[p, s, t]):.0f}" for s in shifts]
            lines.append(f"| {p} | {t} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _parse_strengths(text: str | None) -> dict[str, float]:
    if not text:
        return {}
    out = {}
    for item in text.split(","):
        key, _, value = item.partition("=")
        out[key.strip()] = float(value)
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policies", default="smolvla_mw4,act_mw4", help="comma-separated checkpoint names or dirs")
    parser.add_argument("--suite", default="mw4")
    parser.add_argument("--shifts", default=",".join(SHIFTS))
    parser.add_argument("--episodes", type=int, default=60, help="per suite and shift (split over the tasks)")
    parser.add_argument("--strength", default=None, help="e.g. pos=0.5,env=1.0 (default: the env's defaults)")
    parser.add_argument("--first-seed", type=int, default=SUCCESS_SEED_BASE)
    parser.add_argument("--max-episode-steps", type=int, default=200)
    parser.add_argument("--workers", type=int, default=1, help="parallel processes")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per process")
    parser.add_argument("--json", default=None, help="write every episode's outcome here")
    args = parser.parse_args(argv)

    start = time.perf_counter()
    done, on_result = [], None
    if args.json:
        path = Path(args.json)
        if path.exists():
            done = json.loads(path.read_text()).get("results", [])

        def on_result(results):
            from pfd_gym.files import write_json  # atomic: an interrupted write keeps the last file

            write_json(path, {"args": vars(args), "results": results})

    results = evaluate(
        args.policies.split(","),
        suite=args.suite,
        shifts=args.shifts.split(","),
        episodes=args.episodes,
        strengths=_parse_strengths(args.strength),
        first_seed=args.first_seed,
        max_episode_steps=args.max_episode_steps,
        workers=args.workers,
        threads=args.threads,
        done=done,
        on_result=on_result,
    )
    table = markdown_tables(results)
    print(table)
    print(f"\n({time.perf_counter() - start:.0f} s)")
    if on_result:
        on_result(results)


if __name__ == "__main__":
    main()
