"""`lerobot-rollout --monitor pfd --inference.type=rtc`: the monitor on lerobot's real-time chunking engine.

In-process: the executed chunk is RTC's own (bitwise), every perturbed variant runs the same guided
sampling (equal to a copy of the policy with W0 + dW_k called with the same guidance), the engine's thread
and the control thread share the tap safely, and a record calibrated under another engine is refused.
Subprocesses (slow): the real ``lerobot-rollout`` on the Meta-World robot, with and without ``--monitor``,
under one RTC schedule (see ``PINNED``).
"""

import copy
import math
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import torch
from conftest import _policy_batch, assert_same_weights, hook_count, raising_inside, snapshot, tiny_smolvla
from test_rollout_monitor import SCORE_COLUMNS, column, lerobot_columns, load, run_env
from test_rollout_robot import rollout_cmd

import pfd_gym.envs  # noqa: F401  (sets MUJOCO_GL before anything imports mujoco)
from pfd_gym.data import columns as C
from pfd_gym.scoring import sliding_window


# ---------------------------------------------------------------- in-process
@pytest.fixture(scope="module")
def rtc_policy():
    """The tiny SmolVLA with lerobot's RTC processor on (as build_rollout_context sets it), one observation."""
    from lerobot.policies.rtc.configuration_rtc import RTCConfig

    policy, batch = tiny_smolvla(1)
    policy.config.rtc_config = RTCConfig()
    policy.init_rtc_processor()
    policy.eval()
    return policy, batch


def guidance_for(policy, delay=2, seed=1):
    g = torch.Generator().manual_seed(seed)
    prev = torch.randn(policy.config.rtc_config.execution_horizon, policy.config.action_feature.shape[0], generator=g)
    return {"inference_delay": delay, "prev_chunk_left_over": prev}


def explicit_variants(policy, pfd, batch, noise, guidance):
    """Variant k from a copy of the policy whose target weights are W0 + dW_k, called as RTC calls the policy."""
    from pfd_gym.perturb import episode_generator

    generator = episode_generator(pfd.seed, pfd.episode)
    deltas = {}
    for name in pfd.target_names:
        d_out, d_in = policy.get_submodule(name).weight.shape
        r = min(pfd.rank, d_out, d_in)
        A = torch.randn(pfd.num_variants - 1, d_out, r, generator=generator)
        B = torch.randn(pfd.num_variants - 1, d_in, r, generator=generator)
        deltas[name] = [pfd.sigma / math.sqrt(d_in) * A[k] @ B[k].T for k in range(pfd.num_variants - 1)]
    chunks = [policy.predict_action_chunk(dict(batch), noise=noise, **guidance)]
    for k in range(pfd.num_variants - 1):
        variant = copy.deepcopy(policy)
        with torch.no_grad():
            for name, d in deltas.items():
                variant.get_submodule(name).weight += d[k]
        chunks.append(variant.predict_action_chunk(dict(batch), noise=noise, **guidance))
    return torch.stack(chunks)


def monitored_rtc_call(policy, monitor, batch, guidance, seed, asynchronous):
    """(the chunk, u) of one RTC call through an attached RTCTap, released afterwards."""
    from lerobot_env_pfd_gym.rtc import RTCTap

    from pfd_gym.monitors import AsyncMonitor

    tap = RTCTap(policy, monitor, AsyncMonitor(monitor) if asynchronous else None)
    tap.attach()
    try:
        torch.manual_seed(seed)
        chunk = policy.predict_action_chunk(dict(batch), **guidance)
        (u, _), = tap.take_stamped(wait=True)
    finally:
        tap.release()
    return chunk, u


def make_pfd(policy, episode=3):
    from pfd_gym.monitors import PFD

    pfd = PFD(policy, sigma=0.1, seed=0)
    pfd.reset(seed=episode)
    return pfd


