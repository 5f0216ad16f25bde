"""pfd-score-dataset: offline scores of a recorded dataset against the live run that recorded it."""

import json
import warnings

import numpy as np
import pytest
import torch
from test_collect import OPTIONS, column, load, run, tiny_loaded

from pfd_gym.calibration import CalibrationRecord, settings_for
from pfd_gym.data import columns as C
from pfd_gym.data.score_dataset import PLOT_FILE, SCORES_INFO, TABLE_FILE, main, score_dataset


def score(root, loaded, out=None, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return score_dataset(root, loaded, out, progress=False, **kwargs)


@pytest.fixture(scope="module")
def loaded():
    return tiny_loaded()


@pytest.fixture(scope="module")
def images(loaded, tmp_path_factory):
    """Two 6-step episodes (3 inferences each) stored as images (PNG, lossless), no threshold."""
    root = tmp_path_factory.mktemp("score") / "images"
    return root, run(root, loaded, episodes=2, steps=6)


@pytest.fixture(scope="module")
def scored(images, loaded, tmp_path_factory):
    root, _ = images
    out = tmp_path_factory.mktemp("scored") / "copy"
    return out, score(root, loaded, out)


def test_offline_scores_of_an_image_dataset_equal_the_live_scores(images, scored):
    """Same frames (PNG is lossless and decodes to the very float32 tensors the env gave), same factors and noise:
    the same computation, so the raw scores are bitwise equal and so are the windowed ones (same RunningWindow)."""
    _, live = images
    out, result = scored
    for ep, off in zip(live.episodes, result["episodes"]):
        assert off["seed"] == ep.seed
        assert off["raw_score_trace"] == ep.raw_score_trace
        assert off["score_trace"] == ep.score_trace
        assert off["inference_frames"] == [0, 2, 4]
    assert result["live_agreement"] == {"frames": 12, "equal_frames": 12, "max_abs_diff_raw": 0.0,
                                        "max_abs_diff_score": 0.0, "max_rel_diff_raw": 0.0}
    collected, copy = load(images[0]), load(out)
    assert copy.meta.total_frames == collected.meta.total_frames == 12
    for key in C.monitor_features():
        assert torch.equal(torch.as_tensor(column(copy, key)), torch.as_tensor(column(collected, key))), key
    # the copy keeps everything else (lerobot's dataset_tools), images included
    assert torch.equal(copy[9]["observation.image"], collected[9]["observation.image"])
    assert column(copy, C.END_REASON).tolist() == column(collected, C.END_REASON).tolist()


def test_report_table_plot_and_riskiest_episodes(scored):
    out, result = scored
    u_max = [e["max_score"] for e in result["episodes"]]
    assert result["riskiest"] == list(np.argsort(u_max)[::-1])  # all flagged: --top 5 > 2 episodes
    table = (out / TABLE_FILE).read_text()
    assert "| episode | task | seed | frames | inferences | success | end reason | U_max | first alarm (frame) |" in table
    assert table.count("**risk**") == 2 and "| timeout |" in table
    assert (out / PLOT_FILE).stat().st_size > 1000
    assert json.loads((out / SCORES_INFO).read_text())["riskiest"] == result["riskiest"]


def test_calibration_from_the_dataset_equals_calibration_from_the_live_traces(images, loaded, tmp_path):
    _, live = images
    alpha = 0.4  # k = ceil(3 * 0.6) = 2 <= N = 2 (the tiny policy succeeds nowhere: every episode counts here)
    result = score(images[0], loaded, calibrate=tmp_path / "cal.json", alpha=alpha, all_successful=True, top=1)
    offline = CalibrationRecord.load(tmp_path / "cal.json")
    monitor = OPTIONS.build(loaded)
    online = CalibrationRecord.from_scores([e.max_score for e in live.episodes], alpha,
                                           settings_for(monitor, OPTIONS.window))
    assert offline.threshold == online.threshold and offline.scores == online.scores
    offline.check(settings_for(monitor, OPTIONS.window))  # made for this policy and monitor
    assert result["threshold"] == offline.threshold == max(e.max_score for e in live.episodes)
    # the threshold is the larger U_max, so the other episode alarms nowhere and this one only at its maximum
    assert [e["first_alarm_frame"] is None for e in result["episodes"]].count(True) == 2
    assert result["riskiest"] == [int(np.argmax([e.max_score for e in live.episodes]))]
    # counted by next.success, none of these episodes succeeded: refused before any replay
    with pytest.raises(ValueError, match="has 0 successful episodes .* needs at least 2"):
        score(images[0], loaded, calibrate=tmp_path / "x.json", alpha=alpha)


def test_intervention_frames_are_not_scored(images, loaded, tmp_path):
    _, live = images
    trace = live.episodes[0].score_trace
    dagger = run(tmp_path / "dagger", loaded, steps=9, threshold=(trace[1] + trace[2]) / 2, handover=True)
    (ep,) = dagger.episodes
    assert ep.handover_frame == 5
    result = score(tmp_path / "dagger", loaded, threshold=(trace[1] + trace[2]) / 2)
    (off,) = result["episodes"]
    assert off["inference_frames"] == [0, 2, 4] and off["raw_score_trace"] == ep.raw_score_trace
    assert (off["first_alarm"], off["first_alarm_frame"], off["end_reason"], off["success"]) == (3, 4, "hand-over", False)
    assert result["live_agreement"]["equal_frames"] == result["live_agreement"]["frames"] == 5


def test_bad_input_gets_a_clear_error(images, loaded, tmp_path):
    from lerobot.configs import FeatureType, PolicyFeature

    root = images[0]
    two_cameras = tiny_loaded()
    two_cameras.policy.config.input_features = {
        **two_cameras.policy.config.input_features,
        "observation.images.wrist": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
    }
    with pytest.raises(ValueError, match=r"lacks the policy's input features \['observation.images.wrist'\]"):
        score(root, two_cameras)
    with pytest.raises(ValueError, match="action dimension"):
        score(root, tiny_loaded(action_dim=6))
    other = tiny_loaded(seed=1)
    record = CalibrationRecord.from_scores([0.1, 0.2], 0.4, settings_for(OPTIONS.build(other), OPTIONS.window))
    with pytest.raises(ValueError, match="other weights"):
        score(root, loaded, threshold=record.save(tmp_path / "other.json"))
    with pytest.raises(FileNotFoundError, match="not a LeRobotDataset"):
        score(tmp_path, loaded)


def _under_env_keys(root, out):
    """The dataset at `root` rewritten under the env's own keys (``pixels`` HWC uint8, ``agent_pos``), the names
    ``lerobot-eval --eval.recording=true`` stores for metaworld_shift; the episode seed column is kept."""
    from lerobot.datasets import LeRobotDataset

    source = load(root)
    feats = source.meta.features
    features = {
        "pixels": {**feats["observation.image"], "names": ["height", "width", "channel"]},
        "agent_pos": feats["observation.state"],
        **{k: feats[k] for k in ("action", "next.reward", "next.success", "next.done", C.EPISODE_SEED)},
    }
    ds = LeRobotDataset.create(repo_id="local/eval_recording", fps=source.meta.fps, features=features, root=out,
                               use_videos=False)
    for e in range(source.meta.total_episodes):
        meta = source.meta.episodes[e]
        for i in range(int(meta["dataset_from_index"]), int(meta["dataset_to_index"])):
            item = source[i]
            # PNG of uint8 frames decodes to k / 255: back to the env's uint8 exactly
            pixels = (item["observation.image"] * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
            ds.add_frame({"pixels": pixels, "agent_pos": item["observation.state"].numpy(),
                          **{k: item[k].numpy().reshape(features[k]["shape"]) for k in features
                             if k not in ("pixels", "agent_pos")},
                          "task": item["task"]})
        ds.save_episode()
    ds.finalize()
    return out


def test_a_recording_under_the_envs_own_keys_is_scored_through_rename_map(images, loaded, tmp_path):
    from pfd_gym.data.score_dataset import METAWORLD_SHIFT_RENAME_MAP

    root, live = images
    raw = _under_env_keys(root, tmp_path / "raw")
    with pytest.raises(ValueError, match=r"lacks the policy's input features .*'agent_pos', 'pixels'.*--rename_map"):
        score(raw, loaded)
    with pytest.raises(ValueError, match=r"rename_map names keys the dataset does not have: \['image'\]"):
        score(raw, loaded, rename_map={"image": "observation.image"})
    result = score(raw, loaded, rename_map=METAWORLD_SHIFT_RENAME_MAP, monitor=OPTIONS)
    # the same frames, seeds, monitor and noise as the live run: the same scores, bitwise
    assert [e["raw_score_trace"] for e in result["episodes"]] == [e.raw_score_trace for e in live.episodes]
    assert result["live_agreement"] is None  # no score columns in it


def test_cli(images, tmp_path, capsys):
    """pfd-score-dataset with lerobot-style --dataset.root / --policy.path (another policy: it only has to run)."""
    out = tmp_path / "cli"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        main(["--dataset.root", str(images[0]), "--policy.path", "tiny-random-smolvla", "--output-dir", str(out),
              "--threshold", "0", "--top", "1"])
    text = capsys.readouterr().out
    assert "| episode |" in text and '"riskiest"' in text
    info = json.loads((out / SCORES_INFO).read_text())
    # the monitor settings came from the collected dataset's meta/pfd_gym_collect.json
    assert info["monitor"] == OPTIONS.to_dict() and info["threshold"] == 0.0
    assert all(e["first_alarm"] == 1 for e in info["episodes"])


@pytest.mark.slow
@pytest.mark.parametrize("quality", ["near-lossless", "default"])
def test_offline_scores_on_decoded_video_frames_are_close_to_the_live_ones(loaded, tmp_path, quality):
    """Video is lossy (RGB -> YUV and back even at crf 0), so the replay is close, not equal; docs/data.md has the
    numbers for smolvla_mw4."""
    root = tmp_path / quality
    live = run(root, loaded, episodes=1, steps=6, use_videos=True, video_quality=quality)
    result = score(root, loaded)
    agreement = result["live_agreement"]
    assert agreement["frames"] == 6
    assert 0 < agreement["max_rel_diff_raw"] < 0.2
    (off,) = result["episodes"]
    assert off["inference_frames"] == [0, 2, 4] and len(off["raw_score_trace"]) == len(live.episodes[0].raw_score_trace)
