"""The study's run: its configuration, the threshold, and each stage computed once and cached.

`measure` calibrates a threshold (or takes one), runs the policy alone,
builds the outcome table and compares the strategies; each stage's output is
written under the run's folder with the settings it depends on, and reused by
a later run whose settings are equal.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pfd_gym.data.collect import MonitorOptions
from pfd_gym.policies.loading import load_policy
from pfd_gym.seeds import HANDOVER_CALIB_SEED_BASE, HANDOVER_EVAL_SEED_BASE

from .replay import HandoverOutcome, PolicyEpisode, Scene, outcome_table, run_policy_alone
from .report import PLOT_FILE, REPORT_FILE, RESULT_FILE, plot_curves, report
from .strategies import Table, compare, sweep

DEFAULT_HANDOVER_HOME = Path("~/.cache/pfd_gym/handover")


@dataclass
class HandoverConfig:
    """Everything a run depends on (a stage's cached output is reused only when its part of this is equal)."""

    policy: str = "smolvla_mw4"
    tasks: list[str] = field(default_factory=list)
    shift: str = "pos"
    strength: float | None = None
    episodes_per_task: int = 10
    calib_episodes_per_task: int = 6
    alpha: float = 0.05
    first_seed: int = HANDOVER_EVAL_SEED_BASE
    calib_first_seed: int = HANDOVER_CALIB_SEED_BASE
    max_episode_steps: int = 200
    monitor: MonitorOptions = field(default_factory=MonitorOptions)
    draws: int = 2000
    draw_seed: int = 0
    curve_draws: int = 500


def _load_stage(path: Path, key: dict) -> Any:
    key = json.loads(json.dumps(key))  # as stored (tuples become lists)
    if path.exists():
        data = json.loads(path.read_text())
        if data.get("key") == key:
            return data["value"]
    return None


def _save_stage(path: Path, key: dict, value: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"key": key, "value": value}))


def calibrate(loaded, cfg: HandoverConfig, scene: Scene, *, progress: bool = True):
    """(CalibrationRecord, its episodes): split conformal on the successes' U_max of in-distribution episodes."""
    from pfd_gym.calibration import CalibrationRecord, min_calibration_rollouts, settings_for
    from pfd_gym.monitors import describe_policy

    episodes = run_policy_alone(
        loaded, cfg.monitor, cfg.tasks, cfg.calib_episodes_per_task, scene,
        first_seed=cfg.calib_first_seed, shift="none", progress=progress, desc="calibration (in distribution)",
    )
    u_max = [e.max_score for e in episodes if e.success]
    if len(u_max) < min_calibration_rollouts(cfg.alpha):
        raise ValueError(
            f"{len(u_max)} of {len(episodes)} in-distribution calibration episodes succeeded; split conformal at "
            f"alpha {cfg.alpha} needs {min_calibration_rollouts(cfg.alpha)}: raise --calib-episodes-per-task"
        )
    mon = cfg.monitor.build(loaded)
    record = CalibrationRecord.from_scores(
        u_max, cfg.alpha, settings_for(mon, cfg.monitor.window), policy=describe_policy(loaded.policy)
    )
    return record, episodes