def test_the_executed_chunk_is_rtcs_own_bitwise_and_the_variants_run_the_same_guided_sampling(rtc_policy):
    from lerobot_env_pfd_gym.rtc import RTCTap, guided

    policy, batch = rtc_policy
    guidance = guidance_for(policy)
    before = snapshot(policy)
    # unmonitored, as RTC's thread calls it (the policy draws the noise from the global generator)
    torch.manual_seed(7)
    plain = policy.predict_action_chunk(dict(batch), **guidance)
    pfd = make_pfd(policy)
    tap = RTCTap(policy, pfd)
    tap.attach()
    try:
        torch.manual_seed(7)
        monitored = policy.predict_action_chunk(dict(batch), **guidance)
        (u, _), = tap.take_stamped(wait=True)
    finally:
        tap.release()
    assert torch.equal(monitored, plain)  # variant 0: RTC's chunk, bit for bit
    assert tap.calls == [(2, guidance["prev_chunk_left_over"].shape[0])]
    # the K variants the monitor scored, on the noise it drew: each is the guided sampling of W0 + dW_k
    torch.manual_seed(7)
    noise = policy.model.sample_noise((1, policy.config.chunk_size, policy.config.max_action_dim), "cpu")
    with guided(policy, guidance):
        chunks = pfd.variant_chunks(dict(batch), noise)
    expected = explicit_variants(policy, pfd, batch, noise, guidance)
    torch.testing.assert_close(chunks[:, 0], expected[:, 0], rtol=1e-5, atol=1e-5)
    assert torch.equal(chunks[0, 0], plain[0])
    # the guidance reached every variant: without it the same noise gives other chunks
    unguided_variants = pfd.variant_chunks(dict(batch), noise)
    assert all((unguided_variants[k] - chunks[k]).abs().max() > 1e-3 for k in range(pfd.num_variants))
    torch.testing.assert_close(u, pfd.variance_score(chunks).numpy(), rtol=1e-6, atol=0)
    assert u[0] > 0
    assert_same_weights(policy, before)
    assert hook_count(policy) == 0 and "_get_action_chunk" not in vars(policy)
    assert "sample_actions" not in vars(policy.model) and "embed_prefix" not in vars(policy.model)


def test_an_ensembles_members_run_rtcs_guided_sampling_too_and_get_their_own_config_back(rtc_policy):
    from lerobot.policies.rtc.configuration_rtc import RTCConfig

    from pfd_gym.monitors import Ensemble
    from pfd_gym.policies import make_policy_from_config, tiny_smolvla_config

    policy, batch = rtc_policy
    guidance = guidance_for(policy, delay=1, seed=3)
    torch.manual_seed(2)
    members = [make_policy_from_config(tiny_smolvla_config()).eval() for _ in range(2)]
    before = [snapshot(m) for m in members]
    torch.manual_seed(7)
    plain = policy.predict_action_chunk(dict(batch), **guidance)
    torch.manual_seed(7)
    noise = policy.model.sample_noise((1, policy.config.chunk_size, policy.config.max_action_dim), "cpu")
    chunks = [plain]
    for m in members:  # each member as RTC would call it, were it the deployed policy
        guided_copy = copy.deepcopy(m)
        guided_copy.config.rtc_config = RTCConfig()
        guided_copy.init_rtc_processor()
        chunks.append(guided_copy.predict_action_chunk(dict(batch), noise=noise, **guidance))
    ensemble = Ensemble(policy, members)
    expected = ensemble.variance_score(torch.stack(chunks)).numpy()
    for asynchronous in (False, True):
        monitored, u = monitored_rtc_call(policy, ensemble, batch, guidance, 7, asynchronous)
        assert torch.equal(monitored, plain)
        torch.testing.assert_close(u, expected, rtol=1e-5, atol=0)
        assert all(m.config.rtc_config is None and m.rtc_processor is None and m.model.rtc_processor is None
                   for m in members)
    unguided = ensemble.variance_score(torch.stack(
        [plain, *(m.predict_action_chunk(dict(batch), noise=noise) for m in members)])).numpy()
    assert abs(float(unguided[0]) - float(expected[0])) > 1e-3 * float(expected[0])  # the guidance mattered
    for m, b in zip(members, before):
        assert_same_weights(m, b)


