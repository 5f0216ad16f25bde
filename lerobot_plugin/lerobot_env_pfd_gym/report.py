"""The ``monitor`` section of eval_info.json, the score traces file and the score-curve plot.

Traces file ``monitor_traces.json``::

    {"format": "pfd-gym monitor traces v1", "window": 5,
     "thresholds": {"pfd": 0.012 | null},
     "episodes": [{"task_group": "mw4", "task_id": 0, "task": "drawer-open-v3", "episode_ix": 0, "seed": 1000,
                   "success": true,
                   "monitors": {"pfd": {"raw": [u_1, ...], "score": [U_1, ...], "max_score": U_max,
                                        "first_alarm": 3 | null}},
                   "recording": {"root": ".../recordings/mw4_0/env_0", "episode_index": 0, "frames": 31,
                                 "end_reason": "alarm", "first_alarm_frame": 30}}, ...]}

``recording`` only with ``--eval.recording=true`` (where lerobot saved the episode; see `eval_recording`).
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np

from pfd_gym.calibration import CalibrationRecord
from pfd_gym.evaluation import windowed
from pfd_gym.metrics import first_alarm, summarize
from pfd_gym.scoring import nanmax

from .session import MonitorSession, to_jsonable

TRACES_FILE = "monitor_traces.json"
PLOT_FILE = "monitor_scores.png"


def _section(name, settings, episodes, threshold, window, aggregate="padded_mean") -> dict:
    traces = windowed([e.raw[name] for e in episodes], window, aggregate)
    # an episode of which no inference could be scored (--monitor.on_error=continue) has no U_max to rank
    scored = [i for i, t in enumerate(traces) if not math.isnan(nanmax(t))]
    unscored = len(episodes) - len(scored)
    episodes, traces = [episodes[i] for i in scored], [traces[i] for i in scored]
    failed = [not e.success for e in episodes]
    if threshold is None:
        from pfd_gym.metrics import auroc

        u_max = [nanmax(t) for t in traces]  # over the scored inferences (--monitor.on_error=continue)
        metrics = {"auroc": auroc(u_max, failed), "balanced_accuracy": None, "tpr": None, "tnr": None,
                   "detection_time": None, "threshold": None,
                   "num_failures": int(sum(failed)), "num_successes": int(len(failed) - sum(failed))}
    else:
        metrics = summarize(traces, failed, threshold)
    return {"name": name, "settings": settings, **metrics, "unscored_episodes": unscored}


def _trace(raw: list, cfg, threshold) -> dict:
    score = windowed([raw], cfg.window, cfg.aggregate)[0]
    return {"raw": raw, "score": [float(x) for x in score], "max_score": None if math.isnan(nanmax(score)) else nanmax(score),
            "first_alarm": None if threshold is None else first_alarm(score, threshold)}


def write(session: MonitorSession, output_dir: str | Path) -> dict:
    output_dir = Path(output_dir)
    cfg = session.cfg
    thresholds: dict[str, float | None] = {name: session.threshold for name in cfg.names}
    if cfg.calibrate:
        (name,) = cfg.names
        successes = [e for e in session.episodes if e.success]
        u_max = [m for t in windowed([e.raw[name] for e in successes], cfg.window, cfg.aggregate)
                 if not math.isnan(m := nanmax(t))]
        record = CalibrationRecord.from_scores(u_max, cfg.alpha, session.settings()[name],
                                               policy=_policy_description(session))
        record.save(cfg.calibrate)
        thresholds[name] = record.threshold
    if cfg.record_reference:
        session.reference_set().save(Path(cfg.record_reference) / "reference.pt")
    if cfg.record_labelled:
        session.save_labelled_set(cfg.record_labelled)

    settings = session.settings()
    by_task, by_group = defaultdict(list), defaultdict(list)
    for e in session.episodes:
        by_task[(e.task_group, e.task_id)].append(e)
        by_group[e.task_group].append(e)

    def sections(episodes):
        return {name: _section(name, settings[name], episodes, thresholds[name], cfg.window, cfg.aggregate) for name in cfg.names}

    monitor = {
        "per_task": [{"task_group": g, "task_id": t, "monitors": sections(eps)} for (g, t), eps in by_task.items()],
        "per_group": {g: sections(eps) for g, eps in by_group.items()},
        "overall": sections(session.episodes),
        "traces_file": TRACES_FILE,
        "plot_file": PLOT_FILE,
    }

    traces = {
        "format": "pfd-gym monitor traces v1",
        "window": cfg.window,
        "aggregate": cfg.aggregate,
        "thresholds": thresholds,
        "episodes": [
            {
                "task_group": e.task_group, "task_id": e.task_id, "task": e.task, "episode_ix": e.episode_ix,
                "seed": e.seed,
                "success": e.success,
                "monitors": {name: _trace(e.raw[name], cfg, thresholds[name]) for name in cfg.names},
                **({"recording": e.dataset} if e.dataset is not None else {}),
            }
            for e in session.episodes
        ],
    }
    (output_dir / TRACES_FILE).write_text(json.dumps(to_jsonable(traces), indent=1) + "\n")
    plot(traces, output_dir / PLOT_FILE)

    info_path = output_dir / "eval_info.json"
    info = json.loads(info_path.read_text())
    info["monitor"] = to_jsonable(monitor)
    info_path.write_text(json.dumps(info, indent=2))
    return monitor


def _policy_description(session: MonitorSession) -> dict:
    from pfd_gym.monitors import describe_policy

    return describe_policy(session._policy) if session._policy is not None else {}


def plot(traces: dict, path: Path) -> None:
    """U_t of every episode against the threshold, failures in red, the first crossing marked."""
    from pfd_gym.plotting import pyplot, save_figure

    plt = pyplot()
    names = list(traces["thresholds"])
    fig, axes = plt.subplots(1, len(names), figsize=(5 * len(names), 3.5), squeeze=False)
    for ax, name in zip(axes[0], names):
        threshold = traces["thresholds"][name]
        for e in traces["episodes"]:
            m = e["monitors"][name]
            t = np.arange(1, len(m["score"]) + 1)
            color = "tab:green" if e["success"] else "tab:red"
            ax.plot(t, m["score"], color=color, alpha=0.6, lw=1)
            if m["first_alarm"] is not None:
                k = m["first_alarm"]
                ax.plot([k], [m["score"][k - 1]], marker="x", color="black", ms=6)
        if threshold is not None:
            ax.axhline(threshold, color="black", ls="--", lw=1, label=f"threshold {threshold:.3g}")
            ax.legend(loc="upper left", fontsize=8)
        ax.set_title(f"{name}: U_t (green success, red failure, x first alarm)", fontsize=9)
        ax.set_xlabel("inference t")
        ax.set_ylabel("U_t")
    save_figure(fig, path, dpi=100)
