"""SIGKILL a monitored recording at random moments, recover it each time, and check that nothing finished was lost.

    python benchmarks/bench_kill_recovery.py --kills 20                  # pfd-collect and lerobot-rollout --monitor
    python benchmarks/bench_kill_recovery.py --kills 20 --only collect --seed 1

``pfd-collect`` (the tiny random SmolVLA, 2 tasks x 3 episodes of 16 steps):
one uninterrupted run is the reference. Then a run is started, killed with
SIGKILL at a random moment (a fifth of the kills in the first 3 s of start-up,
the others at a uniform moment of the recording, counted from the durable
checkpoint's first write and as long as the reference's recording, so episodes,
saves and the final write are all hit), recovered with
`pfd_gym.data.durable.recover_dataset`, loaded with ``LeRobotDataset`` and
compared with the reference, then continued with ``--resume`` and killed
again, until the run completes; a completed run is compared whole and a new
one begins. Every kill checks: the dataset loads; it holds at least every
episode the killed process had reported finished (its progress bar); each of
them is the reference's, every column of every frame (images, score columns);
and the run that completes after resumes is the reference dataset exactly.

``lerobot-rollout --monitor pfd`` (episodic, the Meta-World robot, a tiny
SmolVLA checkpoint, 5 episodes of 30 steps): lerobot-rollout draws its noise
from an unseeded generator, so there is no frame-exact reference. Every kill
checks that the dataset loads after recovery, holds at least the episodes
lerobot had logged as finished, that the plugin's ``pfd_rollout.json`` lists
the same episodes, and that the frames of the episodes kept are not changed
by later recoveries and resumes.

Prints one Markdown row per kill and a summary; ``--json`` writes them.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import pfd_gym.data.video  # noqa: F401  (lerobot's torchcodec fallback warning in one line)

COLLECT_TASKS = "drawer-open-v3,handle-press-v3"
COLLECT_EPISODES_PER_TASK = 3
COLLECT_STEPS = 16
ROLLOUT_EPISODES = 5
ROLLOUT_STEPS = 30


def _env(run: Path) -> dict:
    return dict(os.environ, HF_HUB_OFFLINE="1", HF_LEROBOT_HOME=str(run / "hf_lerobot"), TQDM_MININTERVAL="0")


def collect_cmd(root: Path, resume: bool) -> list[str]:
    return [sys.executable, "-m", "pfd_gym.data.collect_cli", "--policy", "tiny-random-smolvla", "--tasks", COLLECT_TASKS,
            "--episodes-per-task", str(COLLECT_EPISODES_PER_TASK), "--max-episode-steps", str(COLLECT_STEPS),
            "--root", str(root), "--resume" if resume else "--overwrite"]


def rollout_cmd(checkpoint: Path, run: Path, resume: bool) -> list[str]:
    lerobot_rollout = shutil.which("lerobot-rollout", path=str(Path(sys.executable).parent))
    return [lerobot_rollout, f"--policy.path={checkpoint}", "--policy.device=cpu", "--robot.type=metaworld",
            "--robot.task=drawer-open-v3", "--robot.seed=100", f"--robot.calibration_dir={run / 'calibration'}",
            "--dataset.repo_id=local/rollout_mw", f"--dataset.root={run / 'ds'}",
            "--dataset.single_task=open the drawer", "--dataset.push_to_hub=false", "--dataset.video=false",
            "--dataset.fps=30", "--fps=30", "--play_sounds=false", "--return_to_initial_position=false",
            "--strategy.type=episodic", f"--robot.episode_length={ROLLOUT_STEPS}",
            f"--dataset.num_episodes={ROLLOUT_EPISODES}", "--dataset.episode_time_s=600", "--dataset.reset_time_s=0",
            "--monitor", "pfd", *(["--resume=true"] if resume else [])]


def tiny_checkpoint(out: Path) -> Path:
    """A tiny random-weight SmolVLA saved as lerobot saves a trained one (as the plugin tests' checkpoint)."""
    import torch

    from pfd_gym.policies import make_policy_from_config, make_processors, tiny_smolvla_config

    torch.manual_seed(0)
    config = tiny_smolvla_config()
    policy = make_policy_from_config(config)
    pre, post = make_processors(config)
    for obj in (policy, pre, post):
        obj.save_pretrained(out)
    return out


def _mtime(path: Path) -> int | None:
    try:
        return path.stat().st_mtime_ns
    except OSError:
        return None


def run_killed(cmd: list[str], env: dict, delay: float | None, log: Path, after: Path | None = None,
               ) -> tuple[bool, float, float | None]:
    """Run `cmd`; SIGKILL it `delay` s after it starts, or `delay` s after it (re)writes the file `after` (the
    durable checkpoint, written when the recording starts); None: let it finish.

    Returns (finished by itself, seconds it ran, seconds until `after` was written, or None)."""
    t0 = time.perf_counter()
    log.parent.mkdir(parents=True, exist_ok=True)
    seen = None
    with open(log, "ab") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env)
        if after is not None:
            mark = _mtime(after)
            while proc.poll() is None and _mtime(after) == mark:
                time.sleep(0.01)
            seen = time.perf_counter() - t0 if _mtime(after) != mark else None
        try:
            proc.wait(timeout=delay)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            return False, time.perf_counter() - t0, seen
    if proc.returncode != 0:
        raise RuntimeError(f"{cmd[0]} exited with {proc.returncode}; see {log}")
    return True, time.perf_counter() - t0, seen