@pytest.mark.parametrize("kind", ["pi0", "pi05"])
def test_pi_under_rtc_executes_rtcs_chunk_and_every_variant_is_guided(kind):
    """pi0 / pi0.5 (shrunken lerobot classes): the same guarantees through their predict_action_chunk."""
    from lerobot.policies.rtc.configuration_rtc import RTCConfig
    from lerobot_env_pfd_gym.rtc import RTCTap, guided

    from pfd_gym.policies.tiny_pi import make_tiny_pi_policy, make_tiny_pi_processors, tiny_pi_config

    config = tiny_pi_config(kind)
    torch.manual_seed(0)
    policy = make_tiny_pi_policy(config).eval()
    pre, _ = make_tiny_pi_processors(config)
    policy.config.rtc_config = RTCConfig(execution_horizon=min(10, config.chunk_size))
    policy.init_rtc_processor()
    g = torch.Generator().manual_seed(1)
    obs = {"observation.image": torch.rand(1, 3, 32, 32, generator=g),
           "observation.state": torch.rand(1, 4, generator=g) * 2 - 1, "task": ["open the drawer"]}
    batch = _policy_batch(pre, obs)
    prev = torch.randn(policy.config.rtc_config.execution_horizon, policy.config.action_feature.shape[0], generator=g)
    guidance = {"inference_delay": 1, "prev_chunk_left_over": prev}
    torch.manual_seed(3)
    plain = policy.predict_action_chunk(dict(batch), **guidance)
    pfd = make_pfd(policy)
    tap = RTCTap(policy, pfd)
    tap.attach()
    try:
        torch.manual_seed(3)
        monitored = policy.predict_action_chunk(dict(batch), **guidance)
        assert len(tap.take_stamped(wait=True)) == 1
    finally:
        tap.release()
    assert torch.equal(monitored, plain) and "predict_action_chunk" not in vars(policy)
    noise = torch.randn(1, config.chunk_size, config.max_action_dim, generator=g)
    with guided(policy, guidance):
        chunks = pfd.variant_chunks(dict(batch), noise)
    expected = explicit_variants(policy, pfd, batch, noise, guidance)
    torch.testing.assert_close(chunks[:, 0], expected[:, 0], rtol=1e-4, atol=1e-5)
    assert (pfd.variant_chunks(dict(batch), noise) - chunks).abs().max() > 1e-3  # the guidance reached them


def test_guidance_is_repeated_per_variant_row_and_passed_verbatim_to_the_engines_batch():
    from lerobot_env_pfd_gym.rtc import for_rows

    prev = torch.arange(6.0).reshape(3, 2)
    assert for_rows(prev, 1) is prev and for_rows(None, 4) is None and for_rows(2, 4) == 2
    assert torch.equal(for_rows(prev, 4), prev.unsqueeze(0).repeat(4, 1, 1))
    batched = torch.stack([prev, -prev])  # B = 2: copies are variant-major, as the monitors repeat the noise
    assert for_rows(batched, 2) is batched
    assert torch.equal(for_rows(batched, 6), torch.cat([batched] * 3))
    with pytest.raises(ValueError, match="cannot carry copies"):
        for_rows(batched, 3)


def test_async_mode_under_rtc_gives_the_same_chunk_and_score(rtc_policy):
    policy, batch = rtc_policy
    guidance = guidance_for(policy, delay=1, seed=5)
    results = []
    for asynchronous in (False, True):
        pfd = make_pfd(policy, episode=4)
        results.append(monitored_rtc_call(policy, pfd, batch, guidance, 11, asynchronous))
        assert "predict_split" not in vars(pfd)
    (c0, u0), (c1, u1) = results
    assert torch.equal(c0, c1) and np.array_equal(u0, u1) and u0[0] > 0


