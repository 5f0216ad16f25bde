"""Latency and memory of one monitored inference against an unmonitored one.

For K = 2..5 it times ``PFD.predict`` in its three modes -- batched (the
default: variant 0 as its own exact pass, the K-1 perturbed variants in one
pass), one-pass (all K variants in one pass, ``exact_base=False``) and
sequential (K passes) -- against the policy's own ``predict_action_chunk`` on
the same batch and noise, and reports
the extra memory PFD holds against the model's parameter bytes, measured with
the allocator (glibc's heap on the CPU, torch's caching allocator on a GPU:
`pfd_gym.memory.allocated_bytes`) around building, resetting and running one
monitor, next to the factors' own size.  Two models: the tiny SmolVLA pfd-gym trains, and SmolVLA on
the full-size architecture of its default VLM (SmolVLM2-500M; random weights
from a config written here, nothing downloaded).

    python benchmarks/bench_overhead.py            # both models
    python benchmarks/bench_overhead.py --only tiny
    python benchmarks/bench_overhead.py --memory-only   # the memory columns, no timing

Ratios are measured in one run, interleaved, median of ``--repeats`` calls.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import torch

from pfd_gym import PFD
from pfd_gym.memory import allocated_bytes
from pfd_gym.policies import make_policy_from_config, tiny_smolvla_config
from pfd_gym.policies.tiny_vlm import write_tiny_vlm

# SmolVLM2-500M-Video-Instruct's architecture (text: SmolLM2-360M, vision: SigLIP-B/16 at 512 px).
FULL_VLM = dict(
    hidden_size=960,
    num_layers=32,
    num_heads=15,
    num_kv_heads=5,
    intermediate_size=2560,
    vision_hidden_size=768,
    vision_layers=12,
    vision_heads=12,
    vision_intermediate_size=3072,
    image_size=512,
    patch_size=16,
    scale_factor=4,
)


def build(kind: str, tmp: str):
    if kind == "tiny":
        config = tiny_smolvla_config()
        image = 64
    else:
        vlm_dir = write_tiny_vlm(f"{tmp}/smolvlm2_500m", **FULL_VLM)
        # SmolVLA's own defaults (16 VLM layers, chunk 50, 10 denoising steps) on that VLM.
        config = tiny_smolvla_config(
            image_size=512, chunk_size=50, vlm_dir=vlm_dir, num_vlm_layers=16, max_state_dim=32, max_action_dim=32
        )
        image = 512
    torch.manual_seed(0)
    policy = make_policy_from_config(config).eval()
    g = torch.Generator().manual_seed(0)
    tokens = torch.randint(10, 60, (1, 8), generator=g)
    batch = {
        "observation.image": torch.rand(1, 3, image, image, generator=g),
        "observation.state": torch.rand(1, 4, generator=g),
        "observation.language.tokens": tokens,
        "observation.language.attention_mask": torch.ones_like(tokens, dtype=torch.bool),
    }
    noise = torch.randn(1, config.chunk_size, config.max_action_dim, generator=g)
    return policy, batch, noise


def timed(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def held_bytes(policy, batch, noise, k: int) -> tuple[int, int]:
    """(bytes the allocator holds for one default PFD after reset and one predict, its factors' bytes)."""
    warm = PFD(policy, sigma=0.1, num_variants=k)
    warm.predict(dict(batch), noise=noise)  # first-call allocations of this batch layout
    del warm
    before = allocated_bytes()
    monitor = PFD(policy, sigma=0.1, num_variants=k)
    monitor.reset()
    monitor.predict(dict(batch), noise=noise)
    return allocated_bytes() - before, monitor.extra_bytes


def memory(kind: str, tmp: str) -> list[str]:
    policy, batch, noise = build(kind, tmp)
    param_bytes = sum(p.numel() * p.element_size() for p in policy.parameters())
    rows = []
    for k in range(2, 6):
        held, factors = held_bytes(policy, batch, noise, k)
        rows.append(f"| {kind} | {k} | {param_bytes / 2**20:.1f} | {held / 2**20:.2f} | {factors / 2**20:.2f} "
                    f"| {100 * held / param_bytes:.1f}% |")
        print(rows[-1], flush=True)
    return rows


def bench(kind: str, repeats: int, tmp: str) -> list[str]:
    policy, batch, noise = build(kind, tmp)
    param_bytes = sum(p.numel() * p.element_size() for p in policy.parameters())
    rows = []
    for k in range(2, 6):
        held, _ = held_bytes(policy, batch, noise, k)
        monitors = {
            "batched": PFD(policy, sigma=0.1, num_variants=k),
            "one-pass": PFD(policy, sigma=0.1, num_variants=k, exact_base=False),
            "sequential": PFD(policy, sigma=0.1, num_variants=k, mode="sequential"),
        }
        for m in monitors.values():
            m.reset()
            m.predict(dict(batch), noise=noise)  # warm-up
        policy.predict_action_chunk(dict(batch), noise=noise)
        times = {"base": [], **{name: [] for name in monitors}}
        for _ in range(repeats):  # interleaved so that machine noise hits all three alike
            times["base"] += timed(lambda: policy.predict_action_chunk(dict(batch), noise=noise), 1)
            for name, m in monitors.items():
                times[name] += timed(lambda: m.predict(dict(batch), noise=noise), 1)
        med = {name: statistics.median(v) for name, v in times.items()}
        extra = held
        base = med["base"]
        rows.append(
            f"| {kind} | {k} | {base * 1e3:.1f} | {med['batched'] / base:.2f}x | {med['one-pass'] / base:.2f}x "
            f"| {med['sequential'] / base:.2f}x | {med['batched'] / med['sequential']:.2f} "
            f"| {param_bytes / 2**20:.1f} | {extra / 2**20:.2f} | {100 * extra / param_bytes:.1f}% |"
        )
        print(rows[-1], flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=["tiny", "full"], default=None)
    parser.add_argument("--repeats", type=int, default=None, help="timed calls per setting (default 20 tiny, 3 full)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--memory-only", action="store_true", help="only the allocator-measured memory, no timing")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    kinds = ["tiny", "full"] if args.only is None else [args.only]
    if args.memory_only:
        print("| model | K | params MiB | held MiB (allocator) | factors MiB | held / params |\n|---|---|---|---|---|---|")
        with tempfile.TemporaryDirectory() as tmp:
            for kind in kinds:
                memory(kind, tmp)
        return
    header = (
        "| model | K | unmonitored ms | batched (default) | one-pass | sequential "
        "| batched / sequential | params MiB | held MiB (allocator) | held / params |\n"
        "|---|---|---|---|---|---|---|---|---|---|"
    )
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, CPU")
    print(header, flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        for kind in kinds:
            repeats = args.repeats or (20 if kind == "tiny" else 3)
            bench(kind, repeats, tmp)


if __name__ == "__main__":
    main()