def measure(
    cfg: HandoverConfig,
    out: str | Path,
    *,
    threshold=None,
    workers: int = 1,
    fresh: bool = False,
    progress: bool = True,
    plot: bool = True,
    loaded=None,
) -> dict[str, Any]:
    """Run (or reuse) every stage and write the report; returns the result (also ``handover_value.json``).

    `threshold`: None (calibrate here), a float, a `CalibrationRecord` or a path to one.
    `loaded`: an already loaded policy (`LoadedPolicy`) instead of loading ``cfg.policy``.
    """
    from pfd_gym.calibration import CalibrationRecord, settings_for
    from pfd_gym.wrapper.tap import resolve_threshold

    out = Path(out).expanduser()
    out.mkdir(parents=True, exist_ok=True)
    loaded = load_policy(cfg.policy if loaded is None else loaded)
    recording = loaded.recording  # the training data's image settings
    scene = Scene(
        shift=cfg.shift,
        strength=cfg.strength,
        image_size=int(loaded.image_size or 64),
        camera=recording.get("camera", "oblique"),
        max_episode_steps=cfg.max_episode_steps,
    )
    mon = cfg.monitor.build(loaded)
    settings = settings_for(mon, cfg.monitor.window)
    base_key = {"policy": cfg.policy, "settings": settings, "scene": asdict(scene), "tasks": list(cfg.tasks)}
    timings: dict[str, float] = {}

    # 1. the threshold
    calibration: dict[str, Any]
    if threshold is None:
        key = {**base_key, "episodes_per_task": cfg.calib_episodes_per_task, "first_seed": cfg.calib_first_seed,
               "alpha": cfg.alpha}
        cached = None if fresh else _load_stage(out / "calibration_episodes.json", key)
        start = time.perf_counter()
        if cached is not None and (out / "calibration.json").exists():
            record = CalibrationRecord.load(out / "calibration.json", monitor=settings)
            calib_episodes = [PolicyEpisode(**e) for e in cached]
        else:
            record, calib_episodes = calibrate(loaded, cfg, scene, progress=progress)
            record.save(out / "calibration.json")
            _save_stage(out / "calibration_episodes.json", key, [asdict(e) for e in calib_episodes])
        timings["calibration"] = time.perf_counter() - start
        delta = float(record.threshold)
        calibration = {
            "source": "calibrated here",
            "file": str(out / "calibration.json"),
            "episodes": len(calib_episodes),
            "successes": int(sum(e.success for e in calib_episodes)),
            "alpha": cfg.alpha,
            "first_seed": cfg.calib_first_seed,
            "episodes_per_task": cfg.calib_episodes_per_task,
        }
    else:
        delta = float(resolve_threshold(threshold, mon, cfg.monitor.window))
        calibration = {"source": str(threshold) if isinstance(threshold, str | Path) else "given"}

    # 2. the policy alone under the shift
    key = {**base_key, "episodes_per_task": cfg.episodes_per_task, "first_seed": cfg.first_seed}
    cached = None if fresh else _load_stage(out / "episodes.json", key)
    start = time.perf_counter()
    if cached is not None:
        episodes = [PolicyEpisode(**e) for e in cached]
    else:
        episodes = run_policy_alone(
            loaded, cfg.monitor, cfg.tasks, cfg.episodes_per_task, scene, first_seed=cfg.first_seed,
            progress=progress, desc=f"policy alone ({cfg.shift})",
        )
        _save_stage(out / "episodes.json", key, [asdict(e) for e in episodes])
    timings["policy_alone"] = time.perf_counter() - start

    # 3.-4. replay check and the outcome table (env steps only)
    key = {**key, "expert": "metaworld scripted (expert_handover)"}
    cached = None if fresh else _load_stage(out / "outcomes.json", key)
    start = time.perf_counter()
    if cached is not None:
        outcomes = [[HandoverOutcome(**o) for o in rows] for rows in cached]
    else:
        outcomes = outcome_table(episodes, scene, workers=workers, progress=progress)
        _save_stage(out / "outcomes.json", key, [[asdict(o) for o in rows] for rows in outcomes])
    timings["outcomes"] = time.perf_counter() - start

    # 5. the strategies
    table = Table.build(episodes, outcomes)
    result = compare(episodes, table, delta, draws=cfg.draws, seed=cfg.draw_seed)
    curves = sweep(episodes, table, draws=cfg.curve_draws, seed=cfg.draw_seed + 1)
    result.update(
        {
            "config": {**asdict(cfg), "monitor": cfg.monitor.to_dict()},
            "scene": asdict(scene),
            "monitor_settings": settings,
            "calibration": calibration,
            "env_steps": int(sum(sum(o.length for o in rows) for rows in outcomes)
                             + sum(e.length for e in episodes)),
            "seconds": {k: round(v, 1) for k, v in timings.items()},
            "per_episode": per_episode_rows(episodes, outcomes, table, result_choice=result["uncertainty_choice"]),
            "curves": curves,
        }
    )
    (out / RESULT_FILE).write_text(json.dumps(result, indent=1))
    (out / REPORT_FILE).write_text(report(result))
    if plot:
        plot_curves(result, out / PLOT_FILE)
    return result


def per_episode_rows(episodes, outcomes, table: Table, result_choice) -> list[dict[str, Any]]:
    rows = []
    for e, (ep, outs) in enumerate(zip(episodes, outcomes)):
        c = result_choice[e]
        rows.append(
            {
                "task": ep.task,
                "seed": ep.seed,
                "frames": ep.length,
                "inferences": len(ep.score_trace),
                "policy_success": ep.success,
                "u_max": ep.max_score,
                "first_alarm": None if c < 0 else c + 1,
                "handover_frame": None if c < 0 else outs[c].frame,
                "success_after": ep.success if c < 0 else outs[c].success,
                "expert_frames": 0 if c < 0 else outs[c].expert_frames,
                "rescue_rate": float(np.mean([o.success for o in outs])) if outs else math.nan,
            }
        )
    return rows
