"""A monitored episode as lerobot's live view logs it, saved to a Rerun recording and drawn without a display.

    python examples/live_view.py --out docs/img/live_view     # live_view.rrd and live_view.png
    python examples/live_view.py --out /tmp/lv --threshold 0.002 --terminate-on-alarm

Runs ``lerobot-rollout --display_data=true --monitor pfd`` (episodic, the Meta-World robot, ``smolvla_mw4``
or ``--policy``) with one change: lerobot's ``init_rerun``, which spawns the Rerun viewer, writes the
stream to ``<out>.rrd`` instead (``rr.save``), since no display is available here. Everything the viewer
would get goes through lerobot's own ``log_visualization_data``: the camera, the state and action
scalars, and the plugin's ``pfd.score``, ``pfd.threshold``, ``pfd.alarm`` and ``pfd.end_reason``. Open the
recording with ``rerun <out>.rrd``; ``<out>.png`` draws it with matplotlib: the camera at the first alarm
(or the last frame), the score against the threshold, the alarm and the end reason per frame.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np

#: lerobot-rollout's own entry point, its viewer replaced by a file sink
RUNNER = """import sys
import rerun as rr
import lerobot.utils.rerun_visualization as rv
import lerobot.utils.visualization_utils as vu

RRD = sys.argv.pop(1)

def init_rerun(session_name="lerobot_control_loop", ip=None, port=None):
    rv.log_rerun_data.blueprint = None
    rr.init(session_name)
    rr.save(RRD)

