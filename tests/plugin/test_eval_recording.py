"""lerobot-eval --eval.recording=true with --monitor: the score columns and end reasons in lerobot-eval's recordings.

The fast tests drive the plugin's pieces in-process on a real LeRobotDataset; the slow ones run the real
``lerobot-eval`` console script in subprocesses on Meta-World with a tiny random SmolVLA (chunks of 10 actions,
episodes of 25 steps: inferences at frames 0, 10 and 20).
"""

import json
import os
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest
from test_plugin import lerobot_eval

from pfd_gym.data import columns as C

# ---------------------------------------------------------------- fast: the pieces, in-process


def test_the_recorded_columns_are_the_rollout_paths():
    features = C.recorded_features("pfd")
    assert set(features) == {"pfd.raw_score", "pfd.score", "pfd.alarm", "pfd.inference", C.EPISODE_SEED, C.END_REASON}
    assert features[C.END_REASON]["dtype"] == "string" and features["pfd.alarm"]["dtype"] == "bool"
    assert not any(k.startswith(("observation", "action")) for k in features)
    from lerobot_env_pfd_gym.options import MonitorConfig
    from lerobot_env_pfd_gym.rollout_hooks import RolloutMonitor

    assert RolloutMonitor(MonitorConfig()).extra_features() == features  # lerobot-rollout declares the same


def test_end_reason_order_and_buffer_rewrite():
    assert C.end_reason(alarm=True, success=True) == "alarm"
    assert C.end_reason(alarm=False, success=True, handover=True) == "hand-over"
    assert C.end_reason(alarm=False, success=True) == "success"
    assert C.end_reason(alarm=False, success=False) == "timeout"
    buffer = {"size": 3, C.END_REASON: [C.PENDING_END_REASON] * 3}
    C.set_end_reason(buffer, "alarm")
    assert buffer[C.END_REASON] == ["alarm"] * 3
    with pytest.raises(ValueError, match="end reason"):
        C.set_end_reason(buffer, "crashed")


def lerobots_successes(info: dict, num_envs: int) -> list[bool]:
    """lerobot 0.6.1 rollout()'s reading of success from a vector env's step info, verbatim in effect."""
    if "final_info" in info:
        final_info = info["final_info"]
        is_success = final_info.get("is_success", [False] * num_envs)
        return is_success.tolist() if hasattr(is_success, "tolist") else [bool(is_success)] * num_envs
    return [False] * num_envs


def test_an_alarm_ended_sub_env_keeps_its_own_success_in_final_info():
    from pfd_gym.wrapper.vector import with_final_infos

    step_info = {"is_success": np.array([False, True, False]), "_is_success": np.ones(3, bool),
                 "task": np.array(["a", "b", "c"]), "final_obs": np.full(3, None, dtype=object)}
    alarm = np.array([True, False, False])
    # what the monitor wrapper's alarm reset leaves when no sub-env ended on its own: lerobot reads all as successes
    assert lerobots_successes({"final_info": {}}, 3) == [True, True, True]
    fixed = with_final_infos({}, step_info, alarm, 3)
    assert lerobots_successes({"final_info": fixed}, 3)[0] is False
    assert fixed["_is_success"].tolist() == [True, False, False] and "final_obs" not in fixed
    # a sub-env the vector env ended itself on the same step keeps what the vector env put there
    own = {"is_success": np.array([False, False, True]), "_is_success": np.array([False, False, True])}
    merged = with_final_infos(own, {**step_info, "is_success": np.array([True, False, False])}, alarm, 3)
    assert merged["is_success"].tolist() == [True, False, True]
    assert merged["_is_success"].tolist() == [True, False, True]
    assert own["is_success"].tolist() == [False, False, True]  # not written into


def test_terminate_on_alarm_with_record_reference_is_refused(capsys):
    from lerobot_env_pfd_gym.options import parse_monitor_args

    # a reference set is recorded with a recorder that scores nothing while the episodes run: no alarm could act
    with pytest.raises(SystemExit) as exit_:
        parse_monitor_args(["--type=pfd", "--threshold=0.1", "--terminate_on_alarm=true", "--record_reference=ref"])
    assert exit_.value.code == 2
    assert "terminate_on_alarm cannot act with --monitor.record_reference" in capsys.readouterr().err


class _Collector:
    """What EvalRecording reads of the monitor wrapper: the last step's info, the first episodes' seeds."""

    prefix = "pfd_"

    def __init__(self, seeds):
        self.first_seeds, self.first, self.last_info = list(seeds), {}, {}

    def step(self, raw, score, alarm, inference, terminated):
        self.last_info = {"pfd_raw_score": np.array(raw), "pfd_score": np.array(score),
                          "pfd_alarm": np.array(alarm), "pfd_inference": np.array(inference),
                          "pfd_terminated": np.array(terminated)}


