#!/usr/bin/env bash
# A non-editable install, used from outside the repository (tests/test_wheel_install.py runs this, slow).
#
#   bash scripts/wheel_check.sh            # work folder: a new mktemp -d, removed at the end if all passed
#   WHEEL_CHECK_DIR=/tmp/wc bash scripts/wheel_check.sh
#   WHEEL_CHECK_KEEP=1 ...                 # keep the fresh venv (about 6 GB) and the source copy
#
# 1. builds the two wheels (pfd-gym and lerobot_env_pfd_gym) from a copy of the files git sees in this
#    checkout (tracked and untracked-not-ignored, as the working tree has them now), with pip wheel
#    --no-deps --no-build-isolation on the repository's .venv (its setuptools);
# 2. checks that the pfd-gym wheel holds the shipped checkpoints and backbones;
# 3. creates a fresh venv and installs lerobot[smolvla,dataset]==0.6.1 into it from the package index
#    (the "existing lerobot 0.6.1 environment" of the README's install section). pip's own index and
#    config: here torch, lerobot and most of the rest come from PyPI, about 3 GB, 2.5-4 min (measured);
#    nothing is taken from the repository's .venv, so no editable pfd-gym can leak in;
# 4. installs the two wheels into it, with their dependencies, and says which packages that added or
#    changed (lerobot itself must stay 0.6.1);
# 5. checks that pfd_gym, lerobot_env_pfd_gym and lerobot import from the fresh venv's site-packages,
#    that the repository is on no sys.path, that the console scripts are the venv's and that pfd-* --help run;
# 6-8. from a folder outside the repository (cwd), with PYTHONPATH unset, HF_HUB_OFFLINE=1 and an
#    empty HF_HOME: the README's Python wrapper example as printed; the README's lerobot-eval and
#    lerobot-rollout commands with every flag as printed but one short episode (6 steps), outputs in
#    the work folder and a fixed threshold instead of the calibration record (as tests/test_docs.py
#    runs them from the repository root; the commands are taken from the README by its helpers);
#    then both commands again with --policy.path=act_mw4 and smolvla_mw10 (one task, drawer-open-v3);
#    after each, the monitor's outputs are checked for scores.
#
# Any failure stops the script with the tail of that step's log and a non-zero exit status. The
# outputs stay under $WHEEL_CHECK_DIR/run, the logs under logs/, the step times in timings.tsv.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
REPO_PY="$ROOT/${PFD_VENV:-.venv}/bin/python"
[ -x "$REPO_PY" ] || { echo "wheel_check: $REPO_PY not found; run bash scripts/bootstrap.sh first" >&2; exit 1; }

if [ -n "${WHEEL_CHECK_DIR:-}" ]; then
  mkdir -p "$WHEEL_CHECK_DIR"; WORK="$(cd "$WHEEL_CHECK_DIR" && pwd)"; REMOVE_WORK=0
else
  WORK="$(mktemp -d -t pfd_wheel_check.XXXXXX)"; REMOVE_WORK=1