def test_an_exception_in_the_engines_thread_leaves_the_policy_as_it_was(rtc_policy):
    from lerobot_env_pfd_gym.rtc import RTCTap

    policy, batch = rtc_policy
    before = snapshot(policy)
    tap = RTCTap(policy, make_pfd(policy))
    tap.attach()
    errors = []

    def engine_thread():  # as RTC's _rtc_loop calls the policy
        try:
            with raising_inside(policy):
                policy.predict_action_chunk(dict(batch), **guidance_for(policy))
        except BaseException as err:  # noqa: BLE001
            errors.append(err)

    t = threading.Thread(target=engine_thread)
    t.start()
    t.join()
    assert not errors  # raising_inside saw the policy's RuntimeError
    assert "sample_actions" not in vars(policy.model) and "embed_prefix" not in vars(policy.model)
    assert tap.take_stamped(wait=True) == []
    tap.release()
    assert_same_weights(policy, before)
    assert hook_count(policy) == 0 and "_get_action_chunk" not in vars(policy) and not hasattr(policy, "_pfd_tap")


def test_a_reset_waits_for_the_inference_in_flight_whose_score_is_not_counted_in_the_next_episode(rtc_policy):
    from lerobot_env_pfd_gym.rtc import RTCTap

    policy, batch = rtc_policy
    tap = RTCTap(policy, make_pfd(policy, episode=0))
    tap.attach()
    inside, go_on = threading.Event(), threading.Event()
    hook = policy.model.action_out_proj.register_forward_hook(lambda *a: (inside.set(), go_on.wait(30)) and None)
    try:
        t = threading.Thread(target=lambda: policy.predict_action_chunk(dict(batch), **guidance_for(policy)))
        t.start()
        assert inside.wait(60)
        reset = threading.Thread(target=lambda: tap.reset_monitor(seed=1))
        reset.start()
        time.sleep(0.2)
        assert reset.is_alive()  # the factors are not redrawn under the pass that reads them
        go_on.set()
        t.join(60)
        reset.join(60)
    finally:
        hook.remove()
        go_on.set()
    assert tap.monitor.episode == 1 and tap.take_stamped(wait=True) == [] and tap.stale == 1
    policy.predict_action_chunk(dict(batch), **guidance_for(policy))
    assert len(tap.take_stamped(wait=True)) == 1  # this episode's own inference counts
    tap.release()


def test_a_policy_whose_guidance_cannot_reach_the_variants_is_refused():
    from lerobot_env_pfd_gym.rtc import check_rtc_policy

    class Model(torch.nn.Module):
        def sample_actions(self, batch):
            return batch

    class Other(torch.nn.Module):
        name = "groot"

        def __init__(self):
            super().__init__()
            self.model = Model()

    with pytest.raises(ValueError, match="supports the policy types smolvla, pi0, pi05.*use --inference.type=sync"):
        check_rtc_policy(Other())


