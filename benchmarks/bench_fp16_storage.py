"""How much storing a checkpoint's weights in float16 changes its action chunks.

    python benchmarks/bench_fp16_storage.py --float32 DIR --float16 act_mw4 --dataset ~/.cache/pfd_gym/datasets/mw4

``--float32`` is the same training run exported with ``pfd-train ... --export
DIR --weights-dtype float32`` (not shipped: 45 MB for ACT); ``--float16`` the
shipped checkpoint (name or directory). Both predict chunks for ``--frames``
random frames of the demonstration dataset (seed 0); prints the mean and max
absolute difference of the post-processed actions.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from pfd_gym.policies.checkpoints import load_reference_policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--float32", required=True, help="float32 export of the same run")
    parser.add_argument("--float16", default="act_mw4", help="the float16 checkpoint (name or directory)")
    parser.add_argument("--dataset", required=True, help="LeRobotDataset root of the demonstrations")
    parser.add_argument("--frames", type=int, default=256)
    args = parser.parse_args()

    from lerobot.datasets import LeRobotDataset

    torch.set_num_threads(2)
    p32, pre32, post32 = load_reference_policy(args.float32)
    p16, pre16, post16 = load_reference_policy(args.float16)
    ds = LeRobotDataset("pfd_gym/demonstrations", root=args.dataset)
    idx = np.random.default_rng(0).choice(len(ds), args.frames, replace=False)
    diffs = []
    for i in idx:
        item = ds[int(i)]
        batch = {"observation.image": item["observation.image"][None],
                 "observation.state": item["observation.state"][None], "task": [item["task"]]}
        with torch.inference_mode():
            a = post32(p32.predict_action_chunk(pre32(dict(batch))))
            b = post16(p16.predict_action_chunk(pre16(dict(batch))))
        diffs.append((a - b).abs())
    d = torch.stack(diffs)
    print(f"float16 vs float32 chunks, {args.frames} frames x {tuple(d.shape[-2:])}: "
          f"mean |diff| {d.mean():.2e}, max {d.max():.2e}")


if __name__ == "__main__":
    main()