class _Session:
    online, threshold = True, 0.5

    def __init__(self):
        from lerobot_env_pfd_gym.options import MonitorConfig

        self.cfg, self.recorded_roots = MonitorConfig(), set()


def _rollout_module():
    """A stand-in for lerobot_eval's module: its rollout() finds LeRobotDataset among its globals."""
    from lerobot.datasets import LeRobotDataset

    module = types.ModuleType("fake_lerobot_eval")
    module.LeRobotDataset = LeRobotDataset
    exec("def rollout(root, features):\n    return LeRobotDataset.create(repo_id='local/x', fps=10, features=features, root=root,"
         " use_videos=False)\n", module.__dict__)
    return module


def _features():
    return {"agent_pos": {"dtype": "float32", "shape": (2,), "names": None},
            "action": {"dtype": "float32", "shape": (1,), "names": None},
            "next.success": {"dtype": "bool", "shape": (1,), "names": None}}


def _add(ds, k, success=False):
    ds.add_frame({"agent_pos": np.full(2, k, np.float32), "action": np.array([k], np.float32),
                  "next.success": np.array([success]), "task": "t"})


def test_eval_recording_writes_the_wrappers_values_and_the_end_reason(tmp_path):
    from lerobot.datasets import LeRobotDataset
    from lerobot_env_pfd_gym.eval_recording import EvalRecording

    module, session = _rollout_module(), _Session()
    root = tmp_path / "rec"
    # batch 1: sub-env 0 runs 3 frames, the alarm (score 0.6 > 0.5) on the last ends it
    collector = _Collector(seeds=[1000])
    recording = EvalRecording(session, collector, {"pfd": None})
    with recording.installed(module.rollout):
        features = _features()
        ds = module.rollout(root, features)
        assert set(C.recorded_features("pfd")) <= set(features)  # lerobot goes on reading this dict
        for k, (u, score, alarm, t) in enumerate([(0.1, 0.02, False, 1), (0.1, 0.02, False, 1), (2.5, 0.6, True, 2)]):
            collector.step([u], [score], [alarm], [t], [alarm])
            _add(ds, k)
        ds.save_episode()
        ds.finalize()
    assert module.LeRobotDataset is LeRobotDataset  # given back
    assert recording.saved[0] == {"root": str(root), "episode_index": 0, "frames": 3, "end_reason": "alarm",
                                  "first_alarm_frame": 2}
    # batch 2 (lerobot calls create again on the same root): appended; this episode succeeds
    collector = _Collector(seeds=[1001])
    recording = EvalRecording(session, collector, {"pfd": None})
    with recording.installed(module.rollout):
        ds = module.rollout(root, _features())
        for k in range(2):
            collector.step([0.01], [0.002], [False], [1], [False])
            _add(ds, 10 + k, success=k == 1)
        ds.save_episode()
        ds.finalize()
    assert recording.saved[0]["episode_index"] == 1 and recording.saved[0]["end_reason"] == "success"
    loaded = LeRobotDataset("local/x", root=root)
    assert loaded.num_episodes == 2 and len(loaded) == 5
    frames = [loaded[i] for i in range(5)]
    assert [f[C.END_REASON] for f in frames] == ["alarm"] * 3 + ["success"] * 2
    assert [int(f[C.EPISODE_SEED]) for f in frames] == [1000] * 3 + [1001] * 2
    assert [int(f["pfd.inference"]) for f in frames] == [1, 1, 2, 1, 1]
    assert [bool(f["pfd.alarm"]) for f in frames] == [False, False, True, False, False]
    np.testing.assert_array_equal([float(f["pfd.score"]) for f in frames], np.float32([0.02, 0.02, 0.6, 0.002, 0.002]))
    # a root this run did not create is lerobot's business: create fails as it would without the plugin
    recording = EvalRecording(_Session(), _Collector([0]), {"pfd": None})
    with recording.installed(module.rollout), pytest.raises(FileExistsError):
        module.rollout(root, _features())


# ---------------------------------------------------------------- slow: the real lerobot-eval console script

LENGTH = 15  # env steps per episode: inferences at frames 0 and 10 (chunks of 10 actions)
SETTINGS = ("--monitor.sigma=0.5", "--monitor.num_variants=3")
#: lerobot's own columns of a lerobot-eval recording of metaworld_shift (the rest are the plugin's)
LEROBOT_COLUMNS = ["agent_pos", "action", "next.reward", "next.success", "next.done", "timestamp", "frame_index",
                   "episode_index", "index", "task_index"]


def record(checkpoint, out, *extra, batch_size=1, n_episodes=2, length=LENGTH, check=True):
    """lerobot-eval with --eval.recording=true (test_plugin's command, these sizes last)."""
    return lerobot_eval(checkpoint, out, "--eval.recording=true", f"--env.episode_length={length}",
                        f"--eval.n_episodes={n_episodes}", f"--eval.batch_size={batch_size}", *extra, check=check)