#: share of the kills that hit the start-up (before the recording's first checkpoint); the others hit a uniform
#: moment of the recording itself (episodes, saves, the final write)
STARTUP_SHARE = 0.2
STARTUP_S = 3.0


def kill_moment(rng: random.Random, recording_s: float) -> tuple[str, float]:
    """(phase, delay): ("start-up", s after the start) or ("recording", s after the first checkpoint)."""
    if rng.random() < STARTUP_SHARE:
        return "start-up", rng.uniform(0.0, STARTUP_S)
    return "recording", rng.uniform(0.0, recording_s)


def frames(root: Path, repo_id: str) -> list[dict]:
    """Every frame of the dataset at `root`, as plain numpy values."""
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset(repo_id, root=root)
    table = ds.hf_dataset.with_format("numpy")
    rows = [table[i] for i in range(len(table))]
    return [{k: np.asarray(v) for k, v in row.items()} for row in rows]


def episodes_of(rows: list[dict], n: int) -> list[dict]:
    return [r for r in rows if int(r["episode_index"]) < n]


def same_frames(a: list[dict], b: list[dict]) -> bool:
    return len(a) == len(b) and all(x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x)
                                    for x, y in zip(a, b))


def reported_collect_episodes(log_text: str) -> int:
    """Episodes pfd-collect's progress bar had counted (it counts an episode once it is durable)."""
    counts = [int(m) for m in re.findall(r"collect:\s+\d+%\|[^|]*\|\s*(\d+)/", log_text)]
    return max(counts, default=0)


def reported_rollout_episodes(log_text: str) -> int:
    """Episodes lerobot-rollout had saved: it logs "Recording episode k" once episode k-1 is saved."""
    counts = [int(m) for m in re.findall(r"Recording episode (\d+)", log_text)]
    return max(counts, default=0)


def kill_collect(kills: int, rng: random.Random, work: Path) -> list[dict]:
    from pfd_gym.data.durable import CHECKPOINT, recover_dataset

    repo = "pfd_gym/ds"
    reference_root = work / "reference" / "ds"
    _, seconds, started = run_killed(collect_cmd(reference_root, resume=False), _env(work / "reference"), None,
                                     work / "reference.log", after=reference_root / CHECKPOINT)
    recording_s = seconds - started
    reference = frames(reference_root, repo)
    rows, run_no, resume = [], 0, False
    run = work / f"collect_{run_no}"
    while sum(r["kill"] is not None for r in rows) < kills:
        phase, delay = kill_moment(rng, recording_s)
        log = run / "log.txt"
        run.mkdir(parents=True, exist_ok=True)
        before = log.read_text() if log.exists() else ""
        finished, seconds, _ = run_killed(collect_cmd(run / "ds", resume), _env(run), delay, log,
                                          after=None if phase == "start-up" else run / "ds" / CHECKPOINT)
        if finished:
            ok = same_frames(frames(run / "ds", repo), reference)
            rows.append({"recorder": "pfd-collect", "kill": None, "phase": phase, "delay_s": round(delay, 2),
                         "completed": True,
                         "reported": None, "recovered": None, "frames_equal": ok})
            if not ok:
                raise AssertionError(f"the completed run {run} differs from the reference")
            run_no, resume = run_no + 1, False
            run = work / f"collect_{run_no}"
            continue
        text = log.read_text()[len(before):]
        reported = reported_collect_episodes(text)
        if not (run / "ds" / CHECKPOINT).is_file():
            recovered, ok = 0, True  # killed before the recording started: nothing to recover
        else:
            recovered = recover_dataset(run / "ds").episodes
            got = frames(run / "ds", repo) if recovered else []
            ok = same_frames(got, episodes_of(reference, recovered))
        row = {"recorder": "pfd-collect", "kill": sum(r["kill"] is not None for r in rows) + 1, "phase": phase,
               "delay_s": round(delay, 2), "completed": False, "reported": reported, "recovered": recovered,
               "frames_equal": ok}
        rows.append(row)
        if recovered < row["reported"] or not ok:
            raise AssertionError(f"kill {row}: a finished episode was lost or changed ({run})")
        resume = True  # --resume continues whatever the kill left, or starts afresh where nothing was recorded
    return [r for r in rows if r["kill"] is not None]