def test_a_threshold_calibrated_under_another_engine_is_refused_and_one_under_rtc_holds(rtc_policy, tmp_path):
    from lerobot.rollout.inference import RTCInferenceConfig
    from lerobot_env_pfd_gym.options import MonitorConfig
    from lerobot_env_pfd_gym.rollout_hooks import RolloutMonitor
    from lerobot_env_pfd_gym.rtc import rtc_settings
    from lerobot_env_pfd_gym.session import MonitorSession

    from pfd_gym.calibration import CalibrationRecord
    from pfd_gym.monitors import describe_policy

    policy, _ = rtc_policy
    rtc = rtc_settings(RTCInferenceConfig())
    assert rtc == {"type": "rtc", "execution_horizon": 10, "prefix_attention_schedule": "LINEAR",
                   "max_guidance_weight": 10.0}
    # --monitor.calibrate under lerobot-rollout: the record says its engine
    monitor = RolloutMonitor(MonitorConfig(calibrate=str(tmp_path / "rtc.json"), alpha=0.5))
    monitor.session.inference = rtc
    monitor._monitor = monitor.session.monitors(policy)["pfd"]
    monitor.episodes = [{"end_reason": "success", "max_score": 0.2}, {"end_reason": "timeout", "max_score": 0.9},
                        {"end_reason": "success", "max_score": 0.1}]
    monitor.write_calibration()
    record = CalibrationRecord.load(tmp_path / "rtc.json")
    assert record.monitor["inference"] == rtc and record.num_rollouts == 2 and record.threshold == 0.2
    assert record.policy == describe_policy(policy)
    sync_record = CalibrationRecord(threshold=0.2, alpha=0.5, num_rollouts=2,
                                    monitor={k: v for k, v in record.monitor.items() if k != "inference"})
    sync_record.save(tmp_path / "sync.json")

    def session(path, inference):
        s = MonitorSession(MonitorConfig(calibration=str(path)))
        s.inference = inference
        s.monitors(policy)
        return s.threshold

    assert session(tmp_path / "rtc.json", rtc) == 0.2 and session(tmp_path / "sync.json", None) == 0.2
    with pytest.raises(ValueError, match="calibrated on chunks computed without real-time chunking.*--monitor.calibrate"):
        session(tmp_path / "sync.json", rtc)
    with pytest.raises(ValueError, match="calibrated under real-time chunking.*--inference.type=rtc"):
        session(tmp_path / "rtc.json", None)
    with pytest.raises(ValueError, match="execution_horizon"):  # another RTC setting: CalibrationRecord.check says which
        session(tmp_path / "rtc.json", {**rtc, "execution_horizon": 5})
    # too few successes: the conformal rule's error, naming the minimum
    monitor.episodes = [{"end_reason": "timeout", "max_score": 0.9}]
    with pytest.raises(ValueError, match="successful calibration rollouts"):
        monitor.write_calibration()


# ---------------------------------------------------------------- the real lerobot-rollout
FPS = 30
THRESHOLD = 4  # RTC computes the next chunk when 4 actions are left: one inference per 5 executed actions
STEPS = 24
RTC = ("--strategy.type=episodic", f"--robot.episode_length={STEPS}", "--dataset.num_episodes=1",
       "--dataset.episode_time_s=600", "--dataset.reset_time_s=0", "--inference.type=rtc",
       f"--inference.queue_threshold={THRESHOLD}")

