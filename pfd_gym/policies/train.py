"""Train pfd-gym's reference policies with lerobot's own training loop.

    pfd-train smolvla --dataset ~/.cache/pfd_gym/datasets/mw4 --steps 12000 \\
        --output-dir /tmp/pfd/train/smolvla_mw4 --export pfd_gym/assets/checkpoints/smolvla_mw4
    pfd-train act --dataset ~/.cache/pfd_gym/datasets/mw4 --steps 6000 \\
        --output-dir /tmp/pfd/train/act_mw4 --export pfd_gym/assets/checkpoints/act_mw4 \\
        --weights-dtype float16
    # a long run in segments: a checkpoint every 200 steps, resumed where it stopped
    pfd-train smolvla --vlm smolvlm_256x8 --dataset ~/.cache/pfd_gym/datasets/mw10 \\
        --output-dir ~/.cache/pfd_gym/train/smolvla_mw10 --steps 30000 --save-freq 200
    pfd-train smolvla --output-dir ~/.cache/pfd_gym/train/smolvla_mw10 --resume

The policy config comes from `pfd_gym.policies` (`tiny_smolvla_config`,
`tiny_act_config`; ``--vlm`` picks SmolVLA's backbone directory); the run itself
is ``lerobot.scripts.lerobot_train.train`` with a `TrainPipelineConfig` built
here (no environment evaluation, no hub, no wandb). ``--resume`` is lerobot's
own resume: the `TrainPipelineConfig` of the run's last checkpoint
(``checkpoints/last/pretrained_model/train_config.json``) with ``resume=True``,
which restores the weights, optimizer, scheduler, RNG and data order and
continues to the run's target ``--steps``.

The run directory holds a training record (`RUN_RECORD`) that grows by one
segment per invocation (command, steps, seconds and loss curve of each); it is
rewritten at every checkpoint, and a resumed segment first cuts it back to the
checkpoint it starts from. Older step checkpoints are pruned (``--keep``).
``--export`` then copies the final checkpoint into a self-contained,
machine-independent directory (`pfd_gym.policies.checkpoints.export_checkpoint`)
together with ``training.json``: the commands, hours and the whole loss curve
(``--export-only`` exports a run's last checkpoint without training).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import logging
import re
import shlex
import shutil
import sys
import time
from pathlib import Path

from pfd_gym.files import write_atomic

POLICIES = ("smolvla", "act")

#: Executed actions per predicted chunk (the rest of the chunk is dropped and
#: the policy replans). In a first trial on drawer-open, executing 5 of 10 succeeded in 83-87% of 30 episodes, 10 of 10 in 70%.
CHUNK_SIZE = 10
N_ACTION_STEPS = 5

_LOSS_RE = re.compile(r"step:(\S+) .*?loss:([0-9.eE+-]+)")

#: The run directory's running training record (all segments so far).
RUN_RECORD = "pfd_gym_training.json"
#: Step checkpoints kept in ``checkpoints/`` (older ones are deleted; ``last`` always stays).
KEEP_CHECKPOINTS = 2


class _LossRecorder(logging.Filter):
    """Collects lerobot's periodic ``step:... loss:...`` log lines.

    A filter on the root logger (lerobot's `init_logging` replaces the root
    handlers, not its filters); it never drops a record.
    """

    def __init__(self) -> None:
        super().__init__()
        self.curve: list[tuple[str, float]] = []

    def filter(self, record: logging.LogRecord) -> bool:
        match = _LOSS_RE.search(str(record.getMessage()))
        if match:
            self.curve.append((match.group(1), float(match.group(2))))
        return True


def dataset_summary(root: str | Path) -> dict:
    """Size, tasks and recording settings of a pfd-record dataset (no seeds, no paths)."""
    from lerobot.datasets import LeRobotDatasetMetadata

    from pfd_gym.data.record import RECORD_INFO

    root = Path(root).expanduser()
    meta = LeRobotDatasetMetadata(repo_id=f"pfd_gym/{root.name}", root=root)
    out = {
        "name": root.name,
        "episodes": meta.total_episodes,
        "frames": meta.total_frames,
        "tasks": [str(t) for t in meta.tasks.index],
    }
    info = root / RECORD_INFO
    if info.is_file():
        rec = json.loads(info.read_text())
        out["recording"] = {k: v for k, v in rec.items() if k != "tasks"}
        out["recording"]["episodes_per_task"] = {t: len(v["seeds"]) for t, v in rec["tasks"].items()}
        out["recording"]["first_seed_per_task"] = {t: v["seeds"][0] for t, v in rec["tasks"].items()}
    return out


def policy_config(
    policy: str, image_size: int = 64, lr: float | None = None, vlm: str | Path | None = None, **overrides
):
    """The pfd-gym config of `policy` for (3, image_size, image_size) images and 4-dim state/action.

    `vlm` (SmolVLA only): a shipped backbone directory's name (``smolvlm_256x8``,
    see `pfd_gym.policies.tiny_vlm.VLM_PRESETS`), ``pfd_gym/assets/<name>`` or a
    directory; default the tiny SmolVLM. All its text layers are used.
    """
    from pfd_gym.policies import tiny_act_config, tiny_smolvla_config
    from pfd_gym.policies.tiny_vlm import resolve_vlm_dir, vlm_text_layers

    if policy == "smolvla":
        if lr is not None:
            overrides.setdefault("optimizer_lr", lr)
        if vlm is not None:
            vlm_dir = resolve_vlm_dir(vlm)
            overrides.setdefault("vlm_dir", vlm_dir)
            overrides.setdefault("num_vlm_layers", vlm_text_layers(vlm_dir))
        return tiny_smolvla_config(
            image_size=image_size, chunk_size=CHUNK_SIZE, n_action_steps=N_ACTION_STEPS, **overrides
        )
    if vlm is not None:
        raise ValueError("vlm applies to smolvla only")
    if policy == "act":
        # lerobot's ACT preset (lr 1e-5) is for fine-tuning from ImageNet weights;
        # a backbone trained from scratch needs a larger one.
        lr = 1e-4 if lr is None else lr
        overrides.setdefault("optimizer_lr", lr)
        overrides.setdefault("optimizer_lr_backbone", lr)
        return tiny_act_config(
            image_size=image_size, chunk_size=CHUNK_SIZE, n_action_steps=N_ACTION_STEPS, **overrides
        )
    raise ValueError(f"unknown policy {policy!r}; valid policies: {', '.join(POLICIES)}")


def _write_json(path: Path, data) -> None:
    """Write `data` as JSON atomically (a killed process leaves the old file or the new one)."""
    write_atomic(path, lambda tmp: Path(tmp).write_text(json.dumps(data, indent=1)))


def last_checkpoint(output_dir: str | Path) -> Path | None:
    """The run's ``checkpoints/last`` directory (resolved), or None when it has none yet."""
    last = Path(output_dir).expanduser() / "checkpoints" / "last"
    if not (last / "pretrained_model" / "train_config.json").is_file():
        return None
    return last.resolve()