def kill_rollout(kills: int, rng: random.Random, work: Path, checkpoint: Path) -> list[dict]:
    from pfd_gym.data.durable import CHECKPOINT, recover_dataset

    repo = "local/rollout_mw"
    probe = work / "rollout_probe"  # an uninterrupted run: how long its recording takes
    probe.mkdir(parents=True)
    _, seconds, started = run_killed(rollout_cmd(checkpoint, probe, resume=False), _env(probe), None,
                                     probe / "log.txt", after=probe / "ds" / CHECKPOINT)
    recording_s = seconds - started
    rows, run_no, resume, kept = [], 0, False, []
    run = work / f"rollout_{run_no}"
    while len(rows) < kills:
        run.mkdir(parents=True, exist_ok=True)
        phase, delay = kill_moment(rng, recording_s)
        log = run / "log.txt"
        before = log.read_text() if log.exists() else ""
        finished, _, _ = run_killed(rollout_cmd(checkpoint, run, resume), _env(run), delay, log,
                                    after=None if phase == "start-up" else run / "ds" / CHECKPOINT)
        text = log.read_text()[len(before):]
        if finished:
            run_no, resume, kept = run_no + 1, False, []
            run = work / f"rollout_{run_no}"
            continue
        reported = reported_rollout_episodes(text)  # absolute: lerobot counts the resumed dataset's episodes
        if not (run / "ds" / "meta" / "pfd_gym_durable.json").is_file():
            recovered, ok, consistent = 0, True, True
        else:
            recovered = recover_dataset(run / "ds").episodes
            got = frames(run / "ds", repo) if recovered else []
            ok = same_frames(episodes_of(got, len({int(r["episode_index"]) for r in kept})), kept)
            record = json.loads((run / "ds" / "pfd_rollout.json").read_text()) if recovered else {"episodes": []}
            consistent = [e["episode_index"] for e in record["episodes"]] == list(range(recovered))
            kept = got
        row = {"recorder": "lerobot-rollout", "kill": len(rows) + 1, "phase": phase, "delay_s": round(delay, 2),
               "completed": False,
               "reported": reported, "recovered": recovered, "frames_equal": ok and consistent}
        rows.append(row)
        if recovered < row["reported"] or not (ok and consistent):
            raise AssertionError(f"kill {row}: a finished episode was lost or changed ({run})")
        if recovered == 0:
            shutil.rmtree(run / "ds", ignore_errors=True)  # nothing to resume: --resume=true is refused there
            resume = False
        else:
            resume = True
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| recorder | kill | during | at (s) | episodes reported finished | episodes recovered | frames equal |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['recorder']} | {r['kill']} | {r['phase']} | {r['delay_s']} | {r['reported']} | "
                     f"{r['recovered']} | {'yes' if r['frames_equal'] else 'NO'} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kills", type=int, default=20, help="kills per recorder")
    parser.add_argument("--only", choices=("collect", "rollout"), default=None)
    parser.add_argument("--seed", type=int, default=0, help="seeds the kill delays")
    parser.add_argument("--work", default=None, help="working directory (default: a temporary one)")
    parser.add_argument("--json", default=None, help="write the rows here")
    args = parser.parse_args(argv)
    rng = random.Random(args.seed)
    work = Path(args.work or tempfile.mkdtemp(prefix="pfd_kill_"))
    rows = []
    t0 = time.perf_counter()
    if args.only in (None, "collect"):
        rows += kill_collect(args.kills, rng, work / "collect")
    if args.only in (None, "rollout"):
        checkpoint = tiny_checkpoint(work / "policy")
        rows += kill_rollout(args.kills, rng, work / "rollout", checkpoint)
    print(table(rows))
    by = {}
    for r in rows:
        by.setdefault(r["recorder"], []).append(r)
    for name, rs in by.items():
        print(f"{name}: {len(rs)} kills, {sum(r['frames_equal'] for r in rs)} with every finished episode kept "
              f"unchanged, {sum(r['recovered'] for r in rs)} episodes recovered in all")
    print(f"wall time {time.perf_counter() - t0:.0f} s")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main()
