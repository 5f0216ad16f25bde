"""pfd-score-dataset: replay a policy's monitored inference over every episode of a recorded LeRobotDataset.

    pfd-score-dataset --dataset.root /tmp/collected --policy.path smolvla_mw4 --output-dir /tmp/collected_scored
    pfd-score-dataset --dataset.root ~/.cache/pfd_gym/datasets/mw4 --policy.path smolvla_mw4 \\
        --output-dir /tmp/mw4_scored --calibrate /tmp/mw4_calibration.json

For each episode the monitor starts the episode the live run started
(``monitor.reset(seed=<episode seed>)``: the same perturbation factors) and
runs one inference every ``n_action_steps`` frames, as the policy's action
queue does live, on the frames stored in the dataset, with the same
generation noise (`pfd_gym.data.collect.inference_noise`). Frames marked
``intervention`` were not driven by the policy and are not scored (the
policy's queue starts afresh after an intervention). The episode seed is the
``pfd.episode_seed`` column where the dataset has one (pfd-collect writes it),
else the episode index.

Writes, under ``--output-dir``:

- a copy of the dataset with the per-frame score columns of
  `pfd_gym.data.columns` (``pfd.raw_score``, ``pfd.score``, ``pfd.alarm``,
  ``pfd.inference``), made with lerobot's ``dataset_tools.modify_features``;
  columns of those names already in the dataset are replaced;
- ``pfd_scores.md``: one row per episode (U_max, first alarm frame, outcome),
  the riskiest episodes first flagged;
- ``pfd_scores.png``: U_t per episode over its frames;
- ``meta/pfd_gym_scores.json``: all of it as numbers, with the per-inference traces;
- with ``--calibrate FILE``: a `CalibrationRecord` from the successful
  episodes' U_max (split conformal, `CalibrationRecord.from_scores`, as
  ``lerobot-eval --monitor.calibrate`` makes it).

A dataset that stores the policy's inputs under other names (a ``lerobot-eval
--eval.recording=true`` recording keeps the env's own keys) takes lerobot's
``--rename_map`` (dataset key -> policy input).

An episode is successful when one of its frames has ``next.success`` and none
is an intervention; a dataset of pfd-record's expert demonstrations (which
keeps successful episodes only) counts every episode successful.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import warnings
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pfd_gym.scoring import RunningWindow

from . import columns as C
from .collect import COLLECT_INFO, MonitorOptions, inference_noise, load_policy, policy_inputs
from .record import RECORD_INFO
from .score_outputs import (
    PLOT_FILE,
    SCORES_INFO,
    TABLE_FILE,
    EpisodeScores,
    flag_riskiest,
    markdown_table,
    plot,
    write_copy,
)


def open_dataset(root: str | Path, repo_id: str | None = None):
    from lerobot.datasets import LeRobotDataset

    from .video import video_backend

    root = Path(root).expanduser()
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"{root} is not a LeRobotDataset (no meta/info.json)")
    return LeRobotDataset(repo_id or f"local/{root.name}", root=root, video_backend=video_backend())


#: what ``lerobot-eval --eval.recording=true`` stores for pfd-gym's ``metaworld_shift`` env (the env
#: config's ``features`` keys) against the policy's names (its ``features_map``)
METAWORLD_SHIFT_RENAME_MAP = {"pixels": "observation.image", "agent_pos": "observation.state"}


def input_sources(dataset, policy, rename_map: dict[str, str] | None = None) -> dict[str, str]:
    """Per input feature of the policy, the dataset key holding it (``rename_map``: dataset key -> policy key).

    Refuses a dataset the policy cannot be replayed on: missing inputs, other shapes, other action dimension.
    """
    rename_map = dict(rename_map or {})
    features = dataset.meta.features
    unknown = sorted(k for k in rename_map if k not in features)
    if unknown:
        raise ValueError(f"rename_map names keys the dataset does not have: {unknown}; it has {sorted(features)}")
    sources = {rename_map.get(k, k): k for k in features}
    config = policy.config
    missing = [k for k in config.input_features if k not in sources]
    if missing:
        from lerobot.utils.constants import DEFAULT_FEATURES

        have = sorted(k for k in features if k not in DEFAULT_FEATURES and k != C.INTERVENTION
                      and not k.startswith(("action", "next.", "pfd.")))
        hint = "; where it stores them under other names, pass --rename_map '{\"<dataset key>\": \"<policy input>\"}'"
        if set(METAWORLD_SHIFT_RENAME_MAP) & set(features):
            hint += (f" (a lerobot-eval --eval.recording=true recording of metaworld_shift stores the env's own keys: "
                     f"--rename_map '{json.dumps(METAWORLD_SHIFT_RENAME_MAP)}')")
        raise ValueError(f"the dataset lacks the policy's input features {missing}; it has {have}{hint}")
    for key, ft in config.input_features.items():
        want = tuple(ft.shape)
        stored = features[sources[key]]
        have = tuple(stored["shape"])
        if stored["dtype"] in ("image", "video"):
            have = (have[2], have[0], have[1]) if len(have) == 3 else have  # (H, W, C) -> (C, H, W)
        if want != have:
            raise ValueError(f"the policy takes {key} of shape {want}, the dataset stores {have}")
    action = config.output_features.get("action")
    if "action" not in features:
        raise ValueError("the dataset has no 'action' feature")
    if action is not None and tuple(action.shape) != tuple(features["action"]["shape"]):
        raise ValueError(
            f"the policy's action dimension {tuple(action.shape)} does not match the dataset's "
            f"{tuple(features['action']['shape'])}: it was recorded with another robot or action space"
        )
    return {k: sources[k] for k in config.input_features}


def _read_info(root: Path, name: str) -> dict:
    path = root / name
    return json.loads(path.read_text()) if path.is_file() else {}


def _column(dataset, key: str, default=None) -> np.ndarray | None:
    if key not in dataset.meta.features:
        return default
    return np.asarray(dataset.hf_dataset.with_format(None)[key]).reshape(-1)


def episode_success(dataset, from_all_successful: bool = False) -> list[bool | None]:
    """Per episode: success (a frame with ``next.success``, no intervention), or None where unknown.

    ``from_all_successful`` counts every episode successful (expert demonstrations).
    """
    n = dataset.meta.total_episodes
    episode = _column(dataset, "episode_index")
    if from_all_successful:
        return [True] * n
    success = _column(dataset, C.SUCCESS)
    intervention = _column(dataset, C.INTERVENTION)
    if success is None:
        return [None] * n
    out = []
    for e in range(n):
        rows = episode == e
        ok = bool(success[rows].any())
        if intervention is not None and intervention[rows].any():
            ok = False
        out.append(ok)
    return out


@torch.no_grad()
def replay_episode(dataset, loaded, monitor, episode_index: int, *, seed: int, window: int,
                   intervention: np.ndarray | None = None, sources: dict[str, str] | None = None,
                   aggregate: str = "padded_mean"):
    """Score one episode: (EpisodeScores, its per-frame columns ``raw``, ``score``, ``inference``).

    One inference on the first frame and every ``n_action_steps`` policy
    frames after it; ``intervention`` (per dataset frame) marks frames that
    are skipped, after which the next policy frame starts a new chunk.
    ``sources`` maps each policy input to the dataset key holding it (`input_sources`; default: the same name).
    """
    meta = dataset.meta.episodes[episode_index]
    start, stop = int(meta["dataset_from_index"]), int(meta["dataset_to_index"])
    length = stop - start
    n = int(loaded.policy.config.n_action_steps)
    sources = sources or {k: k for k in loaded.policy.config.input_features}
    monitor.reset(seed=int(seed), num_entries=1)
    loaded.policy.eval()
    win = RunningWindow(window, aggregate)
    frames, task = [], None
    raw = np.zeros(length, np.float32)
    score = np.zeros(length, np.float32)
    inference = np.zeros(length, np.int64)
    queue = 0  # actions left in the policy's queue
    for f in range(length):
        if intervention is not None and bool(intervention[start + f]):
            queue = 0
        else:
            if queue == 0:
                item = dataset[start + f]
                task = item.get("task", task)
                batch = {k: item[source][None] for k, source in sources.items()}
                if task is not None:
                    batch["task"] = [task]
                batch = policy_inputs(loaded.preprocessor(batch))
                _, u = monitor.predict(batch, inference_noise(monitor, seed, len(win.raw) + 1))
                win.push(float(u.detach().float().cpu().numpy()[0]))
                frames.append(f)
                queue = n
            queue -= 1
        if win.raw:
            raw[f], score[f], inference[f] = win.raw[-1], win.trace[-1], len(win.raw)
    if task is None:
        task = dataset[start].get("task", "")
    result = EpisodeScores(
        episode_index=episode_index,
        task=str(task),
        seed=int(seed),
        length=length,
        success=None,
        end_reason=None,
        inference_frames=frames,
        raw_score_trace=list(win.raw),
        score_trace=list(win.trace),
    )
    return result, {"raw": raw, "score": score, "inference": inference}


def _threshold(threshold, monitor, window: int, aggregate: str = "padded_mean") -> float:
    from pfd_gym.wrapper.tap import resolve_threshold

    if threshold is None:
        return math.inf
    return resolve_threshold(threshold, monitor, window, aggregate)


def _check_calibratable(successes: list[bool | None], alpha: float) -> None:
    """Refuse calibration before any replay when the dataset cannot give a threshold."""
    from pfd_gym.calibration import min_calibration_rollouts

    if all(s is None for s in successes):
        raise ValueError(
            "the dataset says nothing about success (no next.success column); pass all_successful=True "
            "(--all-successful) if every episode succeeded"
        )
    n = sum(s is True for s in successes)
    need = min_calibration_rollouts(alpha)
    if n < need:
        raise ValueError(
            f"the dataset has {n} successful episodes (next.success, no intervention); split conformal at "
            f"alpha={alpha} needs at least {need}. Record more successful in-distribution episodes or raise alpha"
        )


def score_dataset(
    root: str | Path,
    policy,
    output_dir: str | Path | None = None,
    *,
    monitor: MonitorOptions | None = None,
    threshold=None,
    calibrate: str | Path | None = None,
    alpha: float = 0.05,
    top: int = 5,
    all_successful: bool | None = None,
    repo_id: str | None = None,
    rename_map: dict[str, str] | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Score every episode of the dataset at `root` offline; returns the results (also written under `output_dir`).

    `monitor`: None takes the settings the dataset was collected with (its
    ``meta/pfd_gym_collect.json``), else the defaults. `threshold`: a float, a
    `CalibrationRecord` or a path to one (checked against monitor and
    weights); None uses the record `calibrate` makes, if any, else no alarm.
    `output_dir`: None writes no dataset copy (tables and traces are returned only).
    `rename_map`: dataset key -> policy input name, lerobot's ``rename_map`` (e.g.
    `METAWORLD_SHIFT_RENAME_MAP` for a ``lerobot-eval --eval.recording=true`` recording).
    """
    from tqdm import tqdm

    from pfd_gym.calibration import CalibrationRecord, settings_for
    from pfd_gym.monitors import describe_policy

    root = Path(root).expanduser()
    dataset = open_dataset(root, repo_id)
    loaded = load_policy(policy)
    sources = input_sources(dataset, loaded.policy, rename_map)
    collected = _read_info(root, COLLECT_INFO)
    if monitor is None:
        monitor = MonitorOptions(**collected["monitor"]) if collected.get("monitor") else MonitorOptions()
    mon = monitor.build(loaded)
    window, aggregate = monitor.window, monitor.aggregate
    thr = _threshold(threshold, mon, window, aggregate)  # refuses a record made for another policy before any work
    if all_successful is None:
        all_successful = bool(_read_info(root, RECORD_INFO))  # pfd-record keeps successful episodes only
    successes = episode_success(dataset, all_successful)
    if calibrate is not None:
        _check_calibratable(successes, alpha)
    seeds_col = _column(dataset, C.EPISODE_SEED)
    reasons_col = _column(dataset, C.END_REASON)
    intervention = _column(dataset, C.INTERVENTION)
    n_ep = dataset.meta.total_episodes
    total = dataset.meta.total_frames
    columns = {
        "raw": np.zeros(total, np.float32),
        "score": np.zeros(total, np.float32),
        "alarm": np.zeros(total, bool),
        "inference": np.zeros(total, np.int64),
    }
    episodes: list[EpisodeScores] = []
    for e in tqdm(range(n_ep), desc="score", unit="ep", disable=not progress):
        meta = dataset.meta.episodes[e]
        start, stop = int(meta["dataset_from_index"]), int(meta["dataset_to_index"])
        seed = int(seeds_col[start]) if seeds_col is not None else e
        scored, cols = replay_episode(dataset, loaded, mon, e, seed=seed, window=window, intervention=intervention,
                                     sources=sources, aggregate=aggregate)
        scored.success = successes[e]
        scored.end_reason = None if reasons_col is None else str(reasons_col[start])
        for key, value in cols.items():
            columns[key][start:stop] = value
        episodes.append(scored)

    record = None
    if calibrate is not None:
        u_max = [e.max_score for e in episodes if e.success and e.score_trace]
        record = CalibrationRecord.from_scores(u_max, alpha, settings_for(mon, window, aggregate),
                                               policy=describe_policy(loaded.policy))
        record.save(calibrate)
        if threshold is None:
            thr = float(record.threshold)
    if not math.isinf(thr):
        for e in episodes:
            meta = dataset.meta.episodes[e.episode_index]
            start, stop = int(meta["dataset_from_index"]), int(meta["dataset_to_index"])
            hits = [i for i, s in enumerate(e.score_trace) if s > thr]
            e.first_alarm = hits[0] + 1 if hits else None
            e.first_alarm_frame = e.inference_frames[hits[0]] if hits else None
            columns["alarm"][start:stop] = columns["score"][start:stop] > thr
    ranked = flag_riskiest(episodes, top)
    agreement = live_agreement(dataset, columns, monitor.name)

    result = {
        "dataset": str(root),
        "policy": loaded.name,
        "monitor": monitor.to_dict(),
        "monitor_settings": settings_for(mon, window, aggregate),
        "threshold": None if math.isinf(thr) else thr,
        "calibration": None if record is None else {"path": str(calibrate), "threshold": record.threshold,
                                                   "num_rollouts": record.num_rollouts, "alpha": alpha},
        "riskiest": [e.episode_index for e in ranked],
        "live_agreement": agreement,
        "episodes": [asdict(e) | {"max_score": e.max_score} for e in episodes],
    }
    if output_dir is not None:
        write_copy(dataset, columns, Path(output_dir).expanduser(), monitor.name, repo_id, overwrite)
        out = Path(output_dir).expanduser()
        for name in (COLLECT_INFO, RECORD_INFO):  # lerobot's tools copy only their own meta files
            if (root / name).is_file():
                shutil.copy2(root / name, out / name)
        (out / SCORES_INFO).write_text(json.dumps(result, indent=1, default=float))
        (out / TABLE_FILE).write_text(markdown_table(episodes, thr, ranked))
        plot(episodes, thr, out / PLOT_FILE)
    return result


