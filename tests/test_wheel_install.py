"""A non-editable install used from outside the repository: scripts/wheel_check.sh, and what it leaves behind.

The script builds both wheels, installs them beside lerobot 0.6.1 in a fresh venv (dependencies from the
package index: a few GB, about 4 minutes here), and from a folder outside the repository runs the README's
wrapper example and its lerobot-eval / lerobot-rollout commands (one 6-step episode each) with the shipped
short names smolvla_mw4, act_mw4 and smolvla_mw10. Slow: run it with ``-m slow``.
"""

import json
import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NAMES = ("smolvla_mw4", "act_mw4", "smolvla_mw10")


@pytest.mark.slow
def test_the_wheels_work_from_outside_the_repository(tmp_path):
    work = tmp_path / "wheel_check"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["WHEEL_CHECK_DIR"] = str(work)
    proc = subprocess.run(["bash", str(ROOT / "scripts" / "wheel_check.sh")], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=3600)
    assert proc.returncode == 0, proc.stderr[-6000:]
    print(proc.stderr)  # the steps and their times (shown with -s or -rA)

    # the venv and the source copy are gone, the outputs stay
    assert not (work / "venv").exists() and not (work / "src").exists()
    steps = dict(line.split("\t") for line in (work / "timings.tsv").read_text().splitlines())
    assert {f"lerobot_{c}_{n}" for c in ("eval", "rollout") for n in NAMES} <= set(steps), steps

    wheel = next((work / "dist").glob("pfd_gym-*.whl"))
    import zipfile

    names = set(zipfile.ZipFile(wheel).namelist())
    for name in NAMES:
        assert f"pfd_gym/assets/checkpoints/{name}/model.safetensors" in names

    imports = (work / "logs" / "check_imports.log").read_text()
    for module in ("pfd_gym", "lerobot_env_pfd_gym", "lerobot"):
        line = next(x for x in imports.splitlines() if x.startswith(module + " "))
        assert str(work / "venv") in line and str(ROOT) not in line, line

    run = work / "run"
    example = json.loads((run / "readme_example.json").read_text())
    assert example["max_score"] > 0 and example["score_trace"]

    from pfd_gym.data import columns
    from pfd_gym.data.score_dataset import open_dataset

    for name in NAMES:
        info = json.loads((run / f"eval_{name}" / "eval_info.json").read_text())
        pfd = info["monitor"]["overall"]["pfd"]
        assert pfd["threshold"] == 0.01
        assert pfd["num_failures"] + pfd["num_successes"] == (4 if name == "smolvla_mw4" else 1)  # mw4 or one task
        traces = json.loads((run / f"eval_{name}" / "monitor_traces.json").read_text())
        assert all(ep["monitors"]["pfd"]["score"] and ep["monitors"]["pfd"]["max_score"] > 0 for ep in traces["episodes"])

        root = run / f"rollout_{name}"
        record = json.loads((root / "pfd_rollout.json").read_text())
        (episode,) = record["episodes"]
        assert episode["frames"] == 6 and episode["score_trace"] and episode["max_score"] > 0
        ds = open_dataset(root, "local/rollout_mw")
        assert ds.num_episodes == 1 and ds.num_frames == 6
        assert set(columns.monitor_features("pfd")) <= set(ds.features), sorted(ds.features)