#: lerobot-rollout's own main() under a fixed torch seed and one RTC schedule.  RTC's schedule depends on
#: the wall clock: the delay d is ceil(max latency * fps), the chunk is computed on whichever observation is
#: the latest when the thread wakes, and merged after however many actions the loop popped meanwhile; so
#: two unmonitored runs differ, and so would a monitored one (its inference takes longer).  Here RTC's own
#: clock (``lerobot.rollout.inference.rtc.time``) advances half a control tick per inference (d = 1), and
#: the control loop waits, after the pop that leaves the queue at the threshold (or when no chunk exists
#: yet), until RTC has merged its next chunk: every chunk is computed on the observation of the tick that
#: asked for it, whatever the CPU's speed.  Everything else is lerobot's engine and strategy, unchanged.
#: With --monitor the inputs of every monitored inference are saved for the replay.
PINNED = """import sys, threading, torch
torch.manual_seed(0)
sys.argv[0] = "lerobot-rollout"
import time as real_time
import lerobot.rollout.inference.rtc as rtc
from lerobot.policies.rtc.action_queue import ActionQueue

arg = lambda name: next(a.split("=", 1)[1] for a in sys.argv if a.startswith(name + "="))
fps, threshold = float(arg("--fps")), int(arg("--inference.queue_threshold"))

class Clock:
    sleep = staticmethod(real_time.sleep)
    def __init__(self):
        self.t = 0.0
    def perf_counter(self):
        self.t += 0.5 / fps
        return self.t

rtc.time = Clock()
merged, count = threading.Condition(), [0]
original_merge, original_get = ActionQueue.merge, ActionQueue.get

def merge(self, *args, **kwargs):
    original_merge(self, *args, **kwargs)
    with merged:
        count[0] += 1
        merged.notify_all()

def wait_for_merge(before):
    with merged:
        if not merged.wait_for(lambda: count[0] > before, timeout=300):
            raise RuntimeError("RTC merged no chunk within 300 s")

def get(self):
    before = count[0]
    if self.queue is None:
        wait_for_merge(before)
        before = count[0]
    action = original_get(self)
    if action is not None and self.qsize() <= threshold:
        wait_for_merge(before)
    return action

ActionQueue.merge, ActionQueue.get = merge, get
records = []
dump = next((a for a in sys.argv if a.startswith("--dump=")), None)
if dump:
    sys.argv.remove(dump)
    from lerobot_env_pfd_gym import rtc as plugin_rtc
    original_attach = plugin_rtc.RTCTap.attach

    def attach(self):
        original_attach(self)
        inner = vars(self.policy)[self.method]
        def recording(batch, noise=None, **kwargs):
            records.append({"batch": {k: v.clone() if torch.is_tensor(v) else v for k, v in batch.items()},
                            "rng": torch.get_rng_state(), "guidance": dict(kwargs)})
            return inner(batch, noise, **kwargs)
        setattr(self.policy, self.method, recording)

    plugin_rtc.RTCTap.attach = attach
from lerobot.scripts.lerobot_rollout import main
try:
    main()
finally:
    if dump:
        torch.save(records, dump.split("=", 1)[1])
"""


def run_pinned(checkpoint, run, *extra, expect=0, dump=False):
    run.mkdir(parents=True, exist_ok=True)
    cmd = rollout_cmd(checkpoint, run, *RTC, *extra)
    cmd[:1] = [sys.executable, "-c", PINNED]
    if dump:
        cmd.append(f"--dump={run / 'inputs.pt'}")
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=run_env(run), timeout=1800)
    assert proc.returncode == expect, proc.stderr[-4000:]
    return proc, time.perf_counter() - t0


@pytest.fixture(scope="module")
def rtc_runs(checkpoint, tmp_path_factory):
    """The same RTC episode (torch seed 0, one schedule) without --monitor and with it."""
    root = tmp_path_factory.mktemp("rtc")
    for name, extra in (("plain", ()), ("monitored", ("--monitor", "pfd"))):
        _, seconds = run_pinned(checkpoint, root / name, *extra, dump=bool(extra))
        print(f"lerobot-rollout --inference.type=rtc {' '.join(extra)}: 1 x {STEPS} steps, {seconds:.1f} s")
    return root


def replay(checkpoint, inputs, episode=0):
    """The monitor's scores, recomputed on the saved inputs of each inference, as the plugin builds the monitor."""
    from lerobot.policies.rtc.configuration_rtc import RTCConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    from lerobot_env_pfd_gym.options import MonitorConfig
    from lerobot_env_pfd_gym.rtc import guided
    from lerobot_env_pfd_gym.session import MonitorSession

    policy = SmolVLAPolicy.from_pretrained(str(checkpoint))
    policy.config.rtc_config = RTCConfig()
    policy.init_rtc_processor()
    policy.eval()
    pfd = MonitorSession(MonitorConfig()).build("pfd", policy)
    pfd.reset(seed=episode)
    raw = []
    for x in inputs:
        torch.set_rng_state(x["rng"])
        with guided(policy, x["guidance"]):
            chunk, u = pfd.predict_prepared(dict(x["batch"]), None)
        torch.set_rng_state(x["rng"])
        assert torch.equal(chunk, type(policy)._get_action_chunk(policy, dict(x["batch"]), None, **x["guidance"]))
        raw.append(float(u[0]))
    return raw