def live_agreement(dataset, columns: dict, name: str) -> dict | None:
    """How far the offline per-frame scores are from score columns already in the dataset (a live run's)."""
    live_raw = _column(dataset, C.raw_score_column(name))
    live_score = _column(dataset, C.score_column(name))
    if live_raw is None or live_score is None:
        return None
    intervention = _column(dataset, C.INTERVENTION)
    rows = np.ones(len(live_raw), bool) if intervention is None else ~intervention.astype(bool)
    d_raw = np.abs(columns["raw"][rows].astype(np.float64) - live_raw[rows].astype(np.float64))
    d_score = np.abs(columns["score"][rows].astype(np.float64) - live_score[rows].astype(np.float64))
    scale = float(np.abs(live_raw[rows]).max()) if rows.any() else 0.0
    return {
        "frames": int(rows.sum()),
        "equal_frames": int((d_raw == 0).sum()),
        "max_abs_diff_raw": float(d_raw.max()) if rows.any() else 0.0,
        "max_abs_diff_score": float(d_score.max()) if rows.any() else 0.0,
        "max_rel_diff_raw": float(d_raw.max() / scale) if scale > 0 else 0.0,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="pfd-score-dataset", description=__doc__.splitlines()[0])
    parser.add_argument("--dataset.root", dest="root", required=True, help="LeRobotDataset directory")
    parser.add_argument("--dataset.repo_id", dest="repo_id", default=None, help="its name (default: from the directory)")
    parser.add_argument("--policy.path", dest="policy", required=True, help="shipped checkpoint name or checkpoint directory")
    parser.add_argument("--output-dir", default=None, help="scored copy, table and plot (default: <root>_scored)")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--calibration", default=None, help="calibration record (JSON) whose threshold to use")
    group.add_argument("--threshold", type=float, default=None)
    parser.add_argument("--calibrate", default=None, help="write a calibration record from the successful episodes")
    parser.add_argument("--alpha", type=float, default=0.05)
    parser.add_argument("--top", type=int, default=5, help="how many riskiest episodes to flag")
    parser.add_argument("--all-successful", action="store_true", help="count every episode successful")
    parser.add_argument("--monitor", default=None, help="pfd or sampling (default: as collected, else pfd)")
    parser.add_argument("--sigma", type=float, default=None)
    parser.add_argument("--num-variants", type=int, default=None)
    parser.add_argument("--rank", type=int, default=None)
    parser.add_argument("--monitor-seed", type=int, default=None)
    parser.add_argument("--window", type=int, default=None)
    parser.add_argument("--aggregate", default=None, help="padded_mean (default), mean, max, running_mean or cusum")
    parser.add_argument("--baseline", default=None, help="score relative to the reference set's successes at the same "
                        "point: index, index_pooled or embedding[:ratio|log_ratio|z] (needs --reference)")
    parser.add_argument("--reference", default=None, help="directory holding a reference set (reference.pt)")
    parser.add_argument("--rename_map", type=json.loads, default=None,
                        help="JSON dict, dataset key -> policy input (lerobot's option), e.g. for a lerobot-eval "
                             f"recording of metaworld_shift: '{json.dumps(METAWORLD_SHIFT_RENAME_MAP)}'")
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore", message="Constant")

    root = Path(args.root).expanduser()
    collected = _read_info(root, COLLECT_INFO).get("monitor") or {}
    options = MonitorOptions(**collected)
    for field_name, value in (("name", args.monitor), ("sigma", args.sigma), ("num_variants", args.num_variants),
                              ("rank", args.rank), ("seed", args.monitor_seed), ("window", args.window),
                              ("aggregate", args.aggregate), ("baseline", args.baseline),
                              ("reference", args.reference)):
        if value is not None:
            setattr(options, field_name, value)
    output_dir = Path(args.output_dir) if args.output_dir else root.with_name(root.name + "_scored")
    result = score_dataset(
        root,
        args.policy,
        output_dir,
        monitor=options,
        threshold=args.calibration if args.calibration else args.threshold,
        calibrate=args.calibrate,
        alpha=args.alpha,
        top=args.top,
        all_successful=True if args.all_successful else None,
        repo_id=args.repo_id,
        rename_map=args.rename_map,
        overwrite=args.overwrite,
    )
    print((output_dir / TABLE_FILE).read_text())
    print(json.dumps({k: result[k] for k in ("threshold", "calibration", "riskiest", "live_agreement")}, indent=1))
    print(f"scored dataset, table and plot: {output_dir}")


if __name__ == "__main__":
    main()