def checkpoint_step(checkpoint_dir: str | Path) -> int:
    """The training step a lerobot checkpoint directory was saved at."""
    from lerobot.common.train_utils import load_training_step
    from lerobot.utils.constants import TRAINING_STATE_DIR

    return int(load_training_step(Path(checkpoint_dir) / TRAINING_STATE_DIR))


def prune_checkpoints(output_dir: str | Path, keep: int = KEEP_CHECKPOINTS) -> list[Path]:
    """Delete all but the newest `keep` step checkpoints (never the one ``last`` points to)."""
    root = Path(output_dir).expanduser() / "checkpoints"
    if not root.is_dir():
        return []
    last = (root / "last").resolve() if (root / "last").exists() else None
    steps = sorted(
        (d for d in root.iterdir() if d.is_dir() and not d.is_symlink() and d.name.isdigit()),
        key=lambda d: int(d.name),
    )
    removed = []
    for d in steps[: max(0, len(steps) - max(keep, 1))]:
        if last is not None and d.resolve() == last:
            continue
        shutil.rmtree(d, ignore_errors=True)
        removed.append(d)
    return removed


def _repoint_checkpoint_vlm(checkpoint_dir: Path) -> str | None:
    """Point a run checkpoint's SmolVLA backbone (config + tokenizer step) at this checkout.

    A run's checkpoints store the absolute backbone path of the checkout that
    trained them; a resumed segment may run from another one.
    """
    from pfd_gym.policies.checkpoints import point_tokenizer
    from pfd_gym.policies.tiny_vlm import resolve_vlm_dir

    pretrained = checkpoint_dir / "pretrained_model"
    config_file = pretrained / "config.json"
    config = json.loads(config_file.read_text())
    if "vlm_model_name" not in config:
        return None
    vlm = str(resolve_vlm_dir(config["vlm_model_name"]))
    if config["vlm_model_name"] != vlm:
        config["vlm_model_name"] = vlm
        _write_json(config_file, config)
    for f in pretrained.glob("policy_*processor.json"):
        data = json.loads(f.read_text())
        before = json.dumps(data)
        point_tokenizer(data, vlm)
        if json.dumps(data) != before:
            _write_json(f, data)
    return vlm


