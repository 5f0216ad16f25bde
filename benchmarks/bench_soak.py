"""Soak: a monitored asynchronous control loop run for a long time, watched for growth.

    python benchmarks/bench_soak.py --minutes 60 --out docs/bench/soak     # the docs' run
    python benchmarks/bench_soak.py --minutes 2 --out /tmp/soak            # a short look

The tiny SmolVLA (random weights, chunks of 10, 5 executed) drives
``pfd_gym/MetaWorld-v0`` (64 px) through ``PFDMonitorWrapper(...,
asynchronous=True)``, PFD with K = 5, episode after episode of 100 steps, each
with new factors (a new seed per episode), for ``--minutes`` of wall time, at
``--fps`` control steps per second (each step lasts one control period, as on a
robot that executes the action; the env itself steps much faster).
Every ``--sample-s`` seconds it records the process's resident memory
(``VmRSS``), its thread count and open file descriptors, the worker's backlog
(inferences whose scores are not in yet, ``pfd_pending``), and, over the
inferences since the last sample, the critical-path latency: the wall time of
``select_action`` on the steps that computed a new chunk (what the robot waits
for).

Writes ``soak.json`` (every sample), ``soak.png`` (the four series over time)
and ``soak.md`` (a table per tenth of the run, and the growth verdict). The
verdict compares the last tenth with the second (the first holds the
allocator's and torch's warm-up): resident memory may grow by at most
``--max-rss-growth-mb``, threads and file descriptors not at all, the
backlog's mean by at most half an inference and its maximum not at all, and the median latency of the last
tenth stays within ``--max-latency-ratio`` of the middle tenths' median (not of one tenth: on a shared machine
the latency follows the load of the other jobs, which each sample records as the 1-minute load average).
Exit status 1 when any grows. ``--from-json soak.json`` re-renders a finished run.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import threading
import time
from pathlib import Path

import numpy as np


def proc_status() -> dict:
    fields = {}
    with open("/proc/self/status") as f:
        for line in f:
            key, _, value = line.partition(":")
            if key in ("VmRSS", "Threads"):
                fields[key] = int(value.split()[0])
    return {"rss_mb": fields.get("VmRSS", 0) / 1024, "threads": fields.get("Threads", threading.active_count()),
            "fds": len(os.listdir("/proc/self/fd")), "load_1min": os.getloadavg()[0]}


def soak(minutes: float, sample_s: float, fps: float = 30.0, episode_steps: int = 100, seed: int = 0) -> list[dict]:
    import gymnasium as gym
    import torch
    from tqdm import tqdm

    import pfd_gym.envs  # noqa: F401
    from pfd_gym import PFD, PFDMonitorWrapper
    from pfd_gym.policies import make_policy_from_config, make_processors, tiny_smolvla_config, to_policy_batch

    torch.manual_seed(seed)
    config = tiny_smolvla_config(chunk_size=10, n_action_steps=5)
    policy, (pre, post) = make_policy_from_config(config), make_processors(config)
    policy.eval()
    env = gym.make("pfd_gym/MetaWorld-v0", task="drawer-open-v3", max_episode_steps=episode_steps)
    env = PFDMonitorWrapper(env, policy, PFD(policy, sigma=0.5, num_variants=5), threshold=math.inf, asynchronous=True)
    samples: list[dict] = []
    latencies: list[float] = []
    backlog: list[int] = []
    t0 = time.perf_counter()
    next_sample = t0
    end = t0 + 60 * minutes
    episode = inferences = steps = 0
    bar = tqdm(total=int(60 * minutes), desc="soak", unit="s")
    try:
        while time.perf_counter() < end:
            obs, info = env.reset(seed=seed + episode)
            policy.reset()
            done = False
            while not done:
                tick = time.perf_counter()
                batch = to_policy_batch({k: v[None] for k, v in obs.items()}, pre, info["task"])
                queued = len(policy._queues["action"]) if hasattr(policy, "_queues") else 1
                start = time.perf_counter()
                with torch.inference_mode():
                    action = post(policy.select_action(batch))
                if queued == 0:  # this step computed a chunk: the robot waited for it
                    latencies.append(time.perf_counter() - start)
                    inferences += 1
                obs, _, terminated, truncated, info = env.step(action[0].numpy())
                backlog.append(info["pfd_pending"])
                steps += 1
                done = terminated or truncated
                if fps > 0:  # the robot executes the action for one control period
                    time.sleep(max(0.0, tick + 1.0 / fps - time.perf_counter()))
                now = time.perf_counter()
                if now >= next_sample:
                    lat = np.asarray(latencies) * 1000 if latencies else np.asarray([np.nan])
                    samples.append({"t_s": now - t0, "episodes": episode, "inferences": inferences, "steps": steps,
                                    **proc_status(), "backlog_mean": float(np.mean(backlog)) if backlog else 0.0,
                                    "backlog_max": int(max(backlog, default=0)),
                                    "latency_p50_ms": float(np.percentile(lat, 50)),
                                    "latency_p95_ms": float(np.percentile(lat, 95)),
                                    "latency_p99_ms": float(np.percentile(lat, 99))})
                    latencies, backlog = [], []
                    next_sample = now + sample_s
                    bar.n = int(now - t0)
                    bar.refresh()
            episode += 1
    finally:
        bar.close()
        env.close()
    return samples


#: lerobot-rollout's own entry point with two probes of the plugin's RolloutMonitor: each policy tick of the
#: inference engine is timed (those that started a new chunk are the critical path), and the monitor is kept
#: for a sampler thread that reads the worker's backlog; the samples go to a JSON-lines file
ROLLOUT_RUNNER = r"""import json, os, signal, sys, threading, time
OUT, SAMPLE_S, SECONDS = sys.argv.pop(1), float(sys.argv.pop(1)), float(sys.argv.pop(1))
sys.argv[0] = "lerobot-rollout"  # before the plugin is imported: it hooks lerobot-rollout at import
sys.path.insert(0, os.getcwd())
from benchmarks.bench_soak import proc_status
import lerobot_env_pfd_gym.rollout_hooks as rh

