#!/usr/bin/env bash
# The broad reference SmolVLA (docs/policies.md, "The broad policy"): one command that
# records the mw10 demonstrations if they are missing, then starts the training, or
# resumes it from its last checkpoint when one exists, and exports the checkpoint once
# the target step is reached. Safe to run again and again (e.g. once per working
# session, in the background):
#
#   setsid nohup bash experiments/broad_policy/train_broad.sh > /dev/null 2>&1 < /dev/null &
#
# Runs at the lowest priority (nice 19, also its session's autogroup) with 2 torch threads and
# OMP_WAIT_POLICY=PASSIVE.
# Logs: $HOME_DIR/train.log (training, appended per segment) and $HOME_DIR/record.log.
# Settings (environment variables, defaults below): DATA, HOME_DIR, STEPS, SAVE_FREQ,
# EPISODES, PY.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."

PY=${PY:-.venv/bin/python}
DATA=${DATA:-$HOME/.cache/pfd_gym/datasets/mw10}
HOME_DIR=${HOME_DIR:-$HOME/.cache/pfd_gym/train/smolvla_mw10}
RUN=$HOME_DIR/run            # lerobot's output dir: checkpoints/, pfd_gym_training.json
EXPORT=${EXPORT:-$HOME_DIR/export}
STEPS=${STEPS:-20000}        # the target; a resumed segment continues to it
SAVE_FREQ=${SAVE_FREQ:-100}  # a checkpoint every few minutes
EPISODES=${EPISODES:-150}    # demonstrations per task

source experiments/background.sh
background_start "$HOME_DIR/lock" "$HOME_DIR/train.log"

# 1. demonstrations (pfd-record writes meta/pfd_gym_record.json only when it is done)
if [ ! -f "$DATA/meta/pfd_gym_record.json" ]; then
    log "recording $DATA ($EPISODES episodes per task)"
    nice -n 19 "$PY" -m pfd_gym.data.record --suite mw10 --episodes-per-task "$EPISODES" \
        --root "$DATA" --overwrite >> "$HOME_DIR/record.log" 2>&1
fi

# 2. train: resume when the run has a checkpoint, else start afresh
step=0
if [ -f "$RUN/checkpoints/last/training_state/training_step.json" ]; then
    step=$("$PY" -c 'import json,sys; print(json.load(open(sys.argv[1]))["step"])' \
        "$RUN/checkpoints/last/training_state/training_step.json")
fi
if [ "$step" -ge "$STEPS" ]; then
    log "the run is at step $step >= $STEPS: export only"
    "$PY" -m pfd_gym.policies.train smolvla --output-dir "$RUN" --export-only --export "$EXPORT" \
        --weights-dtype float16 >> "$HOME_DIR/train.log" 2>&1
    exit 0
fi
if [ "$step" -gt 0 ]; then
    args=(smolvla --output-dir "$RUN" --resume --steps "$STEPS" --save-freq "$SAVE_FREQ")
else
    # a run directory without a checkpoint holds nothing to resume (lerobot wants a new one)
    [ -d "$RUN" ] && rm -rf -- "$RUN"
    args=(smolvla --vlm smolvlm_256x8 --dataset "$DATA" --output-dir "$RUN" --steps "$STEPS"
          --save-freq "$SAVE_FREQ" --lr 3e-4 --batch-size 32 --num-workers 1 --log-freq 100)
fi
args+=(--threads 2 --export "$EXPORT" --weights-dtype float16)
log "from step $step: pfd-train ${args[*]}"
rc=0
nice -n 19 "$PY" -m pfd_gym.policies.train "${args[@]}" >> "$HOME_DIR/train.log" 2>&1 || rc=$?
log "pfd-train exited with status $rc"
exit $rc
