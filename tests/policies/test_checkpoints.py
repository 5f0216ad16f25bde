"""The shipped reference policies load offline in a fresh process and run one chunk, unmonitored and monitored."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from pfd_gym.policies.checkpoints import CHECKPOINTS_DIR, list_reference_policies

# smolvla_mw10: the broad policy (docs/policies.md, "The broad policy").
EXPECTED = ("smolvla_mw4", "act_mw4", "smolvla_mw10")
MAX_BYTES = 25 * 2**20

_SCRIPT = r"""
import json, sys, time
import numpy as np, torch
t0 = time.perf_counter()
from pfd_gym import PFD
from pfd_gym.policies import load_reference_policy, to_policy_batch
import gymnasium as gym
import pfd_gym.envs  # noqa: F401
out = {}
env = gym.make("pfd_gym/MetaWorld-v0", task="drawer-open-v3", image_size=64)
obs, info = env.reset(seed=0)
batch_obs = {k: v[None] for k, v in obs.items()}
for name in sys.argv[1:]:
    policy, pre, post = load_reference_policy(name)
    batch = to_policy_batch(batch_obs, pre, info["task"])
    torch.manual_seed(0)
    with torch.inference_mode():
        raw = policy.predict_action_chunk(batch)
        chunk = post(raw)
    # one monitored chunk at the policy type's preset: the executed chunk is the unmonitored one
    pfd = PFD(policy, seed=0)
    pfd.reset(seed=0)
    torch.manual_seed(0)
    monitored, u = pfd.predict(batch)
    out[name] = {
        "monitored_equal": bool(torch.equal(monitored, raw)),
        "u": float(u[0]),
        "type": policy.config.type,
        "shape": list(chunk.shape),
        "finite": bool(torch.isfinite(chunk).all()),
        "dtypes": sorted({str(p.dtype) for p in policy.parameters()}),
        "first": chunk[0, 0].tolist(),
    }
env.close()
out["seconds"] = time.perf_counter() - t0
print("RESULT" + json.dumps(out))
"""


def test_expected_checkpoints_are_shipped():
    assert set(EXPECTED) <= set(list_reference_policies()), list_reference_policies()


@pytest.mark.parametrize("name", EXPECTED)
def test_checkpoint_is_small_and_machine_independent(name):
    path = CHECKPOINTS_DIR / name
    size = sum(f.stat().st_size for f in path.iterdir())
    assert size < MAX_BYTES, f"{name}: {size / 2**20:.1f} MiB"
    # The files loading reads (training.json is only a record) hold no machine path.
    for f in [path / "config.json", *path.glob("policy_*.json")]:
        text = f.read_text()
        assert str(Path.home()) + "/" not in text and "/work/" not in text and "/tmp/" not in text, f
    config = json.loads((path / "config.json").read_text())
    assert config["n_action_steps"] <= config["chunk_size"]


def test_checkpoints_load_offline_in_fresh_process(tmp_path):
    env = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1", HF_DATASETS_OFFLINE="1")
    # Run from an unrelated directory: nothing may depend on the working directory.
    proc = subprocess.run(
        [sys.executable, "-c", _SCRIPT, *EXPECTED],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT"))
    out = json.loads(line[len("RESULT") :])
    for name in EXPECTED:
        res = out[name]
        config = json.loads((CHECKPOINTS_DIR / name / "config.json").read_text())
        assert res["shape"] == [1, config["chunk_size"], 4]
        assert res["finite"]
        assert res["monitored_equal"] and 0 < res["u"] < float("inf"), res
        assert res["dtypes"] == ["torch.float32"]
        assert all(-1.5 < a < 1.5 for a in res["first"])
    assert {out[n]["type"] for n in EXPECTED} == {n.split("_")[0] for n in EXPECTED}


def test_the_shipped_ensemble_members_are_listed_by_seed_small_and_machine_independent():
    from pfd_gym.policies.checkpoints import ENSEMBLE_DIR, checkpoint_digest, ensemble_member_dir, ensemble_members

    members = ensemble_members("smolvla_mw4")
    assert members[0] == "smolvla_mw4/seed_1001"
    seeds = [int(m.rsplit("_", 1)[1]) for m in members]
    assert seeds == sorted(seeds) and ensemble_members("act_mw4") == []
    for m in members:
        path = ensemble_member_dir(m)
        assert path == ENSEMBLE_DIR / m and sum(f.stat().st_size for f in path.iterdir()) < MAX_BYTES
        for f in [path / "config.json", *path.glob("policy_*.json")]:
            text = f.read_text()
            assert str(Path.home()) + "/" not in text and "/work/" not in text and "/tmp/" not in text, f
        assert json.loads((path / "training.json").read_text())["command"]
    assert ensemble_member_dir(ensemble_member_dir(members[0])) == ENSEMBLE_DIR / members[0]  # a directory as it is
    assert len({checkpoint_digest(ensemble_member_dir(m)) for m in members}) == len(members)
    with pytest.raises(ValueError, match="unknown ensemble member 'smolvla_mw4/seed_7'; shipped: smolvla_mw4/seed_1001"):
        ensemble_member_dir("smolvla_mw4/seed_7")
