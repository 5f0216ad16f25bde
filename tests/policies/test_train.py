"""pfd-train: backbone choice, resumable runs, the accumulated training record, export."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from pfd_gym.policies.tiny_vlm import (
    ASSETS_DIR,
    VLM_PRESETS,
    resolve_vlm_dir,
    unknown_words,
    vlm_reference,
    vlm_text_layers,
)
from pfd_gym.policies.train import _cut_record, _summarise, prune_checkpoints


def test_vlm_reference_is_repository_relative_and_resolves_anywhere(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for name in VLM_PRESETS:
        ref = vlm_reference(ASSETS_DIR / name)
        assert ref == f"pfd_gym/assets/{name}"
        assert resolve_vlm_dir(ref) == ASSETS_DIR / name
        assert resolve_vlm_dir(name) == ASSETS_DIR / name
        # an absolute path of another checkout resolves to this one
        assert resolve_vlm_dir(f"/elsewhere/repo/pfd_gym/assets/{name}") == ASSETS_DIR / name
    with pytest.raises(FileNotFoundError):
        resolve_vlm_dir("pfd_gym/assets/no_such_vlm")


@pytest.mark.parametrize("name", sorted(VLM_PRESETS))
def test_shipped_vlm_dirs_match_their_presets(name, tmp_path):
    from pfd_gym.policies.tiny_vlm import write_tiny_vlm

    out = write_tiny_vlm(tmp_path / name, **VLM_PRESETS[name])
    for f in ("config.json", "tokenizer.json", "processor_config.json"):
        assert json.loads((out / f).read_text()) == json.loads((ASSETS_DIR / name / f).read_text()), f


def test_broad_vlm_covers_every_mw10_instruction():
    from pfd_gym.envs import suite_tasks
    from pfd_gym.envs.tasks import TASK_DESCRIPTIONS

    texts = [TASK_DESCRIPTIONS[t] for t in suite_tasks("mw10")]
    assert unknown_words("smolvlm_256x8", texts) == []
    assert vlm_text_layers("smolvlm_256x8") == 8


def test_broad_smolvla_fits_the_checkpoint_budget():
    from pfd_gym.policies import make_policy_from_config
    from pfd_gym.policies.train import policy_config

    config = policy_config("smolvla", vlm="smolvlm_256x8")
    assert config.num_vlm_layers == 8
    assert vlm_reference(config.vlm_model_name) == "pfd_gym/assets/smolvlm_256x8"
    n = sum(p.numel() for p in make_policy_from_config(config).parameters())
    assert 8e6 < n and 2 * n < 20e6, n  # float16 storage under 20 MB


def _segment(start, end, seconds, command):
    return {
        "command": command,
        "start_step": start,
        "end_step": end,
        "seconds": seconds,
        "loss_curve": [[s, 1.0 / s] for s in range(start + 10, end + 1, 10)],
    }


def test_record_is_cut_back_to_the_resumed_checkpoint():
    record = _summarise({"segments": [_segment(0, 100, 60.0, "a"), _segment(100, 170, 50.0, "b")]})
    assert record["steps"] == 170 and record["seconds"] == 110.0 and record["commands"] == ["a", "b"]
    assert [p[0] for p in record["loss_curve"]] == list(range(10, 171, 10))
    cut = _cut_record(record, 150)  # resumed from the checkpoint at 150
    assert cut["steps"] == 150 and [p[0] for p in cut["loss_curve"]][-1] == 150
    assert len(cut["segments"]) == 2
    cut = _cut_record(record, 100)  # segment b never wrote a checkpoint past 100
    assert [s["command"] for s in cut["segments"]] == ["a"] and cut["steps"] == 100


def test_prune_keeps_the_newest_and_last(tmp_path):
    root = tmp_path / "checkpoints"
    for step in ("000100", "000200", "000300", "000400"):
        (root / step).mkdir(parents=True)
    (root / "last").symlink_to("000400")
    prune_checkpoints(tmp_path, keep=2)
    assert sorted(p.name for p in root.iterdir()) == ["000300", "000400", "last"]


def _run(args, cwd):
    env = dict(os.environ, HF_HUB_OFFLINE="1", OMP_WAIT_POLICY="PASSIVE", TOKENIZERS_PARALLELISM="false")
    proc = subprocess.run(
        [sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    return proc


@pytest.mark.slow
def test_train_resume_continues_steps_and_loss_curve(tmp_path):
    data, run = tmp_path / "demo", tmp_path / "run"
    _run(
        ["-m", "pfd_gym.data.record", "--tasks", "handle-press-v3", "--episodes-per-task", "2", "--root", str(data)],
        tmp_path,
    )
    common = ["--output-dir", str(run), "--log-freq", "1", "--threads", "1"]
    _run(
        ["-m", "pfd_gym.policies.train", "smolvla", "--dataset", str(data), "--steps", "4", "--save-freq", "2",
         "--batch-size", "4", "--num-workers", "0", *common],
        tmp_path,
    )
    first = json.loads((run / "pfd_gym_training.json").read_text())
    assert first["steps"] == 4 and [p[0] for p in first["loss_curve"]] == [1, 2, 3, 4]
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["000002", "000004", "last"]

    export = tmp_path / "export"
    _run(
        ["-m", "pfd_gym.policies.train", "smolvla", "--resume", "--steps", "7", "--save-freq", "3", *common,
         "--export", str(export), "--weights-dtype", "float16"],
        tmp_path,
    )
    record = json.loads((run / "pfd_gym_training.json").read_text())
    assert record["steps"] == 7 and record["target_steps"] == 7
    assert [(s["start_step"], s["end_step"]) for s in record["segments"]] == [(0, 4), (4, 7)]
    assert record["segments"][1]["command"].startswith("pfd-train smolvla --resume")
    assert [p[0] for p in record["loss_curve"]] == list(range(1, 8))
    assert record["loss_curve"][:4] == first["loss_curve"]
    assert record["seconds"] == pytest.approx(sum(s["seconds"] for s in record["segments"]), abs=0.2)
    # lerobot's resume continued from the checkpoint: the step checkpoints are those of steps 6 and 7
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["000006", "000007", "last"]

    training = json.loads((export / "training.json").read_text())
    assert training["steps"] == 7 and training["loss_curve"] == record["loss_curve"]
    # the duration survives the export whatever the machine's speed (it once rounded to 0.0 hours)
    assert training["seconds"] > 0 and training["hours"] == pytest.approx(training["seconds"] / 3600, rel=1e-3)
    assert training["weights_dtype"] == "float16" and len(training["commands"]) == 2
    config = json.loads((export / "config.json").read_text())
    assert config["vlm_model_name"] == "pfd_gym/assets/tiny_smolvlm"
    out = _run(
        ["-c", "from pfd_gym.policies import load_reference_policy; import sys; "
         f"p, pre, post = load_reference_policy({str(export)!r}); print('LOADED', p.config.num_vlm_layers)"],
        tmp_path,
    )
    assert "LOADED 4" in out.stdout
