"""`lerobot-eval --monitor` on an env type lerobot itself registers: its own Meta-World (`--env.type=metaworld`).

lerobot's env renders `pixels/top` at 480 px and gives `agent_pos` (4 numbers), mapped to the
`observation.image` / `observation.state` a shipped policy reads (its SmolVLA resizes the image), so
`smolvla_mw4` runs on it as lerobot's own evaluation runs it. lerobot's env ignores
`--env.episode_length` (500 steps, its MT1 limit), and its vector env autoresets NEXT_STEP, so an alarm
cannot end its episodes (refused with what to do). The commands run from a directory outside the
repository, with the shipped short name.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

LEROBOT_EVAL = str(Path(sys.executable).parent / "lerobot-eval")


def run_eval(tmp_path, *extra):
    out = tmp_path / "eval"
    cmd = [LEROBOT_EVAL, "--env.type=metaworld", "--env.task=drawer-open-v3", "--policy.path=smolvla_mw4",
           "--policy.device=cpu", "--eval.n_episodes=1", "--eval.batch_size=1", f"--output_dir={out}",
           "--monitor", "pfd", *extra]
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_LEROBOT_HOME=str(tmp_path / "hf_lerobot"))
    env.pop("PYTHONPATH", None)
    return subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, env=env, timeout=1500), out


@pytest.mark.slow
def test_lerobot_eval_on_lerobots_own_metaworld_env_writes_the_monitor_report(tmp_path):
    proc, out = run_eval(tmp_path, "--monitor.threshold=0")
    assert proc.returncode == 0, proc.stderr[-4000:]
    info = json.loads((out / "eval_info.json").read_text())
    section = info["monitor"]["overall"]["pfd"]
    assert section["num_failures"] + section["num_successes"] == 1
    (episode,) = json.loads((out / "monitor_traces.json").read_text())["episodes"]
    pfd = episode["monitors"]["pfd"]
    assert episode["task_group"] == "drawer-open-v3" and len(pfd["raw"]) >= 1 and min(pfd["raw"]) > 0
    assert pfd["first_alarm"] == 1  # every u > 0 crosses threshold 0 at the first inference
    assert (out / "monitor_scores.png").is_file()
    assert "Traceback" not in proc.stderr


@pytest.mark.slow
def test_terminate_on_alarm_on_an_env_that_autoresets_next_step_is_refused_with_what_to_do(tmp_path):
    proc, _ = run_eval(tmp_path, "--monitor.threshold=0", "--monitor.terminate_on_alarm=true")
    assert proc.returncode != 0
    assert "--monitor.terminate_on_alarm needs an env type whose vector env autoresets SAME_STEP" in proc.stderr
    assert "Run without --monitor.terminate_on_alarm" in proc.stderr