def load(root):
    from lerobot.datasets import LeRobotDataset

    return LeRobotDataset("eval_recording", root=root)


def frames(dataset) -> list[dict]:
    return [dataset[i] for i in range(len(dataset))]


def data(root):
    """The dataset's data parquet as one frame table (what lerobot stores, before any decoding)."""
    import pandas as pd

    return pd.concat([pd.read_parquet(p) for p in sorted(Path(root).glob("data/*/*.parquet"))], ignore_index=True)


def traces(out) -> dict:
    return json.loads((Path(out) / "monitor_traces.json").read_text())


def assert_columns_equal_the_traces(dataset, episodes, name="pfd", threshold=None, terminate=False):
    """Every frame's score columns are its inference's values in monitor_traces.json."""
    table = data(dataset.root)
    for e in episodes:
        rec = e["recording"]
        rows = table[table["episode_index"] == rec["episode_index"]]
        assert len(rows) == rec["frames"]
        m = e["monitors"][name]
        k = rows[f"{name}.inference"].to_numpy().astype(int)
        assert k.min() >= 1 and list(np.unique(k)) == list(range(1, len(m["raw"]) + 1))
        np.testing.assert_array_equal(rows[f"{name}.raw_score"].to_numpy(), np.float32(m["raw"])[k - 1])
        np.testing.assert_array_equal(rows[f"{name}.score"].to_numpy(), np.float32(m["score"])[k - 1])
        alarms = rows[f"{name}.alarm"].to_numpy().astype(bool)
        expected = np.zeros(len(k), bool) if threshold is None else np.asarray(m["score"])[k - 1] > threshold
        np.testing.assert_array_equal(alarms, expected)
        assert (rows[C.EPISODE_SEED] == e["seed"]).all()
        assert set(rows[C.END_REASON]) == {rec["end_reason"]}
        ended_by_alarm = terminate and alarms.any()
        if ended_by_alarm:  # the alarm's frame is the episode's last
            assert alarms.tolist() == [False] * (len(k) - 1) + [True] and rec["first_alarm_frame"] == len(k) - 1
        assert rec["end_reason"] == ("alarm" if ended_by_alarm else "success" if e["success"] else "timeout")
        assert bool(rows["next.success"].any()) == e["success"]  # lerobot's success, the monitor's label


@pytest.fixture(scope="module")
def scored(checkpoint, tmp_path_factory):
    """Monitored, no threshold: 2 episodes in batches of 1 (the second batch appends to the first's dataset)."""
    out = tmp_path_factory.mktemp("scored") / "eval"
    record(checkpoint, out, "--monitor", "pfd", *SETTINGS)
    return out


