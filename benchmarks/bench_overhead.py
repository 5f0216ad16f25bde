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
    python benchmarks/bench_overhead.py --critical-path --only full --ks 5   # sync against async
    python benchmarks/bench_overhead.py --sharable --ks 2,5,8   # how much the perturbed variants could reuse
    python benchmarks/bench_overhead.py --methods --only tiny   # every monitor of make_monitor at K = 5

Ratios are measured in one run, interleaved, median of ``--repeats`` calls.

``--critical-path`` times the control loop instead of one call: episodes of
``--inferences`` inferences, each followed by the chunk's execution on the
robot, modelled as ``--period`` seconds of idle CPU (default: the policy's
``n_action_steps / --fps``; a sleep, since a robot's motors use no CPU of
ours, unlike a simulator's steps).  Per K it interleaves episodes of the
unmonitored policy, the synchronous PFD and `AsyncMonitor(PFD)`, and reports
the critical-path latency (observation to executed chunk, median over the
inferences after the first of each episode, the ones that can meet a worker
still busy), the total compute per inference (CPU seconds of the process,
every thread, per inference), and the alarm delay (seconds from the executed
chunk to its score, and the share of scores ready before the next inference
starts).  Whether the worker finishes within the period decides the async
numbers: say which period a table was measured with.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import torch
from tqdm.auto import tqdm

from pfd_gym import PFD
from pfd_gym.memory import allocated_bytes
from pfd_gym.monitors import AsyncMonitor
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


def build(kind: str, tmp: str, device: str = "cpu"):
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
    if device != "cpu":
        policy = policy.to(device)
        batch = {k: v.to(device) for k, v in batch.items()}
        noise = noise.to(device)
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


#: every monitor make_monitor builds, in the order of docs/benchmark.md's comparison table
METHOD_NAMES = ("pfd", "activation_noise", "sampling", "ace", "stac", "pca_kmeans", "rnd", "learned", "ensemble")


def _fitted(name: str, policy, batch, noise, k: int, members: list):
    """Monitor ``name`` at K = ``k`` (the ensemble: ``k - 1`` members), fitted where it must be on a few
    recorded inferences of ``batch`` (its cost per inference does not depend on what it learned)."""
    from pfd_gym.monitors import InputRecorder, ReferenceSet, make_monitor

    kwargs = {"num_variants": k} if name not in ("pca_kmeans", "rnd", "learned", "ensemble") else {}
    if name == "ace":
        kwargs.update(scale=1.0, positions="absolute")
    if name == "ensemble":
        kwargs["members"] = members
    if name == "stac":  # these configs execute the whole chunk (n_action_steps = chunk_size): half of it overlaps
        kwargs["shift"] = policy.config.chunk_size // 2
    if name == "pca_kmeans":
        kwargs["n_clusters"] = 2
    monitor = make_monitor(name, policy, **kwargs)
    if type(monitor).needs_reference(kwargs):
        recorder = InputRecorder(policy)
        rollouts = []
        for r in range(4):
            recorder.reset(seed=r)
            for t in range(3):
                b = dict(batch)
                b["observation.state"] = batch["observation.state"] + 0.1 * (r + t)
                recorder.predict(b, noise=noise)
            rollouts.append(recorder.finish(success=r % 2 == 0 or name != "learned"))  # it needs failures
        monitor.fit(rollouts if name == "learned" else ReferenceSet(rollouts))
    return monitor


def methods(kind: str, k: int, repeats: int, tmp: str) -> list[str]:
    """Each monitor's time per inference against the unmonitored policy's (interleaved), and what it holds."""
    policy, batch, noise = build(kind, tmp)
    param_bytes = sum(p.numel() * p.element_size() for p in policy.parameters())
    members = []
    for seed in range(1, k):  # the ensemble's other trainings: random weights of the same config
        torch.manual_seed(seed)
        members.append(make_policy_from_config(policy.config).eval())
    rows = []
    monitors = {}
    # the rows need every monitor's interleaved times, so they print at the end; at full size the
    # fits and calls take most of an hour on CPU, hence the progress bars (stderr)
    for name in tqdm(METHOD_NAMES, desc=f"{kind}: fit", unit="monitor"):
        for _ in range(2):  # the first build makes this batch layout's first-call allocations (as held_bytes)
            monitors.pop(name, None)
            before = allocated_bytes()
            monitor = _fitted(name, policy, batch, noise, k, members if name == "ensemble" else [])
            monitor.reset()
            monitor.predict(dict(batch), noise=noise)
            held = allocated_bytes() - before
            monitors[name] = (monitor, held)
            del monitor
        if name == "ensemble":  # the members were built before: their weights are what it holds
            monitors[name] = (monitors[name][0],
                              held + sum(p.numel() * p.element_size() for m in members for p in m.parameters()))
    policy.predict_action_chunk(dict(batch), noise=noise)
    times = {"base": [], **{name: [] for name in monitors}}
    for _ in tqdm(range(repeats), desc=f"{kind}: interleaved calls", unit="round"):  # machine noise hits all alike
        times["base"] += timed(lambda: policy.predict_action_chunk(dict(batch), noise=noise), 1)
        for name, (m, _) in monitors.items():
            if name == "stac":
                m.reset()  # STAC compares with the previous inference: the same work at every call but the first
                m.predict(dict(batch), noise=noise)
            times[name] += timed(lambda: m.predict(dict(batch), noise=noise), 1)
    base = statistics.median(times["base"])
    for name, (m, held) in monitors.items():
        med = statistics.median(times[name])
        rows.append(f"| {kind} | {name} | {k} | {base * 1e3:.1f} | {med * 1e3:.1f} | {med / base:.2f}x "
                    f"| {param_bytes / 2**20:.1f} | {held / 2**20:.2f} | {100 * held / param_bytes:.1f}% |")
        print(rows[-1], flush=True)
    return rows


def sharable(kind: str, ks: list[int], repeats: int, tmp: str) -> list[str]:
    """How much of a default monitored inference is computation identical in all K-1 perturbed variants.

    With the preset targets (the MLP ``down_proj`` of text layers 1..) the
    perturbed pass's VLM text layer 0 is the base pass's, and so is layer 1 up
    to its ``down_proj`` (its K/V cache included); in the first denoising step
    every variant starts from the same noise, so the action expert's layers 0
    and 1 see identical inputs too (their K/V come from the shared cache).
    Timed inside the default ``PFD.predict`` (variant 0's pass, then the
    perturbed pass) by forward pre-hooks on each layer's ``input_layernorm``:
    layers 0-1 span from layer 0's call to layer 2's (the VLM layers run only
    in the prefix, the expert's once per denoising step).  The perturbed
    pass's share is an upper bound on what reusing variant 0's results could
    save, since the sharing itself (repeating the shared tensors, adding layer
    1's low-rank path) is not subtracted; the same layers in variant 0's pass
    (batch B) are what computing them once inside the perturbed pass would
    still cost.
    """
    policy, batch, noise = build(kind, tmp)
    vlm = policy.model.vlm_with_expert
    text, expert = vlm.get_vlm_model().text_model, vlm.lm_expert
    shared = 2  # layers 0 and 1: with the preset, the first perturbed module is layer 1's down_proj
    stamps: list[tuple[str, int, float]] = []

    def stamp(where, index):
        def hook(module, args):
            stamps.append((where, index, time.perf_counter()))
        return hook

    handles = []
    for where, layers in (("text", text.layers), ("expert", expert.layers)):
        for i, layer in enumerate(layers[: shared + 1]):
            handles.append(layer.input_layernorm.register_forward_pre_hook(stamp(where, i)))
    rows = []
    try:
        for k in ks:
            monitor = PFD(policy, sigma=0.1, num_variants=k)
            monitor.reset()
            monitor.predict(dict(batch), noise=noise)  # warm-up
            first = min(int(n.split(".layers.")[1].split(".")[0]) for n in monitor.target_names)
            if first != shared - 1:
                raise RuntimeError(f"the preset's first perturbed layer is {first}, not {shared - 1}")
            per = {"total": [], "base": [], "text": [], "expert": [], "text0": [], "expert0": []}
            for _ in range(repeats):
                t0 = time.perf_counter()
                policy.predict_action_chunk(dict(batch), noise=noise)
                per["base"].append(time.perf_counter() - t0)
                stamps.clear()
                t0 = time.perf_counter()
                monitor.predict(dict(batch), noise=noise)
                per["total"].append(time.perf_counter() - t0)
                # the base pass (variant 0, batch 1) runs first, then the perturbed pass (batch K-1)
                second = [i for i, s in enumerate(stamps) if s[:2] == ("text", 0)][1]
                for suffix, part in (("0", stamps[:second]), ("", stamps[second:])):
                    for where in ("text", "expert"):
                        # layers 0 and 1 of the prefix (the expert's: of its first denoising step)
                        mine = [s for s in part if s[0] == where]
                        start = next(s[2] for s in mine if s[1] == 0)
                        end = next(s[2] for s in mine if s[1] == shared and s[2] > start)
                        per[where + suffix].append(end - start)
            med = {n: statistics.median(v) for n, v in per.items()}
            total = med["total"]
            pct = {n: f"{100 * med[n] / total:.1f}%" for n in ("text", "expert", "text0", "expert0")}
            rows.append(
                f"| {kind} | {k} | {total / med['base']:.2f}x | {pct['text']} | {pct['expert']} "
                f"| {100 * (med['text'] + med['expert']) / total:.1f}% | {pct['text0']} | {pct['expert0']} |"
            )
            print(rows[-1], flush=True)
    finally:
        for h in handles:
            h.remove()
    return rows


def control_loop(call, inferences: int, period: float) -> dict:
    """One episode: ``inferences`` times (observation -> chunk, then ``period`` s of executing it)."""
    latency, pending = [], []
    cpu0 = time.process_time()
    for _ in range(inferences):
        t0 = time.perf_counter()
        out = call()  # returns once the executed chunk is on the host (what a robot needs)
        latency.append(time.perf_counter() - t0)
        if out is not None:
            pending.append(out)
        time.sleep(period)
    for p in pending:  # the last scores, if the worker is still busy
        p.result()
    cpu = (time.process_time() - cpu0) / inferences
    return {"latency": latency, "cpu": cpu, "pending": pending}


def critical_path(kind: str, ks: list[int], repeats: int, inferences: int, period: float | None, fps: float,
                  tmp: str, variants: list[str], device: str = "cpu") -> list[str]:
    policy, batch, noise = build(kind, tmp, device)
    if period is None:
        period = policy.config.n_action_steps / fps
    print(f"# {kind}: period {period:.3f} s (n_action_steps {policy.config.n_action_steps}"
          f"{f' at {fps:g} Hz' if period == policy.config.n_action_steps / fps else ''}), "
          f"{inferences} inferences per episode, {repeats} episodes per mode", flush=True)
    rows = []
    for k in ks:
        sync = PFD(policy, sigma=0.1, num_variants=k)
        asyncs = {
            "async": dict(),  # the defaults: max_pending=1, the worker pauses while the caller computes a chunk
            "async-nice19": dict(yield_to_caller=False, niceness=19),  # no pausing, lowest OS priority instead
            "async-free": dict(yield_to_caller=False),  # no pausing, same priority: the threads share the cores
            "async-wait": dict(max_pending=0),  # every score before the next chunk
        }
        runners = {name: AsyncMonitor(PFD(policy, sigma=0.1, num_variants=k), **asyncs[name]) for name in variants}
        def unmonitored():
            policy.predict_action_chunk(dict(batch), noise=noise).cpu()

        def synchronous():
            chunk, u = sync.predict(dict(batch), noise=noise)
            chunk.cpu()

        def asynchronous(runner):
            chunk, pending = runner.predict(dict(batch), noise=noise)
            chunk.cpu()
            return pending

        calls = {
            "unmonitored": unmonitored,
            "sync": synchronous,
            **{name: (lambda r=r: asynchronous(r)) for name, r in runners.items()},
        }
        for call in calls.values():  # warm-up (first-call allocations, the worker thread)
            out = call()
            if out is not None:
                out.result()
        stats = {name: {"latency": [], "cpu": [], "delay": [], "in_time": []} for name in calls}
        for _ in range(repeats):  # interleaved, so that the machine's other load hits every mode alike
            for name, call in calls.items():
                ep = control_loop(call, inferences, period)
                stats[name]["latency"] += ep["latency"][1:]
                stats[name]["cpu"].append(ep["cpu"])
                ps = ep["pending"]
                for i, p in enumerate(ps):
                    stats[name]["delay"].append(p.finished - p.submitted)
                    if i + 1 < len(ps):  # ready before the next inference asked for its chunk
                        next_start = ps[i + 1].submitted - ep["latency"][i + 1]
                        stats[name]["in_time"].append(p.finished <= next_start)
        for r in runners.values():
            r.close()
        base = statistics.median(stats["unmonitored"]["latency"])
        base_cpu = statistics.median(stats["unmonitored"]["cpu"])
        for name in calls:
            st = stats[name]
            lat = statistics.median(st["latency"])
            cpu = statistics.median(st["cpu"])
            delay = f"{statistics.median(st['delay']):.2f}" if st["delay"] else "0 (in the call)"
            in_time = f"{100 * sum(st['in_time']) / len(st['in_time']):.0f}%" if st["in_time"] else "-"
            rows.append(
                f"| {kind} | {k} | {period:.2f} | {name} | {lat * 1e3:.0f} | {lat / base:.2f}x "
                f"| {max(st['latency']) / base:.2f}x | {cpu:.2f} | {cpu / base_cpu:.2f}x | {delay} | {in_time} |"
            )
            print(rows[-1], flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=["tiny", "full"], default=None)
    parser.add_argument("--repeats", type=int, default=None, help="timed calls per setting (default 20 tiny, 3 full)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--memory-only", action="store_true", help="only the allocator-measured memory, no timing")
    parser.add_argument("--critical-path", action="store_true",
                        help="sync against async PFD in a modelled control loop (see the module docstring)")
    parser.add_argument("--ks", default="2-8", help="K values for --critical-path: '2-8' or '5' or '2,5,8'")
    parser.add_argument("--period", type=float, default=None,
                        help="seconds the robot executes a chunk (default: n_action_steps / --fps)")
    parser.add_argument("--fps", type=float, default=30.0, help="control rate for the default period (30: SO-100)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda (--critical-path only)")
    parser.add_argument("--inferences", type=int, default=4, help="inferences per modelled episode")
    parser.add_argument("--variants", default="async",
                        help="async settings to time, comma-separated: async (the defaults: max_pending=1, the "
                             "worker pauses while the caller computes), async-nice19 (no pausing, worker at nice 19), "
                             "async-free (no pausing, same priority), async-wait (max_pending=0)")
    parser.add_argument("--methods", action="store_true",
                        help="every monitor of make_monitor at K = --ks (default 5): time per inference against the "
                             "unmonitored policy's, and the memory it holds")
    parser.add_argument("--sharable", action="store_true",
                        help="the share of a monitored inference identical in all perturbed variants (upper bound "
                             "on reusing it; see sharable())")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    kinds = ["tiny", "full"] if args.only is None else [args.only]
    if args.critical_path:
        ks = _ks(args.ks)
        where = torch.cuda.get_device_name() if args.device.startswith("cuda") else "CPU"
        print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {where}")
        print("| model | K | period s | mode | latency ms | latency / unmonitored | worst / unmonitored "
              "| CPU s per inference | CPU / unmonitored | alarm delay s | scores ready in time |\n"
              "|---|---|---|---|---|---|---|---|---|---|---|", flush=True)
        with tempfile.TemporaryDirectory() as tmp:
            for kind in kinds:
                repeats = args.repeats or (5 if kind == "tiny" else 2)
                critical_path(kind, ks, repeats, args.inferences, args.period, args.fps, tmp,
                              [v.strip() for v in args.variants.split(",") if v.strip()], args.device)
        return
    if args.methods:
        k = _ks(args.ks)[-1] if args.ks != "2-8" else 5
        print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, CPU")
        print("| model | monitor | K | unmonitored ms | monitored ms | monitored / unmonitored | params MiB "
              "| held MiB (allocator) | held / params |\n|---|---|---|---|---|---|---|---|---|", flush=True)
        with tempfile.TemporaryDirectory() as tmp:
            for kind in kinds:
                methods(kind, k, args.repeats or (20 if kind == "tiny" else 3), tmp)
        return
    if args.sharable:
        print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, CPU")
        print("| model | K | monitored / unmonitored | text layers 0-1, perturbed pass | expert layers 0-1, first "
              "step, perturbed pass | sharable, of the monitored inference | text layers 0-1, variant 0's pass "
              "| expert layers 0-1, variant 0's pass |\n|---|---|---|---|---|---|---|---|", flush=True)
        with tempfile.TemporaryDirectory() as tmp:
            for kind in kinds:
                sharable(kind, _ks(args.ks), args.repeats or (10 if kind == "tiny" else 3), tmp)
        return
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


def _ks(text: str) -> list[int]:
    if "-" in text:
        lo, hi = text.split("-")
        return list(range(int(lo), int(hi) + 1))
    return [int(k) for k in text.split(",")]


if __name__ == "__main__":
    main()
