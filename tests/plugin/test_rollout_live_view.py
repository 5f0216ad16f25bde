"""lerobot's live view (--display_data=true) shows the monitor: lerobot-rollout --monitor pfd logs pfd.score, the
threshold, pfd.alarm and the end reason through lerobot's own log_visualization_data, read back from the Rerun
recording (examples/live_view.py saves the stream to a file instead of spawning the viewer)."""

import numpy as np
import pytest

from examples.live_view import read_recording, rollout_with_recording
from pfd_gym.data.columns import END_REASONS

pytest.importorskip("rerun")  # the test extra installs rerun-sdk (lerobot's viz extra)
STEPS = 30


def test_the_viewer_gets_the_score_threshold_alarm_and_end_reason_beside_the_observations(checkpoint, tmp_path):
    from lerobot.datasets import LeRobotDataset

    rrd = tmp_path / "live.rrd"
    proc = rollout_with_recording(rrd, tmp_path, str(checkpoint), "drawer-open-v3", STEPS, 1,
                                  ["--monitor.threshold=0.0", "--monitor.terminate_on_alarm=true"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    data = read_recording(rrd)
    ds = LeRobotDataset("local/rollout_live", root=tmp_path / "ds")
    frames = ds.num_frames
    column = {k: np.asarray(ds.hf_dataset.with_format(None)[k]).reshape(-1) for k in ("pfd.score", "pfd.alarm")}
    # beside lerobot's own entities: the camera, the state and the action
    assert {"/observation.image", "/observation.hand_x.pos", "/action.x.vel"} <= set(data)
    score = data["/observation.pfd.score"]["values"][:, 0]
    np.testing.assert_allclose(score, column["pfd.score"], rtol=1e-6)
    assert (data["/observation.pfd.alarm"]["values"][:, 0] == column["pfd.alarm"]).all()
    assert (data["/observation.pfd.threshold"]["values"][:, 0] == 0.0).all() and len(score) == frames
    ends = data["/observation.pfd.end_reason"]["values"][:, 0]
    assert (ends[:-1] == -1).all() and END_REASONS[int(ends[-1])] == ds.hf_dataset[-1]["pfd.end_reason"] == "alarm"
