"""Recordings that survive SIGKILL: pfd-collect and lerobot-rollout --monitor keep every finished episode, and a
recovered directory loads and continues (pfd_gym.data.durable)."""

import json
import os
import signal
import subprocess
import time
import warnings

import numpy as np
import pytest
from test_collect import OPTIONS, TASK, tiny_loaded

from benchmarks.bench_kill_recovery import collect_cmd, frames, rollout_cmd, same_frames
from pfd_gym.data.collect import COLLECT_INFO, collect
from pfd_gym.data.durable import CHECKPOINT, RecoveryError, recover_dataset
from pfd_gym.data.durable import main as recover_main

REPO = "pfd_gym/ds"


def _env(tmp_path):
    return dict(os.environ, HF_HUB_OFFLINE="1", HF_LEROBOT_HOME=str(tmp_path / "hf_lerobot"))


def _durable_episodes(root) -> int:
    try:
        return json.loads((root / CHECKPOINT).read_text())["episodes"]
    except (OSError, ValueError, KeyError):
        return 0


def _kill_after(cmd, env, root, episodes, extra_delay, timeout=300):
    """Start `cmd`, SIGKILL it `extra_delay` s after its checkpoint counts `episodes` durable episodes."""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    t0 = time.monotonic()
    while _durable_episodes(root) < episodes:
        if proc.poll() is not None:
            raise AssertionError(f"{cmd[0]} ended before it was killed: {proc.stderr.read()[-3000:]}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            raise AssertionError("timed out waiting for the durable episodes")
        time.sleep(0.02)
    seen = _durable_episodes(root)
    time.sleep(extra_delay)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    return seen


def test_a_sigkilled_collection_keeps_its_finished_episodes_and_resumes_to_the_uninterrupted_dataset(tmp_path):
    """SIGKILL in the middle of an episode: the finished episodes load, frame for frame the uninterrupted run's;
    --resume collects the rest, and the whole dataset is the uninterrupted run's (seeds are per episode)."""
    reference_root, root = tmp_path / "reference", tmp_path / "killed"
    subprocess.run(collect_cmd(reference_root, resume=False), check=True, capture_output=True, env=_env(tmp_path))
    reference = frames(reference_root, REPO)

    # 2 of 6 episodes durable, then 0.3 s into the third (an episode of 16 steps takes about 1 s here)
    seen = _kill_after(collect_cmd(root, resume=False), _env(tmp_path), root, episodes=2, extra_delay=0.3)
    data_files = sorted(p.name for p in (root / "data").rglob("*.parquet"))
    recovery = recover_dataset(root)
    assert recovery.episodes >= seen >= 2
    kept = frames(root, REPO)
    assert same_frames(kept, [r for r in reference if r["episode_index"] < recovery.episodes])
    assert len(json.loads((root / COLLECT_INFO).read_text())["episodes"]) == recovery.episodes
    assert sorted(p.name for p in (root / "data").rglob("*.parquet")) == data_files[:recovery.episodes]

    subprocess.run(collect_cmd(root, resume=True), check=True, capture_output=True, env=_env(tmp_path))
    assert same_frames(frames(root, REPO), reference)
    info = json.loads((root / COLLECT_INFO).read_text())
    assert info["complete"] and len(info["episodes"]) == 6


def test_a_sigkilled_lerobot_rollout_keeps_its_finished_episodes_and_resume_continues(checkpoint, tmp_path):
    root = tmp_path / "ds"
    seen = _kill_after(rollout_cmd(checkpoint, tmp_path, resume=False), _env(tmp_path), root, episodes=1,
                       extra_delay=0.5)
    before = frames(root, "local/rollout_mw") if recover_dataset(root).episodes else []
    n = len({int(r["episode_index"]) for r in before})
    assert n >= seen >= 1
    record = json.loads((root / "pfd_rollout.json").read_text())
    assert [e["episode_index"] for e in record["episodes"]] == list(range(n))
    cmd = [a if not a.startswith("--dataset.num_episodes=") else "--dataset.num_episodes=1"
           for a in rollout_cmd(checkpoint, tmp_path, resume=True)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=_env(tmp_path))
    assert proc.returncode == 0, proc.stderr[-3000:]
    after = frames(root, "local/rollout_mw")
    assert same_frames([r for r in after if r["episode_index"] < n], before)
    assert sorted({int(r["episode_index"]) for r in after}) == list(range(n + 1))
    assert len(json.loads((root / "pfd_rollout.json").read_text())["episodes"]) == n + 1


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    """Three durable 8-step episodes collected in this process."""
    root = tmp_path_factory.mktemp("durable") / "ds"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        collect(root, tiny_loaded(), [TASK], 3, max_episode_steps=8, monitor=OPTIONS, progress=False)
    return root


def _copy(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_what_a_crash_after_the_last_durable_episode_leaves_is_removed_and_the_metadata_restored(collected, tmp_path):
    root = _copy(collected, tmp_path / "ds")
    good = frames(root, REPO)
    info = json.loads((root / "meta/info.json").read_text())
    # what lerobot leaves when killed while saving a fourth episode: info.json and stats.json already count it,
    # its data and metadata files have no footer, its staged frames lie in images/
    (root / "meta/info.json").write_text(json.dumps({**info, "total_episodes": 4, "total_frames": 32}))
    (root / "meta/stats.json").write_text('{"observation.state": {"mean": [1')  # torn mid-write
    (root / "data/chunk-000/file-003.parquet").write_bytes(b"PAR1" + b"\0" * 100)
    (root / "meta/episodes/chunk-000/file-003.parquet").write_bytes(b"PAR1" + b"\0" * 10)
    staged = root / "images/observation.image/episode-000003"
    staged.mkdir(parents=True)
    (staged / "frame-000000.png").write_bytes(b"")
    collect_info = json.loads((root / COLLECT_INFO).read_text())
    fourth = {**collect_info["episodes"][-1], "episode_index": 3}  # the record is written before the durable step
    (root / COLLECT_INFO).write_text(json.dumps({**collect_info, "episodes": collect_info["episodes"] + [fourth]}))

    recovery = recover_dataset(root)
    assert (recovery.episodes, recovery.frames) == (3, 24) and not recovery.already_complete
    assert sorted(recovery.dropped_files) == ["data/chunk-000/file-003.parquet", "images/",
                                              "meta/episodes/chunk-000/file-003.parquet"]
    assert json.loads((root / "meta/info.json").read_text()) == info
    assert same_frames(frames(root, REPO), good)
    assert len(json.loads((root / COLLECT_INFO).read_text())["episodes"]) == 3
    assert recover_dataset(root).already_complete  # a second recovery changes nothing


def test_recovery_refuses_what_it_cannot_vouch_for(collected, tmp_path):
    with pytest.raises(RecoveryError, match="holds no LeRobotDataset"):
        recover_dataset(tmp_path)
    root = _copy(collected, tmp_path / "ds")
    (root / CHECKPOINT).unlink()
    with pytest.raises(RecoveryError, match="not recorded with durable episodes"):
        recover_dataset(root)
    root = _copy(collected, tmp_path / "ds2")
    (root / "data/chunk-000/file-001.parquet").write_bytes(b"not parquet")
    with pytest.raises(RecoveryError, match="data file file-001.parquet of durable episode 1 is unreadable"):
        recover_dataset(root)
    with pytest.raises(SystemExit) as exc:
        recover_main([str(tmp_path / "nothing")])
    assert exc.value.code == 2


def test_resume_with_other_arguments_is_refused_before_anything_is_written(collected, tmp_path):
    root = _copy(collected, tmp_path / "ds")
    before = sorted(p.name for p in root.rglob("*"))
    with pytest.raises(ValueError, match="these differ: max_episode_steps"):
        collect(root, tiny_loaded(), [TASK], 3, max_episode_steps=9, monitor=OPTIONS, progress=False, resume=True)
    assert sorted(p.name for p in root.rglob("*")) == before
    with pytest.raises(FileExistsError, match="resume=True"):
        collect(root, tiny_loaded(), [TASK], 3, max_episode_steps=8, monitor=OPTIONS, progress=False)


def test_durable_episodes_are_each_their_own_files_and_load_with_lerobot(collected):
    from lerobot.datasets import LeRobotDataset

    names = sorted(str(p.relative_to(collected)) for p in collected.rglob("*.parquet"))
    assert names == [f"data/chunk-000/file-00{i}.parquet" for i in range(3)] + [
        f"meta/episodes/chunk-000/file-00{i}.parquet" for i in range(3)] + ["meta/tasks.parquet"]
    ds = LeRobotDataset(REPO, root=collected)
    assert ds.num_episodes == 3 and ds.num_frames == 24
    assert np.asarray(ds.hf_dataset["episode_index"]).tolist() == [0] * 8 + [1] * 8 + [2] * 8
    assert json.loads((collected / CHECKPOINT).read_text())["episodes"] == 3


@pytest.mark.slow
def test_twenty_sigkills_at_random_points_lose_no_finished_episode(tmp_path):
    """benchmarks/bench_kill_recovery.py (the docs' figures, docs/data.md): 20 kills of pfd-collect, each followed
    by recovery, checked frame for frame against an uninterrupted run, and 5 of lerobot-rollout --monitor (every
    kill: the recovered dataset loads and holds every episode the killed process had reported finished)."""
    import random

    from benchmarks.bench_kill_recovery import kill_collect, kill_rollout, tiny_checkpoint

    rng = random.Random(0)
    rows = kill_collect(20, rng, tmp_path / "collect")  # raises on any lost or changed episode
    rows += kill_rollout(5, rng, tmp_path / "rollout", tiny_checkpoint(tmp_path / "policy"))
    assert len(rows) == 25 and all(r["frames_equal"] and r["recovered"] >= r["reported"] for r in rows)
    assert sum(r["recovered"] > 0 for r in rows) >= 10  # most kills hit a recording with finished episodes
