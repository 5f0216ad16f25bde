"""The asynchronous monitor: same actions, same scores, errors in the caller, a worker that stops, no cross-talk."""

import threading

import numpy as np
import pytest
import torch
from conftest import _observation, _policy_batch, assert_same_weights, hook_count, snapshot
from test_wrapper import BlinkEnv, run_episode

from pfd_gym import PFD, PFDMonitorVectorWrapper, PFDMonitorWrapper
from pfd_gym.monitors import ACE, AsyncMonitor, Ensemble, Sampling, WorkerError, weights_fingerprint
from pfd_gym.monitors.asynchronous import layer_modules
from pfd_gym.policies import make_policy_from_config, make_processors, tiny_smolvla_config, to_policy_batch


def _noise(policy, batch_size=2, seed=0):
    cfg = policy.config
    return torch.randn(batch_size, cfg.chunk_size, cfg.max_action_dim, generator=torch.Generator().manual_seed(seed))


def _inputs(policy, n=3):
    """n recorded (prepared batch, noise) pairs of a batch of 2."""
    pre, _ = make_processors(policy.config)
    return [
        (policy._prepare_batch(_policy_batch(pre, _observation(2, seed=10 + t))), _noise(policy, seed=t))
        for t in range(n)
    ]


def _untouched(policy):
    return hook_count(policy) == 0 and "embed_prefix" not in vars(policy.model) and "_get_action_chunk" not in vars(policy)


@pytest.mark.parametrize("make", [lambda p: PFD(p, sigma=0.5, seed=3), lambda p: Sampling(p, num_samples=4, seed=3)],
                         ids=["pfd", "sampling"])
def test_async_scores_and_chunks_equal_sync_and_unmonitored(smolvla, make):
    policy, _ = smolvla
    inputs = _inputs(policy)
    sync = make(policy)
    sync.reset(seed=7)
    expected = [sync.predict_prepared(dict(b), z) for b, z in inputs]
    unmonitored = [policy.predict_action_chunk(dict(b), noise=z) for b, z in inputs]
    with AsyncMonitor(make(policy)) as monitor:
        monitor.reset(seed=7)
        out = [monitor.predict_prepared(dict(b), z) for b, z in inputs]  # several in flight at once
        for (chunk, pending), (_, u), base in zip(out, expected, unmonitored):
            assert torch.equal(chunk, base)  # what the robot executes: bit for bit the unmonitored chunk
            assert torch.equal(pending.result(), u)  # the score: bit for bit the synchronous one
    assert not monitor.running and _untouched(policy)


def test_a_concurrent_unperturbed_pass_is_not_perturbed(smolvla):
    """While the worker is inside its perturbed pass (hooks and the prefix patch installed), the caller's pass
    of the same modules computes the unmonitored chunk, and the worker's score is still the synchronous one."""
    policy, _ = smolvla
    (b0, z0), (b1, z1) = _inputs(policy, 2)
    expected_chunk = policy.predict_action_chunk(dict(b1), noise=z1)
    sync = PFD(policy, sigma=0.5)
    sync.reset(seed=0)
    expected_u = [sync.predict_prepared(dict(b), z)[1] for b, z in ((b0, z0), (b1, z1))]
    main = threading.get_ident()
    inside, release = threading.Event(), threading.Event()

    def pause_in_worker(module, args, output):
        if threading.get_ident() != main and not release.is_set():
            inside.set()
            assert release.wait(60), "the test did not release the worker"

    target = policy.get_submodule(sync.target_names[-1])
    handle = target.register_forward_hook(pause_in_worker)
    try:
        with AsyncMonitor(PFD(policy, sigma=0.5), max_pending=1) as monitor:
            monitor.reset(seed=0)
            _, first = monitor.predict_prepared(dict(b0), z0)
            assert inside.wait(60)
            # the worker is paused mid-pass: its perturbation hooks and its prefix patch are on the modules
            assert hook_count(policy) > 1 and "embed_prefix" in vars(policy.model)
            assert torch.equal(policy.predict_action_chunk(dict(b1), noise=z1), expected_chunk)
            chunk, second = monitor.predict_prepared(dict(b1), z1)  # the next inference, while the worker waits
            assert torch.equal(chunk, expected_chunk)
            assert not first.done()
            release.set()
            assert torch.equal(first.result(), expected_u[0]) and torch.equal(second.result(), expected_u[1])
    finally:
        release.set()
        handle.remove()
    assert _untouched(policy)


def test_an_error_in_the_worker_surfaces_in_the_caller_and_leaves_the_policy_as_it_was(smolvla):
    policy, _ = smolvla
    (b0, z0), (b1, z1) = _inputs(policy, 2)
    before, fingerprint = snapshot(policy), weights_fingerprint(policy)
    main = threading.get_ident()

    def explode_in_worker(module, args, output):
        if threading.get_ident() != main:
            raise RuntimeError("boom inside the worker")

    handle = policy.model.action_out_proj.register_forward_hook(explode_in_worker)
    monitor = AsyncMonitor(PFD(policy, sigma=0.5))
    try:
        chunk, pending = monitor.predict_prepared(dict(b0), z0)  # the caller's pass is fine
        assert torch.equal(chunk, policy.predict_action_chunk(dict(b0), noise=z0))
        with pytest.raises(WorkerError, match="boom inside the worker") as err:
            pending.result()
        assert isinstance(err.value.__cause__, RuntimeError)
        with pytest.raises(WorkerError, match="boom"):  # and again at the next call, before it computes anything
            monitor.predict_prepared(dict(b1), z1)
    finally:
        handle.remove()
    assert_same_weights(policy, before)
    assert weights_fingerprint(policy) == fingerprint and _untouched(policy)
    # once raised, the monitor goes on
    chunk, pending = monitor.predict_prepared(dict(b1), z1)
    assert pending.result().shape == (2,)
    monitor.close()
    assert not monitor.running


