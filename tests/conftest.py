import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # nothing may come from a hub
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

from contextlib import contextmanager

import pytest
import torch

from pfd_gym.policies import make_policy_from_config, make_processors, tiny_act_config, tiny_smolvla_config


def _observation(batch: int, seed: int = 0, task: bool = True) -> dict:
    g = torch.Generator().manual_seed(seed)
    obs = {
        "observation.image": torch.rand(batch, 3, 64, 64, generator=g),
        "observation.state": torch.rand(batch, 4, generator=g),
    }
    if task:
        obs["task"] = ["open the drawer", "push the puck to the goal"][:batch] * (batch // 2 + 1)
        obs["task"] = obs["task"][:batch]
    return obs


def _policy_batch(pre, obs) -> dict:
    return {k: v for k, v in pre(obs).items() if k.startswith("observation") or k == "task"}


def tiny_smolvla_and_preprocessor() -> tuple:
    """A tiny random-weight SmolVLA (real lerobot class, seed 0) and its preprocessor."""
    torch.manual_seed(0)
    config = tiny_smolvla_config()
    policy = make_policy_from_config(config)
    pre, _ = make_processors(config)
    return policy, pre


def tiny_smolvla(batch: int) -> tuple:
    """A tiny random-weight SmolVLA (real lerobot class, seed 0) and a pre-processed batch of ``batch``."""
    policy, pre = tiny_smolvla_and_preprocessor()
    return policy, _policy_batch(pre, _observation(batch))


@pytest.fixture(scope="session")
def smolvla():
    """A tiny random-weight SmolVLA (real lerobot class) and a pre-processed batch of 2."""
    return tiny_smolvla(2)


@pytest.fixture(scope="session")
def act():
    """A tiny random-weight ACT (deterministic) and a pre-processed batch of 2."""
    torch.manual_seed(0)
    config = tiny_act_config()
    policy = make_policy_from_config(config)
    pre, _ = make_processors(config)
    return policy, _policy_batch(pre, _observation(2, task=False))


def snapshot(module: torch.nn.Module) -> dict:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def assert_same_weights(module: torch.nn.Module, before: dict) -> None:
    after = module.state_dict()
    assert after.keys() == before.keys()
    for key, value in after.items():
        assert torch.equal(value, before[key]), f"parameter {key} changed"


def hook_count(module: torch.nn.Module) -> int:
    return sum(
        len(m._forward_hooks) + len(m._forward_pre_hooks) for m in module.modules()
    )


def explicitly_perturbed_chunks(policy, pfd, batch, noise):
    """Variant k's chunk from a copy of the policy whose target weights are W0 + dW_k, formed explicitly.

    The factors are drawn here by the documented protocol (one CPU generator per (seed, episode); per
    target in module order: A_raw (K-1, d_out, r), then B_raw (K-1, d_in, r), entries N(0, 1)) and
    dW_k = sigma / sqrt(d_in) * A_raw[k-1] @ B_raw[k-1].T, independently of the monitor's factor tensors.
    """
    import copy
    import math

    from pfd_gym.perturb import episode_generator

    generator = episode_generator(pfd.seed, pfd.episode)
    deltas = {}
    for name in pfd.target_names:
        d_out, d_in = policy.get_submodule(name).weight.shape
        r = min(pfd.rank, d_out, d_in)
        A = torch.randn(pfd.num_variants - 1, d_out, r, generator=generator)
        B = torch.randn(pfd.num_variants - 1, d_in, r, generator=generator)
        deltas[name] = [pfd.sigma / math.sqrt(d_in) * A[k] @ B[k].T for k in range(pfd.num_variants - 1)]
    chunks = [policy.predict_action_chunk(dict(batch), **({"noise": noise} if noise is not None else {}))]
    for k in range(pfd.num_variants - 1):
        variant = copy.deepcopy(policy)
        with torch.no_grad():
            for name, d in deltas.items():
                variant.get_submodule(name).weight += d[k]
        chunks.append(variant.predict_action_chunk(dict(batch), **({"noise": noise} if noise is not None else {})))
    return torch.stack(chunks)


@contextmanager
def raising_inside(policy):
    """The policy's action output projection raises while the block runs: an exception mid-forward."""

    def explode(*args, **kwargs):
        raise RuntimeError("boom inside the policy")

    handle = policy.model.action_out_proj.register_forward_hook(explode)
    try:
        with pytest.raises(RuntimeError, match="boom"):
            yield
    finally:
        handle.remove()


# ---- docs/method.md items 6-9 written out with loops: what tests compare the project's functions with
def window_by_hand(u, window: int = 5) -> list[float]:
    """U_t = (1/T_w) * sum of the last T_w raw scores, zero-padded at the start."""
    u = [float(x) for x in u]
    return [sum(u[max(0, t - window + 1) : t + 1]) / window for t in range(len(u))]


def auroc_by_hand(scores, failed) -> float:
    """P(a failure's score > a success's), ties one half (NaN without both classes)."""
    pos = [s for s, f in zip(scores, failed) if f]
    neg = [s for s, f in zip(scores, failed) if not f]
    if not pos or not neg:
        return float("nan")
    return sum((p > n) + 0.5 * (p == n) for p in pos for n in neg) / (len(pos) * len(neg))


def alarm_metrics_by_hand(score_traces, failed, threshold: float) -> dict:
    """TPR, TNR, balanced accuracy of U_max > threshold and the mean detection time of flagged failures."""
    u_max = [max(t) for t in score_traces]
    pos = [m for m, f in zip(u_max, failed) if f]
    neg = [m for m, f in zip(u_max, failed) if not f]
    tpr = sum(m > threshold for m in pos) / len(pos) if pos else float("nan")
    tnr = sum(m <= threshold for m in neg) / len(neg) if neg else float("nan")
    times = []
    for trace, f in zip(score_traces, failed):
        hits = [i for i, x in enumerate(trace) if x > threshold]
        if f and hits:
            times.append(100 * (hits[0] + 1) / len(trace))
    return {"tpr": tpr, "tnr": tnr, "balanced_accuracy": (tpr + tnr) / 2,
            "detection_time": sum(times) / len(times) if times else float("nan")}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A tiny random-weight SmolVLA saved as lerobot saves a trained one (64 px image, 4 state, 4 action),
    for the tests that run lerobot's console scripts on a ``--policy.path``."""
    from benchmarks.bench_kill_recovery import tiny_checkpoint

    return tiny_checkpoint(tmp_path_factory.mktemp("policy"))
