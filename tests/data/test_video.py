"""The video decoder chosen up front, and lerobot's torchcodec fallback warning in one line."""

import importlib.util
import logging

import pytest

from pfd_gym.data import video


@pytest.fixture
def fresh_choice():
    video.video_backend.cache_clear()
    yield
    video.video_backend.cache_clear()


def test_without_torchcodec_or_when_it_cannot_load_the_choice_is_pyav(fresh_choice, monkeypatch):
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None)
    assert video.video_backend() == "pyav"
    video.video_backend.cache_clear()
    monkeypatch.undo()

    def broken(name, *args):
        raise RuntimeError("Could not load libtorchcodec")

    if importlib.util.find_spec("torchcodec") is not None:
        monkeypatch.setattr(video.importlib, "import_module", broken)
        assert video.video_backend() == "pyav"


def test_the_choice_is_lerobots_own_and_its_warning_is_one_line(fresh_choice, caplog):
    from lerobot.utils.import_utils import get_safe_default_video_backend

    with caplog.at_level(logging.WARNING, logger=video.LEROBOT_LOGGER):
        lerobots = get_safe_default_video_backend()
    assert video.video_backend() == lerobots
    messages = [r.getMessage() for r in caplog.records if r.name == video.LEROBOT_LOGGER]
    if lerobots == "torchcodec":
        assert messages == []
    elif importlib.util.find_spec("torchcodec") is not None:  # installed, cannot load: this machine
        assert messages == [video.FALLBACK_MESSAGE]
    for message in messages:
        assert "\n" not in message and "Traceback" not in message


def test_other_lerobot_warnings_pass_unchanged(caplog):
    with caplog.at_level(logging.WARNING, logger=video.LEROBOT_LOGGER):
        logging.getLogger(video.LEROBOT_LOGGER).warning("something else %s", "entirely")
    assert [r.getMessage() for r in caplog.records] == ["something else entirely"]
    video.quiet_torchcodec_fallback()  # idempotent
    assert logging.getLogger(video.LEROBOT_LOGGER).filters.count(video._FILTER) == 1


@pytest.mark.slow
def test_opening_a_dataset_through_pfd_gym_logs_no_fallback(tmp_path, caplog):
    from pfd_gym.data.record import record_demonstrations
    from pfd_gym.data.score_dataset import open_dataset

    root = tmp_path / "demo"
    with caplog.at_level(logging.INFO):
        record_demonstrations(root, ["handle-press-v3"], 1, use_videos=True, progress=False)
        ds = open_dataset(root)
        frame = ds[0]  # decoded from the episode's video
    assert ds.num_episodes == 1 and frame["observation.image"].shape == (3, 64, 64)
    assert not [r for r in caplog.records if r.name == video.LEROBOT_LOGGER], caplog.text