def _summarise(record: dict) -> dict:
    """Recompute the run-level fields of a training record from its segments."""
    segments = record.get("segments", [])
    curve = [point for seg in segments for point in seg["loss_curve"]]
    seconds = sum(seg["seconds"] for seg in segments)
    steps = segments[-1]["end_step"] if segments else 0
    trained = sum(seg["end_step"] - seg["start_step"] for seg in segments)
    tail = [loss for _, loss in curve[-5:]]
    record.update(
        steps=steps,
        # not rounded to a coarse unit: a seconds-long run must keep a duration above zero
        seconds=round(seconds, 3),
        hours=seconds / 3600,
        steps_per_second=round(trained / seconds, 3) if seconds > 0 else None,
        # mean of the last five logged training losses (each a mean over log_freq steps)
        final_loss=round(sum(tail) / len(tail), 5) if tail else None,
        loss_curve=curve,
        command=segments[0]["command"] if segments else None,
        commands=[seg["command"] for seg in segments],
    )
    return record


def _cut_record(record: dict, step: int) -> dict:
    """The record cut back to `step`: what a segment resumed from that checkpoint extends.

    Segments (or their ends) past `step` trained steps that the checkpoint does not
    hold (a segment killed between two checkpoints is only recorded up to its last
    checkpoint anyway); they are dropped.
    """
    kept = []
    for seg in record.get("segments", []):
        if seg["start_step"] >= step and kept:
            break
        seg = dict(seg)
        if seg["end_step"] > step:
            seg["end_step"] = step
            seg["loss_curve"] = [p for p in seg["loss_curve"] if p[0] <= step]
        kept.append(seg)
    record = dict(record, segments=kept)
    return _summarise(record)