@pytest.mark.slow
def test_rtc_monitored_run_executes_the_unmonitored_rtc_actions_and_its_columns_are_the_monitors_scores(
        checkpoint, rtc_runs):
    plain, plain_log, plain_record = load(rtc_runs / "plain")
    ds, log, record = load(rtc_runs / "monitored")
    assert plain_record is None and not any(k.startswith("pfd.") for k in plain.features)
    assert {k: v for k, v in ds.features.items() if k not in SCORE_COLUMNS} == plain.features
    assert ds.num_frames == plain.num_frames == STEPS
    a, b = lerobot_columns(plain), lerobot_columns(ds)
    for key in a:  # actions, states, images: RTC's executed chunks are the same, bit for bit
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert [s["action"] for s in log if s["event"] == "step"] == [s["action"] for s in plain_log if s["event"] == "step"]
    # the monitored inferences were RTC's guided ones: the first without a leftover, then 10 leftover rows, d = 1
    inputs = torch.load(rtc_runs / "monitored" / "inputs.pt", weights_only=False)
    guidance = [(x["guidance"]["inference_delay"], x["guidance"]["prev_chunk_left_over"]) for x in inputs]
    assert guidance[0] == (0, None) and all(d == 1 and p.shape == (10, 4) for d, p in guidance[1:])
    assert record["inference"] == {"type": "rtc", "execution_horizon": 10, "prefix_attention_schedule": "LINEAR",
                                   "max_guidance_weight": 10.0}
    (episode,) = record["episodes"]
    assert record["stale_inferences"] == 0 and len(episode["raw_score_trace"]) == len(inputs)
    # the columns: each frame holds the latest inference's score, and those are the monitor's own
    inference = np.array(column(ds, C.inference_column()))
    raw = np.array(episode["raw_score_trace"])
    assert inference.min() >= 1 and inference.max() == len(raw) and (np.diff(inference) >= 0).all()
    np.testing.assert_allclose(column(ds, C.raw_score_column()), raw[inference - 1], rtol=1e-6)
    np.testing.assert_allclose(column(ds, C.score_column()), sliding_window(raw, 5)[inference - 1], rtol=1e-6)
    np.testing.assert_allclose(replay(checkpoint, inputs), raw, rtol=1e-5)
    print(f"rtc: {len(raw)} inferences over {STEPS} frames, raw scores {np.round(raw, 8).tolist()}")


@pytest.mark.slow
def test_rtc_alarm_at_a_forced_threshold_ends_the_episode_at_the_alarms_frame(checkpoint, rtc_runs, tmp_path):
    _, _, ref = load(rtc_runs / "monitored")
    trace = ref["episodes"][0]["score_trace"]
    threshold = (trace[0] + trace[1]) / 2  # U_2 ~ 2 U_1 (window 5): crossed first at the second inference
    assert trace[0] < threshold < trace[1]
    run_pinned(checkpoint, tmp_path, "--monitor", "pfd", f"--monitor.threshold={threshold!r}",
               "--monitor.terminate_on_alarm=true")
    ds, log, record = load(tmp_path)
    alarms = column(ds, C.alarm_column())
    n = ds.num_frames
    assert n < STEPS and alarms == [False] * (n - 1) + [True]
    assert column(ds, C.inference_column())[-1] == 2 and column(ds, C.END_REASON) == ["alarm"] * n
    (episode,) = record["episodes"]
    assert (episode["alarm_frame"], episode["first_alarm"], episode["end_reason"]) == (n - 1, 2, "alarm")
    steps = [x for x in log if x["event"] == "step"]
    assert len(steps) == n  # the robot made exactly the recorded steps
    plain, _, _ = load(rtc_runs / "plain")  # and they were the unmonitored run's first n
    np.testing.assert_array_equal(lerobot_columns(ds)["action"], lerobot_columns(plain)["action"][:n])