def test_reset_waits_for_outstanding_scores_and_close_stops_the_worker(smolvla):
    policy, _ = smolvla
    (b0, z0), = _inputs(policy, 1)
    monitor = AsyncMonitor(PFD(policy, sigma=0.5))
    _, pending = monitor.predict_prepared(dict(b0), z0)
    thread = monitor._thread
    monitor.reset(seed=1)  # the factors are rewritten only after the score that reads them
    assert pending.done() and monitor.outstanding == 0
    monitor.close()
    assert not thread.is_alive() and not monitor.running
    with pytest.raises(RuntimeError, match="closed"):
        monitor.predict_prepared(dict(b0), z0)


def test_an_ensembles_worker_scores_as_the_sync_ensemble_and_pauses_in_the_members_layers(smolvla):
    """The worker's passes are the members': it must pause at their layers, not only the policy's, while the caller
    computes a chunk. Simulated: on the worker's first member layer the caller turns busy for 0.3 s."""
    policy, _ = smolvla
    torch.manual_seed(1)
    members = [make_policy_from_config(tiny_smolvla_config()) for _ in range(2)]
    with torch.inference_mode():  # as lerobot-eval makes its batches: the worker must not record a graph on them
        inputs = _inputs(policy, 2)
    expected = [Ensemble(policy, members).predict_prepared(dict(b), z) for b, z in inputs]
    first = layer_modules(members[0])[0]
    seen, released = [], threading.Event()
    with AsyncMonitor(Ensemble(policy, members)) as monitor:
        def busy_caller(module, args):
            if threading.current_thread() is not threading.main_thread() and not seen:
                monitor._caller_idle.clear()
                threading.Timer(0.3, lambda: (released.set(), monitor._caller_idle.set())).start()

        def after(module, args, output):
            if threading.current_thread() is not threading.main_thread():
                seen.append(released.is_set())

        handles = [first.register_forward_pre_hook(busy_caller), first.register_forward_hook(after)]
        try:
            for (b, z), (sync_chunk, u) in zip(inputs, expected):  # one at a time: only the timer ends the pause
                chunk, pending = monitor.predict_prepared(dict(b), z)
                assert torch.equal(chunk, sync_chunk) and torch.equal(pending.result(), u)
        finally:
            for h in handles:
                h.remove()
    assert seen and all(seen)  # every member layer ran after the caller was done
    assert all(hook_count(m) == 0 for m in members)


def test_monitors_that_cannot_act_before_scoring_are_refused(smolvla):
    policy, _ = smolvla
    with pytest.raises(ValueError, match="exact_base=True"):
        AsyncMonitor(PFD(policy, sigma=0.5, exact_base=False))
    (b0, z0), = _inputs(policy, 1)
    with AsyncMonitor(ACE(policy, num_samples=3)) as monitor, pytest.raises(ValueError, match="not fitted"):
        monitor.predict_prepared(dict(b0), z0)  # in the caller, not later in the worker


def test_async_wrapper_same_actions_and_scores_and_close_stops_the_worker(smolvla):
    policy, _ = smolvla
    pre, _ = make_processors(policy.config)
    runs = {}
    for asynchronous in (False, True):
        inner = BlinkEnv(length=23)
        env = PFDMonitorWrapper(inner, policy, PFD(policy, sigma=0.5), threshold=1.0, asynchronous=asynchronous)
        infos, _, truncated = run_episode(env, policy, pre)
        assert truncated and env.asynchronous is asynchronous
        runs[asynchronous] = (inner.received, infos)
        if asynchronous:
            thread = env._tap.runner._thread
            assert thread.is_alive()
        env.close()
    assert not thread.is_alive() and _untouched(policy) and not hasattr(policy, "_pfd_tap")
    (sync_actions, sync_infos), (async_actions, async_infos) = runs[False], runs[True]
    for a, b in zip(sync_actions, async_actions):
        np.testing.assert_array_equal(a, b)
    assert async_infos[-1]["pfd_episode"] == sync_infos[-1]["pfd_episode"]  # all 3 scores, equal, by the last step
    assert all(i["pfd_score_delay"] == 0 and i["pfd_pending"] == 0 for i in sync_infos)
    delays = [i["pfd_score_delay"] for i in async_infos[1:]]
    assert all(d >= 0 for d in delays) and async_infos[-1]["pfd_pending"] == 0


def test_async_vector_wrapper_equals_sync(smolvla):
    import gymnasium as gym

    policy, _ = smolvla
    pre, _ = make_processors(policy.config)
    traces = {}
    for asynchronous in (False, True):
        envs = gym.vector.SyncVectorEnv([lambda n=n: BlinkEnv(length=12 + n) for n in range(2)])
        envs = PFDMonitorVectorWrapper(envs, policy, PFD(policy, sigma=0.5), threshold=1.0, asynchronous=asynchronous)
        torch.manual_seed(0)
        policy.reset()
        obs, info = envs.reset(seed=0)
        ended = {}
        for _ in range(16):
            action = policy.select_action(to_policy_batch(obs, pre, "blink"))
            obs, _, term, trunc, info = envs.step(action.numpy())
            for i in np.flatnonzero(info.get("_pfd_episode", [])):
                ended.setdefault(i, info["pfd_episode"][i]["raw_score_trace"])
        traces[asynchronous] = ended
        envs.close()
    assert traces[True] == traces[False] and set(traces[True]) == {0, 1}
    assert _untouched(policy)