def train_policy(
    policy: str,
    dataset_root: str | Path | None,
    output_dir: str | Path,
    *,
    steps: int | None,
    batch_size: int = 32,
    lr: float | None = None,
    num_workers: int | None = 1,
    seed: int = 1000,
    threads: int = 2,
    log_freq: int = 100,
    save_freq: int | None = 0,
    keep_checkpoints: int = KEEP_CHECKPOINTS,
    vlm: str | Path | None = None,
    resume: bool = False,
    command: str | None = None,
    policy_overrides: dict | None = None,
) -> dict:
    """Train `policy` on the LeRobotDataset at `dataset_root`; returns the run's training record.

    With ``resume=True`` the run at `output_dir` continues from its last checkpoint
    with the settings stored there (lerobot's resume); `steps` (the target),
    `save_freq`, `num_workers` and `dataset_root`, when not None, replace the
    stored ones, the other arguments are ignored. The record (also written to
    ``output_dir / RUN_RECORD`` at every checkpoint) holds one segment per call.
    """
    import lerobot
    import lerobot.scripts.lerobot_train as lerobot_train
    import torch
    from lerobot.configs.default import DatasetConfig, WandBConfig
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.datasets import LeRobotDatasetMetadata

    from pfd_gym.data.video import video_backend
    from pfd_gym.policies.tiny_vlm import vlm_reference

    torch.set_num_threads(threads)
    output_dir = Path(output_dir).expanduser().resolve()
    record_file = output_dir / RUN_RECORD
    argv = [sys.argv[0] or "pfd-train"]
    if resume:
        checkpoint = last_checkpoint(output_dir)
        if checkpoint is None:
            raise FileNotFoundError(f"{output_dir} has no checkpoints/last to resume from")
        start_step = checkpoint_step(checkpoint)
        vlm_dir = _repoint_checkpoint_vlm(checkpoint)
        config_file = checkpoint / "pretrained_model" / "train_config.json"
        cfg = TrainPipelineConfig.from_pretrained(config_file)
        if cfg.policy.type != policy:
            raise ValueError(f"{output_dir} trains {cfg.policy.type!r}, not {policy!r}")
        cfg.resume = True
        cfg.output_dir = output_dir
        if vlm_dir is not None:
            cfg.policy.vlm_model_name = vlm_dir
        if steps is not None:
            cfg.steps = steps
        if save_freq is not None:
            cfg.save_freq = save_freq if save_freq > 0 else cfg.steps
        if num_workers is not None:
            cfg.num_workers = num_workers
            cfg.dataloader_multiprocessing_context = "fork" if num_workers > 0 else None
        if dataset_root is not None:
            cfg.dataset.root = str(Path(dataset_root).expanduser().resolve())
        dataset_root = Path(cfg.dataset.root)
        # lerobot's resume reads the checkpoint from --config_path on the command line.
        argv.append(f"--config_path={config_file}")
        log_freq = cfg.log_freq
        cfg_policy = cfg.policy
        if record_file.is_file():
            record = _cut_record(json.loads(record_file.read_text()), start_step)
        else:
            record = {"policy": cfg_policy.type, "segments": []}
    else:
        if dataset_root is None or steps is None:
            raise ValueError("a new run needs dataset_root and steps")
        dataset_root = Path(dataset_root).expanduser().resolve()
        num_workers = 1 if num_workers is None else num_workers
        save_freq = 0 if save_freq is None else save_freq
        start_step = 0
        meta = LeRobotDatasetMetadata(repo_id=f"pfd_gym/{dataset_root.name}", root=dataset_root)
        image_size = int(meta.features["observation.image"]["shape"][0])
        cfg_policy = policy_config(policy, image_size=image_size, lr=lr, vlm=vlm, **(policy_overrides or {}))
        cfg = TrainPipelineConfig(
            dataset=DatasetConfig(repo_id=meta.repo_id, root=str(dataset_root), video_backend=video_backend()),
            policy=cfg_policy,
            output_dir=output_dir,
            job_name=f"pfd_gym_{policy}_{dataset_root.name}",
            seed=seed,
            num_workers=num_workers,
            # fork: the workers inherit the imported modules (spawn re-imports
            # torch + lerobot per worker, slow on 2 cores).
            dataloader_multiprocessing_context="fork" if num_workers > 0 else None,
            batch_size=batch_size,
            steps=steps,
            env_eval_freq=0,
            log_freq=log_freq,
            save_freq=save_freq if save_freq > 0 else steps,
            wandb=WandBConfig(enable=False),
        )
        record = {
            "policy": policy,
            "lerobot_version": lerobot.__version__,
            "torch_version": torch.__version__,
            "dataset": dataset_summary(dataset_root),
            "image_size": image_size,
            "batch_size": batch_size,
            "lr": cfg_policy.optimizer_lr,
            "seed": seed,
            "threads": threads,
            "num_workers": num_workers,
            "chunk_size": cfg_policy.chunk_size,
            "n_action_steps": cfg_policy.n_action_steps,
            "segments": [],
        }
        if hasattr(cfg_policy, "vlm_model_name"):
            record["vlm"] = vlm_reference(cfg_policy.vlm_model_name)
            record["num_vlm_layers"] = cfg_policy.num_vlm_layers
    record.update(target_steps=cfg.steps, save_freq=cfg.save_freq, log_freq=log_freq)
    record["pretrained_dir"] = str(output_dir / "checkpoints" / "last" / "pretrained_model")

    segment = {
        "command": command or "train_policy(...)",
        "started": dt.datetime.now().astimezone().isoformat(timespec="seconds"),
        "start_step": start_step,
        "end_step": start_step,
        "seconds": 0.0,
        "threads": threads,
        "num_workers": cfg.num_workers,
        "loss_curve": [],
    }
    record["segments"].append(segment)
    recorder = _LossRecorder()
    start = time.perf_counter()
    first_log = (start_step // log_freq + 1) * log_freq

    def flush(step: int) -> None:
        # lerobot prints the step rounded ("2K"); the i-th line of this segment is
        # the i-th multiple of log_freq after the step it started from.
        curve = [[first_log + i * log_freq, loss] for i, (_, loss) in enumerate(recorder.curve)]
        segment["loss_curve"] = [p for p in curve if p[0] <= step]
        segment["end_step"] = step
        segment["seconds"] = round(time.perf_counter() - start, 3)
        output_dir.mkdir(parents=True, exist_ok=True)
        _write_json(record_file, _summarise(record))

    original_update = lerobot_train.update_last_checkpoint

    def update_last_checkpoint(checkpoint_dir):
        # Called by lerobot's loop right after a checkpoint is complete on disk.
        out = original_update(checkpoint_dir)
        flush(int(Path(checkpoint_dir).name))
        prune_checkpoints(output_dir, keep_checkpoints)
        return out

    logging.getLogger().addFilter(recorder)
    lerobot_train.update_last_checkpoint = update_last_checkpoint
    saved_argv = sys.argv
    sys.argv = argv
    try:
        lerobot_train.train(cfg)
    finally:
        sys.argv = saved_argv
        lerobot_train.update_last_checkpoint = original_update
        logging.getLogger().removeFilter(recorder)
    flush(cfg.steps)
    return record


def export_run(output_dir: str | Path, export: str | Path, weights_dtype: str = "float32") -> Path:
    """Export the run's last checkpoint (pfd-gym layout) with its accumulated training record."""
    from pfd_gym.policies.checkpoints import export_checkpoint

    output_dir = Path(output_dir).expanduser()
    checkpoint = last_checkpoint(output_dir)
    if checkpoint is None:
        raise FileNotFoundError(f"{output_dir} has no checkpoints/last")
    record = json.loads((output_dir / RUN_RECORD).read_text()) if (output_dir / RUN_RECORD).is_file() else {}
    record = _cut_record(record, checkpoint_step(checkpoint)) if record.get("segments") else record
    return export_checkpoint(checkpoint / "pretrained_model", export, weights_dtype=weights_dtype, training=record)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("policy", choices=POLICIES)
    parser.add_argument("--dataset", default=None, help="local LeRobotDataset directory (pfd-record --root)")
    parser.add_argument("--output-dir", required=True, help="lerobot run directory (must not exist unless --resume)")
    parser.add_argument("--steps", type=int, default=None, help="target number of steps (with --resume: default the run's)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --output-dir from its last checkpoint")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--lr", type=float, default=None, help="peak learning rate (default: policy preset)")
    parser.add_argument(
        "--vlm",
        default=None,
        help="smolvla: backbone directory, a name under pfd_gym/assets (e.g. smolvlm_256x8) or a path "
        "(default: tiny_smolvlm)",
    )
    parser.add_argument("--num-workers", type=int, default=None, help="data-loader workers (default 1)")
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    parser.add_argument("--log-freq", type=int, default=100)
    parser.add_argument(
        "--save-freq", type=int, default=None, help="write a lerobot checkpoint every N steps (default: at the end only)"
    )
    parser.add_argument("--keep", type=int, default=KEEP_CHECKPOINTS, help="step checkpoints kept besides the newest")
    parser.add_argument("--export", default=None, help="write the final checkpoint here (pfd-gym layout)")
    parser.add_argument(
        "--export-only", action="store_true", help="only export the run's last checkpoint (with --export), no training"
    )
    parser.add_argument(
        "--weights-dtype",
        default="float32",
        choices=("float32", "float16", "bfloat16"),
        help="dtype of the exported weights (loaded back as float32)",
    )
    args = parser.parse_args(argv)
    command = "pfd-train " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))

    if args.export_only:
        if not args.export:
            parser.error("--export-only needs --export")
        out = export_run(args.output_dir, args.export, args.weights_dtype)
        print(json.dumps({"exported": str(out)}))
        return
    if not args.resume and (args.dataset is None or args.steps is None):
        parser.error("a new run needs --dataset and --steps")
    record = train_policy(
        args.policy,
        args.dataset,
        args.output_dir,
        steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        num_workers=args.num_workers,
        seed=args.seed,
        threads=args.threads,
        log_freq=args.log_freq,
        save_freq=args.save_freq,
        keep_checkpoints=args.keep,
        vlm=args.vlm,
        resume=args.resume,
        command=command,
    )
    if args.export:
        export_run(args.output_dir, args.export, args.weights_dtype)
    summary = {k: v for k, v in record.items() if k not in ("loss_curve", "segments")}
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