@pytest.mark.slow
def test_rtc_refuses_a_threshold_calibrated_without_rtc(checkpoint, rtc_runs, tmp_path):
    from pfd_gym.calibration import CalibrationRecord

    _, _, ref = load(rtc_runs / "monitored")
    settings = {k: v for k, v in ref["settings"]["pfd"].items() if k != "inference"}  # as lerobot-eval records it
    CalibrationRecord(threshold=0.1, alpha=0.05, num_rollouts=19, monitor=settings).save(tmp_path / "sync.json")
    proc, _ = run_pinned(checkpoint, tmp_path, "--monitor", "pfd", f"--monitor.calibration={tmp_path / 'sync.json'}",
                         expect=1)
    assert "calibrated on chunks computed without real-time chunking" in proc.stderr
    assert "--monitor.calibrate=<file>" in proc.stderr


@pytest.mark.slow
def test_rtc_dagger_alarm_hands_over_to_the_expert_and_marks_the_interventions(checkpoint, rtc_runs, tmp_path):
    import os
    import pty

    from test_rollout_monitor import _Lines, stop_after_corrections

    _, _, ref = load(rtc_runs / "monitored")
    trace = ref["episodes"][0]["score_trace"]
    threshold = (trace[0] + trace[1]) / 2
    cmd = rollout_cmd(checkpoint, tmp_path, "--strategy.type=dagger", "--strategy.record_autonomous=true",
                      "--strategy.smooth_handover=false", "--teleop.type=metaworld_expert",
                      "--robot.episode_length=200", "--dataset.num_episodes=1", "--inference.type=rtc",
                      f"--inference.queue_threshold={THRESHOLD}", "--monitor", "pfd",
                      f"--monitor.threshold={threshold!r}", "--monitor.terminate_on_alarm=true")
    cmd[:1] = [sys.executable, "-c", PINNED]
    env = run_env(tmp_path)
    env.pop("DISPLAY", None), env.pop("WAYLAND_DISPLAY", None)
    master, slave = pty.openpty()  # lerobot reads DAgger's keys (Esc: stop) from its terminal without a display
    proc = subprocess.Popen(cmd, stdin=slave, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    os.close(slave)
    stop_after_corrections(proc, _Lines(proc.stdout), master, tmp_path / "robot.jsonl", 6)
    ds, log, record = load(tmp_path)
    flags = [bool(ds[i]["intervention"]) for i in range(ds.num_frames)]
    # the policy's frames 0..4 (the alarm at frame 4: the second inference's score), then the expert drives
    assert flags[:5] == [False] * 5 and all(flags[5:]) and sum(flags) >= 6
    alarms = column(ds, C.alarm_column())
    assert alarms[4] and not any(alarms[:4]) and set(column(ds, C.END_REASON)) == {"hand-over"}
    (episode,) = record["episodes"]
    assert episode["handover_frame"] == 4 and episode["first_alarm"] == 2 and episode["frame_intervention"] == flags
    plain, _, _ = load(rtc_runs / "plain")  # the policy's frames are the unmonitored RTC run's
    np.testing.assert_array_equal(lerobot_columns(ds)["action"][:5], lerobot_columns(plain)["action"][:5])
    expert = pfd_gym.envs.make_expert("drawer-open-v3")
    steps = [x for x in log if x["event"] == "step"]
    for i in range(5, ds.num_frames):  # one paused tick (not recorded) between the policy's steps and the expert's
        want = np.clip(expert.get_action(np.array(steps[i + 1]["state"])), -1, 1)
        np.testing.assert_allclose(ds[i]["action"].numpy(), want, atol=1e-6)