state = {"monitor": None, "latencies": [], "inferences": 0, "ticks": 0}
original_attach = rh.RolloutMonitor.attach

def attach(self, ctx, strategy, strategy_type):
    original_attach(self, ctx, strategy, strategy_type)
    engine, runner = ctx.policy.inference, self.tap.runner
    get_action = engine.get_action

    def timed(obs_frame):
        before = runner._count
        t0 = time.perf_counter()
        action = get_action(obs_frame)
        if runner._count != before:
            state["latencies"].append(time.perf_counter() - t0)
            state["inferences"] += 1
        state["ticks"] += 1
        return action

    engine.get_action = timed
    state["monitor"] = self

rh.RolloutMonitor.attach = attach

def sample():
    import numpy as np
    t0 = time.perf_counter()
    with open(OUT, "w") as f:
        while True:
            time.sleep(SAMPLE_S)
            if time.perf_counter() - t0 > SECONDS:  # the end: lerobot-rollout stops on SIGINT, saving what it has
                os.kill(os.getpid(), signal.SIGINT)
                return
            m = state["monitor"]
            lat, state["latencies"] = state["latencies"], []
            lat = np.asarray(lat) * 1000 if lat else np.asarray([np.nan])
            backlog = m.tap.outstanding if m is not None and m.tap is not None else 0
            row = {"t_s": time.perf_counter() - t0, "episodes": len(m.episodes) if m else 0,
                   "inferences": state["inferences"], "steps": state["ticks"], **proc_status(),
                   "backlog_mean": float(backlog), "backlog_max": int(backlog),
                   "latency_p50_ms": float(np.percentile(lat, 50)), "latency_p95_ms": float(np.percentile(lat, 95)),
                   "latency_p99_ms": float(np.percentile(lat, 99))}
            f.write(json.dumps(row) + "\n")
            f.flush()