fi
case "$WORK/" in "$ROOT"/*) echo "wheel_check: the work folder $WORK is inside the repository" >&2; exit 1 ;; esac
SRC="$WORK/src" DIST="$WORK/dist" VENV="$WORK/venv" RUN="$WORK/run" LOGS="$WORK/logs" CMDS="$WORK/commands"
rm -rf "$SRC" "$DIST" "$VENV" "$RUN" "$LOGS" "$CMDS"
mkdir -p "$DIST" "$RUN" "$LOGS" "$CMDS"
: > "$WORK/timings.tsv"
echo "wheel_check: work folder $WORK" >&2

# step NAME COMMAND...: runs COMMAND with its output in logs/NAME.log; on failure, the log's tail and exit
step() {
  local name="$1"; shift
  local log="$LOGS/$name.log" start end
  start=$(date +%s.%N)
  echo "== $name" >&2
  # not under `if`: there bash ignores set -e inside the step's functions; the subshell keeps it on
  set +e
  (set -e; "$@") > "$log" 2>&1
  local rc=$?
  set -e
  if [ "$rc" != 0 ]; then
    echo "wheel_check: step '$name' FAILED (exit status $rc); the end of $log:" >&2
    tail -n 60 "$log" >&2
    exit 1
  fi
  end=$(date +%s.%N)
  local took; took=$(awk -v a="$start" -v b="$end" 'BEGIN { printf "%.1f", b - a }')
  printf '%s\t%s\n' "$name" "$took" >> "$WORK/timings.tsv"
  echo "   ok ($took s)" >&2
}

# --- 1. the wheels -----------------------------------------------------------------------------------
copy_sources() {
  cd "$ROOT"
  git ls-files -z -co --exclude-standard | while IFS= read -r -d '' f; do
    if [ -f "$f" ]; then printf '%s\0' "$f"; fi  # a file deleted in the working tree is still listed by -c
  done | tar --null -T - -cf - | (mkdir -p "$SRC" && cd "$SRC" && tar xf -)
}
build_wheels() {
  "$REPO_PY" -m pip wheel --no-deps --no-build-isolation "$SRC" "$SRC/lerobot_plugin" -w "$DIST"
}
step copy_sources copy_sources
step build_wheels build_wheels
PFD_WHEEL="$(ls "$DIST"/pfd_gym-*.whl)" PLUGIN_WHEEL="$(ls "$DIST"/lerobot_env_pfd_gym-*.whl)"

# --- 2. what the pfd-gym wheel holds -------------------------------------------------------------------
check_wheel() {
  "$REPO_PY" - "$PFD_WHEEL" "$ROOT" <<'EOF'
import sys, zipfile
from pathlib import Path

wheel, root = Path(sys.argv[1]), Path(sys.argv[2])
names = set(zipfile.ZipFile(wheel).namelist())
# every file of pfd_gym/assets that git sees must be in the wheel
import subprocess
tracked = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "pfd_gym/assets"], cwd=root,
                         capture_output=True, text=True, check=True).stdout.split()
missing = [f for f in tracked if (root / f).is_file() and f not in names]
assert not missing, f"not in {wheel.name}: {missing}"
for name in ("smolvla_mw4", "act_mw4", "smolvla_mw10"):
    for f in ("config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"):
        assert f"pfd_gym/assets/checkpoints/{name}/{f}" in names, (name, f)
for backbone in ("tiny_smolvlm", "smolvlm_256x8"):
    assert f"pfd_gym/assets/{backbone}/config.json" in names, backbone
info = zipfile.ZipFile(wheel).infolist()
ckpt = sum(i.file_size for i in info if i.filename.startswith("pfd_gym/assets/checkpoints/"))
print(f"{wheel.name}: {wheel.stat().st_size / 1e6:.1f} MB compressed, {len(names)} files; "
      f"checkpoints {ckpt / 1e6:.1f} MB uncompressed; all {len(tracked)} asset files present")
EOF
}
step check_wheel check_wheel
cat "$LOGS/check_wheel.log" >&2

# --- 3, 4. a fresh venv with lerobot 0.6.1, then the wheels ------------------------------------------
BASE_PY="$("$REPO_PY" -c 'import sys; print(sys._base_executable)')"
VPY="$VENV/bin/python"
install_lerobot() {
  "$BASE_PY" -m venv "$VENV"
  "$VPY" -m pip install --upgrade pip
  "$VPY" -m pip install "lerobot[smolvla,dataset]==0.6.1"
  "$VPY" -m pip freeze > "$WORK/freeze_lerobot.txt"
}
install_wheels() {
  "$VPY" -m pip install "$PFD_WHEEL" "$PLUGIN_WHEEL"
  "$VPY" -m pip freeze > "$WORK/freeze_all.txt"
  "$VPY" -m pip check
  "$VPY" - "$WORK/freeze_lerobot.txt" "$WORK/freeze_all.txt" <<'EOF'
import sys

def read(path):
    out = {}
    for line in open(path):
        if "==" in line:
            name, version = line.strip().split("==", 1)
            out[name.lower()] = version
        elif " @ " in line:
            name, url = line.strip().split(" @ ", 1)
            out[name.lower()] = url.rsplit("/", 1)[-1].split("#")[0]
    return out

before, after = read(sys.argv[1]), read(sys.argv[2])
changed = {k: (before[k], after.get(k)) for k in before if after.get(k) != before[k]}
added = sorted(f"{k}=={after[k]}" for k in after if k not in before)
print("the wheels added:", ", ".join(added))
print("the wheels changed in the lerobot environment:", changed or "nothing")
assert after.get("lerobot") == "0.6.1", after.get("lerobot")
EOF
}
step install_lerobot install_lerobot
step install_wheels install_wheels
grep -E "^the wheels" "$LOGS/install_wheels.log" >&2

# --- the environment every later step runs in: outside the repository, nothing of it on any path ------
clean_path=""
IFS=: read -r -a path_entries <<< "$PATH"
for p in "${path_entries[@]}"; do
  case "$p" in "$ROOT"|"$ROOT"/*) continue ;; esac
  clean_path="${clean_path:+$clean_path:}$p"
done
outside() {
  (cd "$RUN" && env -u PYTHONPATH -u PYTHONHOME -u PYTHONSTARTUP -u PYTHONSAFEPATH \
     PATH="$VENV/bin:$clean_path" VIRTUAL_ENV="$VENV" HF_HUB_OFFLINE=1 \
     HF_HOME="$WORK/hf_home" HF_LEROBOT_HOME="$WORK/hf_lerobot" "$@")
}

# --- 5. imports and console scripts -------------------------------------------------------------------
check_imports() {
  outside python - "$ROOT" "$VENV" <<'EOF'
import sys
from pathlib import Path

root, venv = Path(sys.argv[1]).resolve(), Path(sys.argv[2]).resolve()
on_path = [p for p in sys.path if p and Path(p).resolve().is_relative_to(root)]
assert not on_path, f"the repository is on sys.path: {on_path}"
assert not Path.cwd().resolve().is_relative_to(root), Path.cwd()
import lerobot, lerobot_env_pfd_gym, pfd_gym
from importlib.metadata import distribution, version

site = venv / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"
for module in (pfd_gym, lerobot_env_pfd_gym, lerobot):
    print(module.__name__, module.__file__)
    assert Path(module.__file__).resolve().is_relative_to(site), module.__file__
for dist in ("pfd-gym", "lerobot_env_pfd_gym"):
    d = distribution(dist)
    assert d.read_text("direct_url.json") is None or '"editable": true' not in d.read_text("direct_url.json"), dist
assert version("lerobot") == "0.6.1", version("lerobot")
from pfd_gym.policies.checkpoints import CHECKPOINTS_DIR, list_reference_policies

assert CHECKPOINTS_DIR.resolve().is_relative_to(site), CHECKPOINTS_DIR
assert {"smolvla_mw4", "act_mw4", "smolvla_mw10"} <= set(list_reference_policies()), list_reference_policies()
print("shipped checkpoints:", list_reference_policies(), "in", CHECKPOINTS_DIR)
EOF
  local s
  for s in lerobot-eval lerobot-rollout pfd-demo pfd-record pfd-collect pfd-score-dataset pfd-train \
           pfd-eval-success pfd-bench pfd-choose-sigma pfd-handover-value; do
    [ -x "$VENV/bin/$s" ] || { echo "missing console script $VENV/bin/$s"; return 1; }
    [ "$(outside bash -c 'command -v "$0"' "$s")" = "$VENV/bin/$s" ] || { echo "$s is not the venv's"; return 1; }
  done
  # each of pfd-gym's commands starts (pfd-handover-value is left out: deprecated, it runs a study of the
  # repository's experiments/ and says so when that folder is not there, as in this install)
  for s in pfd-demo pfd-record pfd-collect pfd-score-dataset pfd-train pfd-eval-success pfd-bench pfd-choose-sigma; do
    outside "$s" --help > /dev/null || { echo "$s --help failed"; return 1; }
  done
  echo "console scripts found in $VENV/bin; pfd-* --help ran"
}
step check_imports check_imports

# --- the README's examples, taken from it by tests/test_docs.py's helpers (the repository's .venv) ------
write_commands() {
  (cd "$ROOT" && HF_HUB_OFFLINE=1 PYTHONPATH="$ROOT/tests" "$REPO_PY" - "$RUN" "$CMDS" <<'EOF'
import sys
from pathlib import Path

from test_docs import _readme_blocks, _readme_lerobot_commands, _shortened

run, out = Path(sys.argv[1]), Path(sys.argv[2])
python = _readme_blocks("python")
assert len(python) == 1 and "PFDMonitorWrapper" in python[0]
# the example as printed, then one line that keeps its result for the checks
(out / "readme_example.py").write_text(python[0] + (
    "\nimport json\n"
    "json.dump({k: info['pfd_episode'][k] for k in ('max_score', 'first_alarm', 'score_trace')},"
    " open('readme_example.json', 'w'))\n"))
commands = _readme_lerobot_commands()
runs = {
    # label: (policy path or None for the README's own, extra overrides)
    "smolvla_mw4": (None, {}),
    "act_mw4": ("act_mw4", {"--env.task": "drawer-open-v3"}),
    "smolvla_mw10": ("smolvla_mw10", {"--env.task": "drawer-open-v3"}),
}
for label, (policy, extra) in runs.items():
    path = {"--policy.path": policy} if policy else {}
    evaluate = _shortened(commands["lerobot-eval"], {
        **path, **extra, "--eval.n_episodes": "1", "--eval.batch_size": "1", "--env.episode_length": "6",
        "--output_dir": str(run / f"eval_{label}"), "--monitor.threshold": "0.01"}, drop=("--monitor.calibration",))
    rollout = _shortened(commands["lerobot-rollout"], {
        **path, "--dataset.num_episodes": "1", "--robot.episode_length": "6",
        "--dataset.root": str(run / f"rollout_{label}"), "--robot.calibration_dir": str(run / "calibration")})
    for name, args in ((f"eval_{label}", evaluate), (f"rollout_{label}", rollout)):
        (out / f"{name}.args").write_bytes(b"\0".join(a.encode() for a in args) + b"\0")
        print(name, " ".join(args))
EOF
  )
}
step write_commands write_commands

# --- 6. the README's wrapper example ------------------------------------------------------------------
readme_example() {
  cp "$CMDS/readme_example.py" "$RUN/readme_example.py"
  outside python readme_example.py
  outside python -c "
import json; r = json.load(open('readme_example.json')); print(r)
assert r['max_score'] > 0 and r['score_trace'], r"
}
step readme_example readme_example

# --- 7, 8. lerobot-eval and lerobot-rollout ---------------------------------------------------------------
run_args() {  # run_args FILE: the NUL-separated command line in FILE, outside the repository
  local -a args
  mapfile -d '' -t args < "$1"
  printf '%q ' "${args[@]}"; echo
  outside "${args[@]}"
}
check_eval() {
  outside python - "$1" <<'EOF'
import json, sys
from pathlib import Path

out = Path(sys.argv[1])
info = json.loads((out / "eval_info.json").read_text())
pfd = info["monitor"]["overall"]["pfd"]
assert pfd["threshold"] == 0.01 and pfd["num_failures"] + pfd["num_successes"] >= 1, pfd
traces = json.loads((out / "monitor_traces.json").read_text())
scores = [ep["monitors"]["pfd"]["max_score"] for ep in traces["episodes"]]
assert scores and all(s is not None and s > 0 for s in scores), scores
print(out.name, "episodes", len(scores), "U_max", scores)
EOF
}
check_rollout() {
  outside python - "$1" <<'EOF'
import json, sys
from pathlib import Path

out = Path(sys.argv[1])
record = json.loads((out / "pfd_rollout.json").read_text())
assert len(record["episodes"]) == 1, record["episodes"]
episode = record["episodes"][0]
assert episode["frames"] == 6 and episode["score_trace"] and episode["max_score"] > 0, episode
assert (out / "meta" / "info.json").is_file() and any((out / "data").rglob("*.parquet"))
print(out.name, "frames", episode["frames"], "scores", episode["score_trace"], "end", episode["end_reason"])
EOF
}
for label in smolvla_mw4 act_mw4 smolvla_mw10; do
  step "lerobot_eval_$label" run_args "$CMDS/eval_$label.args"
  step "check_eval_$label" check_eval "$RUN/eval_$label"
  # (a short name for lerobot-rollout's --policy.path needs the plugin's rewrite of it, checkpoints.py)
  step "lerobot_rollout_$label" run_args "$CMDS/rollout_$label.args"
  step "check_rollout_$label" check_rollout "$RUN/rollout_$label"
done

echo "wheel_check: all steps passed; outputs in $RUN" >&2
column -t -s $'\t' "$WORK/timings.tsv" >&2 || cat "$WORK/timings.tsv" >&2
if [ "${WHEEL_CHECK_KEEP:-0}" != 1 ]; then
  rm -rf "$VENV" "$SRC"
  [ "$REMOVE_WORK" = 1 ] && rm -rf "$WORK"
fi
exit 0
