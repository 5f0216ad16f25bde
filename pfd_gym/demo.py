"""pfd-demo: PFD scoring a tiny SmolVLA, one line per inference.

The policy is the real lerobot SmolVLA class on pfd-gym's tiny SmolVLM
backbone with random weights, fed a short stream of synthetic camera frames
and states; the numbers show the mechanics (K variants, one batched pass,
u_t, the window U_t), not detection quality, which needs a trained policy.
"""

from __future__ import annotations

import argparse

import torch
from tqdm import tqdm

from . import PFD
from .policies import IMAGE_KEY, STATE_KEY, make_policy_from_config, make_processors, tiny_smolvla_config
from .scoring import RunningWindow


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="pfd-demo", description=__doc__.splitlines()[0])
    parser.add_argument("--inferences", type=int, default=10)
    parser.add_argument("--sigma", type=float, default=0.5)
    parser.add_argument("--num-variants", type=int, default=5)
    parser.add_argument("--window", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--task", default="open the drawer")
    args = parser.parse_args(argv)

    torch.manual_seed(args.seed)
    config = tiny_smolvla_config()
    policy = make_policy_from_config(config)
    pre, _ = make_processors(config)
    pfd = PFD(policy, sigma=args.sigma, num_variants=args.num_variants, seed=args.seed)
    pfd.reset()
    window = RunningWindow(args.window)
    g = torch.Generator().manual_seed(args.seed)
    frame = torch.rand(3, 64, 64, generator=g)
    rows = []
    for t in tqdm(range(1, args.inferences + 1), desc="PFD inferences", unit="chunk"):
        frame = (frame + 0.05 * torch.randn(frame.shape, generator=g)).clamp(0, 1)
        obs = {IMAGE_KEY: frame, STATE_KEY: torch.rand(4, generator=g), "task": args.task}
        chunk, u = pfd.predict(pre(obs))
        rows.append((t, float(u[0]), window.push(float(u[0])), tuple(chunk.shape)))
    print(f"\nPFD on a tiny SmolVLA (random weights): K={args.num_variants}, sigma={args.sigma}, "
          f"{len(pfd.target_names)} target layers, window {args.window}\n")
    print("| t | u_t | U_t | executed chunk |\n|---|---|---|---|")
    for t, u, big_u, shape in rows:
        print(f"| {t} | {u:.3e} | {big_u:.3e} | {shape} |")
    print(f"\nU_max = {window.max:.3e}")


if __name__ == "__main__":
    main()