rv.init_rerun = vu.init_rerun = init_rerun
sys.argv[0] = "lerobot-rollout"
from lerobot.scripts.lerobot_rollout import main
main()
"""


def rollout_with_recording(rrd: Path, root: Path, policy: str, task: str, steps: int, episodes: int,
                           monitor_args: list[str], env: dict | None = None) -> subprocess.CompletedProcess:
    """Run the monitored episodic rollout with --display_data=true, the stream saved to `rrd`."""
    cmd = [sys.executable, "-c", RUNNER, str(rrd), f"--policy.path={policy}", "--policy.device=cpu",
           "--robot.type=metaworld", f"--robot.task={task}", "--robot.seed=100",
           f"--robot.calibration_dir={root / 'calibration'}", "--dataset.repo_id=local/rollout_live",
           f"--dataset.root={root / 'ds'}", "--dataset.single_task=the task", "--dataset.push_to_hub=false",
           "--dataset.video=false", "--dataset.fps=30", "--fps=30", "--play_sounds=false",
           "--return_to_initial_position=false", "--strategy.type=episodic", f"--robot.episode_length={steps}",
           f"--dataset.num_episodes={episodes}", "--dataset.episode_time_s=600", "--dataset.reset_time_s=0",
           "--display_data=true", "--monitor", "pfd", *monitor_args]
    env = dict(os.environ if env is None else env, HF_HUB_OFFLINE="1")
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900)


def read_recording(rrd: Path) -> dict[str, dict[str, np.ndarray]]:
    """{entity path: {"tick": log ticks, "values": the logged scalars (rows x n) or images}} of a recording."""
    import rerun as rr

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # load_recording: deprecated for an experimental reader in 0.32
        recording = rr.recording.load_recording(str(rrd))
    out: dict[str, dict[str, list]] = {}
    for chunk in recording.chunks():
        batch = chunk.to_record_batch()
        names = batch.schema.names
        entry = out.setdefault(chunk.entity_path, {"tick": [], "values": []})
        ticks = batch.column("log_tick").to_pylist() if "log_tick" in names else [0] * batch.num_rows
        if "Scalars:scalars" in names:
            entry["values"] += batch.column("Scalars:scalars").to_pylist()
            entry["tick"] += ticks
        elif "Image:buffer" in names:
            fmt = batch.column("Image:format").to_pylist()
            for buf, f in zip(batch.column("Image:buffer").to_pylist(), fmt):
                f = f[0] if isinstance(f, list) else f
                entry["values"].append(np.asarray(buf[0] if isinstance(buf[0], list) else buf, np.uint8).reshape(
                    f["height"], f["width"], -1))
            entry["tick"] += ticks
    result = {}
    for path, e in out.items():
        if not e["values"]:
            continue
        order = np.argsort(e["tick"], kind="stable")
        values = [e["values"][i] for i in order]
        result[path] = {"tick": np.asarray(e["tick"])[order],
                        "values": values if isinstance(values[0], np.ndarray) and values[0].ndim == 3
                        else np.asarray(values, dtype=float)}
    return result


def draw(data: dict, png: Path, name: str = "pfd") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pfd_gym.data.columns import END_REASONS

    score = data[f"/observation.{name}.score"]["values"][:, 0]
    alarm = data[f"/observation.{name}.alarm"]["values"][:, 0]
    threshold = data.get(f"/observation.{name}.threshold")
    ends = data[f"/observation.{name}.end_reason"]["values"][:, 0]
    images = next((v["values"] for k, v in data.items() if isinstance(v["values"], list)), None)
    frames = np.arange(len(score))
    first = int(np.argmax(alarm > 0)) if (alarm > 0).any() else len(score) - 1
    fig = plt.figure(figsize=(9, 4.2))
    grid = fig.add_gridspec(2, 2, width_ratios=[1, 2.4], height_ratios=[3, 1])
    ax_img = fig.add_subplot(grid[:, 0])
    if images:
        ax_img.imshow(images[-1])
    ax_img.set_title("observation.images.image (last frame)", fontsize=8)
    ax_img.axis("off")
    ax = fig.add_subplot(grid[0, 1])
    ax.plot(frames, score, label=f"observation.{name}.score (U_t)")
    if threshold is not None:
        ax.plot(frames[: len(threshold["values"])], threshold["values"][:, 0], "--", label=f"observation.{name}.threshold")
    ax.axvline(first, color="red", alpha=0.4, lw=1)
    ax.legend(fontsize=7, loc="upper left")
    ax.set_ylabel("score")
    ax2 = fig.add_subplot(grid[1, 1], sharex=ax)
    ax2.step(frames, alarm, where="post", label=f"{name}.alarm", color="red")
    reasons = [END_REASONS[int(r)] for r in ends if r >= 0]
    ax2.set_yticks([0, 1])
    ax2.set_xlabel("frame (lerobot-rollout's control loop, 30 fps)")
    ax2.set_title(f"{name}.alarm; {name}.end_reason: {', '.join(reasons) or 'running'}", fontsize=8)
    fig.suptitle("lerobot-rollout --display_data=true --monitor pfd, as logged to Rerun (drawn from the recording)",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="live_view", help="prefix of the .rrd and .png written")
    parser.add_argument("--policy", default="smolvla_mw4")
    parser.add_argument("--task", default="drawer-open-v3")
    parser.add_argument("--steps", type=int, default=120)
    parser.add_argument("--threshold", type=float, default=0.002)
    parser.add_argument("--terminate-on-alarm", action="store_true")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    work = out.parent / f".{out.name}_run"
    shutil.rmtree(work, ignore_errors=True)
    rrd = out.with_suffix(".rrd")
    monitor = [f"--monitor.threshold={args.threshold}"] + (["--monitor.terminate_on_alarm=true"]
                                                           if args.terminate_on_alarm else [])
    proc = rollout_with_recording(rrd, work, args.policy, args.task, args.steps, 1, monitor)
    if proc.returncode != 0:
        raise SystemExit(proc.stderr[-3000:])
    draw(read_recording(rrd), out.with_suffix(".png"))
    shutil.rmtree(work, ignore_errors=True)
    print(f"{rrd} ({rrd.stat().st_size / 1e6:.1f} MB; open with: rerun {rrd}) and {out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
