"""Train pfd-gym's reference policies with lerobot's own training loop.

    pfd-train smolvla --dataset ~/.cache/pfd_gym/datasets/mw4 --steps 12000 \\
        --output-dir /tmp/pfd/train/smolvla_mw4 --export pfd_gym/assets/checkpoints/smolvla_mw4
    pfd-train act --dataset ~/.cache/pfd_gym/datasets/mw4 --steps 6000 \\
        --output-dir /tmp/pfd/train/act_mw4 --export pfd_gym/assets/checkpoints/act_mw4 \\
        --weights-dtype float16

The policy config comes from `pfd_gym.policies` (`tiny_smolvla_config`,
`tiny_act_config`); the run itself is ``lerobot.scripts.lerobot_train.train``
with a `TrainPipelineConfig` built here (no environment evaluation, no hub, no
wandb). ``--export`` then copies the final checkpoint into a self-contained,
machine-independent directory (`pfd_gym.policies.checkpoints.export_checkpoint`)
together with ``training.json``: the command, timings and the loss curve.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import shlex
import sys
import time
from pathlib import Path

POLICIES = ("smolvla", "act")

#: Executed actions per predicted chunk (the rest of the chunk is dropped and
#: the policy replans). DESIGN.md section 5: 5 of 10 beat 10 of 10 clearly.
CHUNK_SIZE = 10
N_ACTION_STEPS = 5

_LOSS_RE = re.compile(r"step:(\S+) .*?loss:([0-9.eE+-]+)")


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


def policy_config(policy: str, image_size: int = 64, lr: float | None = None, **overrides):
    """The pfd-gym config of `policy` for (3, image_size, image_size) images and 4-dim state/action."""
    from pfd_gym.policies import tiny_act_config, tiny_smolvla_config

    if policy == "smolvla":
        if lr is not None:
            overrides.setdefault("optimizer_lr", lr)
        return tiny_smolvla_config(
            image_size=image_size, chunk_size=CHUNK_SIZE, n_action_steps=N_ACTION_STEPS, **overrides
        )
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


def train_policy(
    policy: str,
    dataset_root: str | Path,
    output_dir: str | Path,
    *,
    steps: int,
    batch_size: int = 32,
    lr: float | None = None,
    num_workers: int = 1,
    seed: int = 1000,
    threads: int = 2,
    log_freq: int = 100,
    save_freq: int = 0,
    policy_overrides: dict | None = None,
) -> dict:
    """Train `policy` on the LeRobotDataset at `dataset_root`; returns a training record."""
    import torch
    from lerobot.configs.default import DatasetConfig, WandBConfig
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.datasets import LeRobotDatasetMetadata
    from lerobot.scripts.lerobot_train import train

    torch.set_num_threads(threads)
    dataset_root = Path(dataset_root).expanduser().resolve()
    meta = LeRobotDatasetMetadata(repo_id=f"pfd_gym/{dataset_root.name}", root=dataset_root)
    image_size = int(meta.features["observation.image"]["shape"][0])
    cfg_policy = policy_config(policy, image_size=image_size, lr=lr, **(policy_overrides or {}))
    cfg = TrainPipelineConfig(
        dataset=DatasetConfig(repo_id=meta.repo_id, root=str(dataset_root)),
        policy=cfg_policy,
        output_dir=Path(output_dir),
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
    recorder = _LossRecorder()
    logging.getLogger().addFilter(recorder)
    start = time.perf_counter()
    try:
        train(cfg)
    finally:
        logging.getLogger().removeFilter(recorder)
    seconds = time.perf_counter() - start
    # lerobot prints the step rounded ("2K"); the i-th line is step (i + 1) * log_freq.
    curve = [[(i + 1) * log_freq, loss] for i, (_, loss) in enumerate(recorder.curve)]
    tail = [loss for _, loss in curve[-5:]]
    import lerobot

    return {
        "policy": policy,
        "lerobot_version": lerobot.__version__,
        "torch_version": torch.__version__,
        "dataset": dataset_summary(dataset_root),
        "image_size": image_size,
        "steps": steps,
        "batch_size": batch_size,
        "lr": cfg_policy.optimizer_lr,
        "seed": seed,
        "threads": threads,
        "num_workers": num_workers,
        "chunk_size": cfg_policy.chunk_size,
        "n_action_steps": cfg_policy.n_action_steps,
        "seconds": round(seconds, 1),
        "steps_per_second": round(steps / seconds, 2),
        # mean of the last five logged training losses (each a mean over log_freq steps)
        "final_loss": round(sum(tail) / len(tail), 5) if tail else None,
        "loss_curve": curve,
        "pretrained_dir": str(Path(output_dir) / "checkpoints" / "last" / "pretrained_model"),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("policy", choices=POLICIES)
    parser.add_argument("--dataset", required=True, help="local LeRobotDataset directory (pfd-record --root)")
    parser.add_argument("--output-dir", required=True, help="lerobot run directory (must not exist)")
    parser.add_argument("--steps", type=int, required=True)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--lr", type=float, default=None, help="peak learning rate (default: policy preset)")
    parser.add_argument("--num-workers", type=int, default=1)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    parser.add_argument("--log-freq", type=int, default=100)
    parser.add_argument("--save-freq", type=int, default=0, help="also keep lerobot checkpoints every N steps")
    parser.add_argument("--export", default=None, help="write the final checkpoint here (pfd-gym layout)")
    parser.add_argument(
        "--weights-dtype",
        default="float32",
        choices=("float32", "float16", "bfloat16"),
        help="dtype of the exported weights (loaded back as float32)",
    )
    args = parser.parse_args(argv)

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
    )
    record["command"] = "pfd-train " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    out = Path(args.output_dir) / "pfd_gym_training.json"
    out.write_text(json.dumps(record, indent=1))
    if args.export:
        from pfd_gym.policies.checkpoints import export_checkpoint

        export_checkpoint(record["pretrained_dir"], args.export, weights_dtype=args.weights_dtype, training=record)
    summary = {k: v for k, v in record.items() if k != "loss_curve"}
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