threading.Thread(target=sample, daemon=True).start()
from lerobot.scripts.lerobot_rollout import main
main()
"""


def soak_rollout(minutes: float, sample_s: float, work: Path) -> list[dict]:
    """lerobot-rollout --monitor pfd --monitor.async=true (episodic, the Meta-World robot, a tiny SmolVLA
    checkpoint, 100-step episodes at 30 fps) for `minutes`, sampled by `ROLLOUT_RUNNER`."""
    import shutil
    import subprocess
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from benchmarks.bench_kill_recovery import tiny_checkpoint

    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    checkpoint = tiny_checkpoint(work / "policy")
    samples_file = work / "samples.jsonl"
    cmd = [sys.executable, "-c", ROLLOUT_RUNNER, str(samples_file), str(sample_s), str(60 * minutes),
           f"--policy.path={checkpoint}",
           "--policy.device=cpu", "--robot.type=metaworld", "--robot.task=drawer-open-v3",
           f"--robot.calibration_dir={work / 'calibration'}", "--robot.episode_length=100",
           "--dataset.repo_id=local/rollout_soak", f"--dataset.root={work / 'ds'}", "--dataset.single_task=soak",
           "--dataset.push_to_hub=false", "--dataset.video=false", "--dataset.fps=30", "--fps=30",
           "--play_sounds=false", "--return_to_initial_position=false", "--strategy.type=episodic",
           "--dataset.num_episodes=100000", "--dataset.episode_time_s=600", "--dataset.reset_time_s=0",
           "--monitor", "pfd", "--monitor.async=true"]
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_LEROBOT_HOME=str(work / "hf_lerobot"))
    with open(work / "log.txt", "w") as log:
        subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, check=True, cwd=Path(__file__).parents[1])
    return [json.loads(line) for line in samples_file.read_text().splitlines()]


def tenths(samples: list[dict]) -> list[dict]:
    """The samples in ten equal spans of time: medians of each column."""
    t_end = samples[-1]["t_s"]
    rows = []
    for i in range(10):
        part = [s for s in samples if i * t_end / 10 <= s["t_s"] <= (i + 1) * t_end / 10 + 1e-9]
        if not part:
            continue
        row = {"span": f"{i * t_end / 600:.1f}-{(i + 1) * t_end / 600:.1f} min"}
        for key in ("rss_mb", "threads", "fds", "backlog_mean", "latency_p50_ms", "latency_p95_ms", "latency_p99_ms",
                    "load_1min"):
            values = [s[key] for s in part if key in s]
            row[key] = float(np.nanmedian(values)) if values else math.nan
        row["backlog_max"] = max(s["backlog_max"] for s in part)
        row["inferences"] = part[-1]["inferences"]
        rows.append(row)
    return rows


def verdict(rows: list[dict], max_rss_growth_mb: float, max_latency_ratio: float) -> dict:
    second, last = rows[1], rows[-1]
    middle_p50 = float(np.median([r["latency_p50_ms"] for r in rows[1:-1]]))
    checks = {
        "rss_growth_mb": (last["rss_mb"] - second["rss_mb"], last["rss_mb"] - second["rss_mb"] <= max_rss_growth_mb),
        "thread_growth": (last["threads"] - second["threads"], last["threads"] <= second["threads"]),
        "fd_growth": (last["fds"] - second["fds"], last["fds"] <= second["fds"]),
        "backlog_mean_growth": (last["backlog_mean"] - second["backlog_mean"],
                                last["backlog_mean"] <= second["backlog_mean"] + 0.5),
        "backlog_max_growth": (last["backlog_max"] - second["backlog_max"], last["backlog_max"] <= second["backlog_max"]),
        # against the middle of the run, not one tenth: on a shared machine the latency follows the load beside it
        "latency_p50_ratio": (last["latency_p50_ms"] / middle_p50, last["latency_p50_ms"] <= max_latency_ratio * middle_p50),
    }
    return {k: {"value": round(float(v), 4), "ok": bool(ok)} for k, (v, ok) in checks.items()}


def markdown(rows: list[dict], checks: dict, samples: list[dict]) -> str:
    head = ("| span | inferences (cum.) | RSS (MB) | threads | fds | backlog mean / max | latency p50 / p95 / p99 (ms) "
            "| machine load (1 min) |\n|---|---|---|---|---|---|---|---|")
    lines = [head]
    for r in rows:
        load = "-" if np.isnan(r.get("load_1min", np.nan)) else f"{r['load_1min']:.1f}"
        lines.append(f"| {r['span']} | {r['inferences']} | {r['rss_mb']:.1f} | {r['threads']:.0f} | {r['fds']:.0f} | "
                     f"{r['backlog_mean']:.2f} / {r['backlog_max']} | {r['latency_p50_ms']:.1f} / "
                     f"{r['latency_p95_ms']:.1f} / {r['latency_p99_ms']:.1f} | {load} |")
    last = samples[-1]
    lines.append("")
    lines.append(f"{last['t_s'] / 60:.1f} min, {last['episodes']} episodes, {last['inferences']} inferences, "
                 f"{last['steps']} env steps. Last tenth against the second (latency: against the median of the middle "
                 f"tenths): " + "; ".join(
                     f"{k} {v['value']} ({'ok' if v['ok'] else 'GROWS'})" for k, v in checks.items()))
    return "\n".join(lines) + "\n"


TITLES = {"wrapper": "Asynchronous PFD (K = 5) on the tiny SmolVLA, PFDMonitorWrapper",
          "rollout": "lerobot-rollout --monitor pfd --monitor.async=true, tiny SmolVLA, Meta-World robot"}


def plot(samples: list[dict], path: Path, title: str = TITLES["wrapper"]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.array([s["t_s"] for s in samples]) / 60
    fig, axes = plt.subplots(4, 1, figsize=(7, 8), sharex=True)
    axes[0].plot(t, [s["rss_mb"] for s in samples])
    axes[0].set_ylabel("RSS (MB)")
    axes[1].plot(t, [s["threads"] for s in samples], label="threads")
    axes[1].plot(t, [s["fds"] for s in samples], label="open fds")
    axes[1].legend(loc="upper right")
    axes[1].set_ylabel("count")
    axes[2].plot(t, [s["backlog_mean"] for s in samples], label="mean")
    axes[2].plot(t, [s["backlog_max"] for s in samples], label="max", alpha=0.6)
    axes[2].set_ylabel("backlog (inferences)")
    axes[2].legend(loc="upper right")
    for q in ("p50", "p95", "p99"):
        axes[3].plot(t, [s[f"latency_{q}_ms"] for s in samples], label=q)
    axes[3].set_ylabel("critical path (ms)")
    axes[3].set_xlabel("minutes")
    axes[3].legend(loc="upper right")
    load = [s.get("load_1min") for s in samples]
    if all(x is not None for x in load):
        twin = axes[3].twinx()
        twin.plot(t, load, color="grey", alpha=0.5, lw=0.8)
        twin.set_ylabel("machine load (1 min)", color="grey")
    for ax in axes:
        ax.set_ylim(bottom=0, top=1.15 * max(line.get_ydata().max() for line in ax.get_lines()))
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=60.0)
    parser.add_argument("--sample-s", type=float, default=10.0)
    parser.add_argument("--fps", type=float, default=30.0, help="control rate: each env step lasts 1/fps s "
                        "(the robot executing the action); 0 runs the loop as fast as it goes")
    parser.add_argument("--out", default="soak_out")
    parser.add_argument("--max-rss-growth-mb", type=float, default=20.0)
    parser.add_argument("--max-latency-ratio", type=float, default=1.5)
    parser.add_argument("--mode", choices=("wrapper", "rollout"), default="wrapper",
                        help="PFDMonitorWrapper in this process, or lerobot-rollout --monitor pfd --monitor.async=true")
    parser.add_argument("--from-json", default=None, help="re-render the table, plot and verdict of a soak.json")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.from_json:
        stored = json.loads(Path(args.from_json).read_text())
        samples, args.minutes = stored["samples"], stored["minutes"]
        args.mode = stored.get("mode", args.mode)
    elif args.mode == "rollout":
        samples = soak_rollout(args.minutes, args.sample_s, out / "run")
    else:
        samples = soak(args.minutes, args.sample_s, args.fps)
    rows = tenths(samples)
    checks = verdict(rows, args.max_rss_growth_mb, args.max_latency_ratio)
    (out / "soak.json").write_text(json.dumps({"samples": samples, "tenths": rows, "checks": checks,
                                               "minutes": args.minutes, "mode": args.mode}, indent=1))
    plot(samples, out / "soak.png", TITLES[args.mode])
    text = markdown(rows, checks, samples)
    (out / "soak.md").write_text(text)
    print(text)
    return 0 if all(c["ok"] for c in checks.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