@pytest.fixture(scope="module")
def plain(checkpoint, tmp_path_factory):
    """Unmonitored, 1 episode: the console script (plugin loaded, no --monitor) and lerobot's main() with none of
    the plugin's hooks (its types registered, nothing installed: argv[0] is not lerobot-eval)."""
    base = tmp_path_factory.mktemp("plain")
    record(checkpoint, base / "console", n_episodes=1)
    hookless = ("import sys; sys.argv[0] = 'lerobot_eval_without_hooks'; "
                "from lerobot.scripts.lerobot_eval import main; main()")
    proc = subprocess.run([sys.executable, "-c", hookless, f"--policy.path={checkpoint}", "--policy.device=cpu",
                           "--env.type=metaworld_shift", "--env.task=drawer-open-v3", "--env.shift=pos",
                           f"--env.episode_length={LENGTH}", "--eval.n_episodes=1", "--eval.batch_size=1",
                           "--eval.use_async_envs=false", "--seed=1000", f"--output_dir={base / 'hookless'}",
                           "--eval.recording=true"],
                          capture_output=True, text=True, env=dict(os.environ, HF_HUB_OFFLINE="1"), timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return base


@pytest.mark.slow
def test_the_recorded_episodes_carry_the_monitors_values(scored):
    rec = traces(scored)
    episodes = rec["episodes"]
    assert [e["seed"] for e in episodes] == [1000, 1001]
    root = scored / "recordings" / "metaworld_shift_0"
    assert {e["recording"]["root"] for e in episodes} == {str(root)}  # batch 2 appended to batch 1's dataset
    assert [e["recording"]["episode_index"] for e in episodes] == [0, 1]
    dataset = load(root)
    assert dataset.num_episodes == 2 and len(dataset) == 2 * LENGTH  # no threshold: every episode runs out
    assert set(C.recorded_features("pfd")) <= set(dataset.features)
    assert [int(f["pfd.inference"]) for f in frames(dataset)[:LENGTH]] == [t // 10 + 1 for t in range(LENGTH)]
    assert_columns_equal_the_traces(dataset, episodes)
    info = json.loads((scored / "eval_info.json").read_text())
    assert info["per_task"][0]["metrics"]["successes"] == [e["success"] for e in episodes]


@pytest.mark.slow
def test_without_monitor_the_recording_is_lerobots(plain, scored):
    console = plain / "console" / "recordings" / "metaworld_shift_0"
    hookless = plain / "hookless" / "recordings" / "metaworld_shift_0"
    files = sorted(p.relative_to(console) for p in console.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(hookless) for p in hookless.rglob("*") if p.is_file())
    for f in files:  # data, videos, stats, info, episodes: byte for byte
        assert (console / f).read_bytes() == (hookless / f).read_bytes(), f
    dataset = load(console)
    assert not [k for k in dataset.features if k.startswith("pfd.")] and "pfd_rollout.json" not in map(str, files)
    # monitoring did not change what was recorded: the monitored run's first episode has the same lerobot
    # columns (lerobot-eval seeds torch; the executed chunks are the base policy's with the same noise)
    plain_table, monitored = data(console), data(scored / "recordings" / "metaworld_shift_0")
    monitored = monitored[monitored["episode_index"] == 0]
    for column in LEROBOT_COLUMNS:
        assert np.array_equal(np.stack(plain_table[column]), np.stack(monitored[column])), column
    # and the same images, decoded
    ours = load(scored / "recordings" / "metaworld_shift_0")
    for i in range(len(dataset)):
        assert np.array_equal(dataset[i]["pixels"].numpy(), ours[i]["pixels"].numpy()), i


@pytest.mark.slow
def test_the_alarm_ends_the_recorded_episode_at_its_frame(checkpoint, scored, tmp_path):
    first = traces(scored)["episodes"][0]["monitors"]["pfd"]["score"]
    threshold = (first[0] + first[1]) / 2  # U_1 < threshold < U_2: the second inference (frame 10) raises it
    out = tmp_path / "alarm"
    record(checkpoint, out, "--monitor", "pfd", *SETTINGS, f"--monitor.threshold={threshold!r}",
           "--monitor.terminate_on_alarm")
    episodes = traces(out)["episodes"]
    root = out / "recordings" / "metaworld_shift_0"
    dataset = load(root)
    assert dataset.num_episodes == 2
    e0 = episodes[0]
    assert e0["monitors"]["pfd"]["first_alarm"] == 2
    assert e0["recording"] == {"root": str(root), "episode_index": 0, "frames": 11, "end_reason": "alarm",
                               "first_alarm_frame": 10}
    table = data(root)
    rows = table[table["episode_index"] == 0]
    assert rows["pfd.alarm"].tolist() == [False] * 10 + [True] and rows["next.done"].tolist()[-1]
    assert not e0["success"] and not rows["next.success"].any()  # an alarm is not a success (lerobot's count)
    for e in episodes:  # the second episode's noise differs from the scored run's: its own first alarm
        m = e["monitors"]["pfd"]
        if m["first_alarm"] is not None:
            assert e["recording"]["end_reason"] == "alarm"
            assert e["recording"]["frames"] == e["recording"]["first_alarm_frame"] + 1 == 10 * (m["first_alarm"] - 1) + 1
    assert_columns_equal_the_traces(dataset, episodes, threshold=threshold, terminate=True)
    # up to the alarm the episode is the unended one: same lerobot columns, same scores
    before = data(scored / "recordings" / "metaworld_shift_0")
    before = before[before["episode_index"] == 0].iloc[:11]
    for column in LEROBOT_COLUMNS[:4] + ["pfd.raw_score", "pfd.score", "pfd.inference"]:  # next.done differs
        assert np.array_equal(np.stack(before[column]), np.stack(rows[column])), column
    info = json.loads((out / "eval_info.json").read_text())
    assert info["per_task"][0]["metrics"]["successes"] == [e["success"] for e in episodes]
    assert info["monitor"]["overall"]["pfd"]["threshold"] == threshold


@pytest.mark.slow
def test_several_monitors_fill_every_monitors_columns(checkpoint, tmp_path):
    out = tmp_path / "several"
    record(checkpoint, out, "--monitor=pfd,sampling", *SETTINGS, batch_size=2, length=12)
    episodes = traces(out)["episodes"]
    for i, e in enumerate(episodes):  # one dataset per sub-env, as lerobot lays them out
        root = out / "recordings" / "metaworld_shift_0" / f"env_{i}"
        assert e["recording"]["root"] == str(root) and e["recording"]["frames"] == 12
        dataset = load(root)
        for name in ("pfd", "sampling"):
            assert set(C.recorded_features(name)) <= set(dataset.features)
            assert_columns_equal_the_traces(dataset, [e], name=name)
