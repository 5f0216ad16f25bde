#!/usr/bin/env bash
# The deep-ensemble reference: more policies trained exactly as a shipped one, with other seeds:
# POLICY=smolvla (default) as smolvla_mw4 (mw4 demonstrations, 9,000 steps at batch 32, lr 3e-4),
# POLICY=act as act_mw4 (the same demonstrations, 5,000 steps at batch 32, lr 1e-4, float16
# export); each its training.json's command. One command that records the mw4 demonstrations if they are
# missing, then trains (or resumes from its last checkpoint) each member in turn and exports
# it once its target step is reached. Safe to run again and again, e.g. once per working
# session in the background:
#
#   setsid nohup bash experiments/ensemble/train_members.sh > /dev/null 2>&1 < /dev/null &
#
# Runs at the lowest priority (nice 19 and its session's autogroup), 2 torch threads.
# Logs: $HOME_DIR/train.log and $HOME_DIR/record.log. Exports: $HOME_DIR/export/seed_<S>.
# A seed already shipped (pfd_gym/assets/ensemble/smolvla_mw4/seed_<S>/training.json) is skipped.
# Settings (environment variables): SEEDS (default "1001 1002 1003 1004"), DATA, HOME_DIR,
# SHIPPED, STEPS, SAVE_FREQ, PY, POLICY. The ACT members (about 23 MB each) are kept outside the
# package data, in assets/ensemble/act_mw4 at the repository's root.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."

PY=${PY:-.venv/bin/python}
DATA=${DATA:-$HOME/.cache/pfd_gym/datasets/mw4}
POLICY=${POLICY:-smolvla}
SEEDS=${SEEDS:-1001 1002 1003 1004}
case "$POLICY" in
    smolvla) HOME_DIR=${HOME_DIR:-$HOME/.cache/pfd_gym/train/ensemble_mw4}
             SHIPPED=${SHIPPED:-pfd_gym/assets/ensemble/smolvla_mw4}
             STEPS=${STEPS:-9000}; LR=3e-4; SAVE_FREQ=${SAVE_FREQ:-500}; EXTRA=() ;;
    act)     HOME_DIR=${HOME_DIR:-$HOME/.cache/pfd_gym/train/ensemble_act_mw4}
             SHIPPED=${SHIPPED:-assets/ensemble/act_mw4}
             STEPS=${STEPS:-5000}; LR=1e-4; SAVE_FREQ=${SAVE_FREQ:-250}; EXTRA=(--weights-dtype float16) ;;
    *) echo "POLICY must be smolvla or act, not $POLICY" >&2; exit 2 ;;
esac

source experiments/background.sh
background_start "$HOME_DIR/lock" "$HOME_DIR/train.log"

# the members still to train: neither shipped nor exported under HOME_DIR
todo=()
for seed in $SEEDS; do
    if [ -f "$SHIPPED/seed_$seed/training.json" ]; then
        log "seed $seed: shipped in $SHIPPED, skipped"
    elif [ ! -f "$HOME_DIR/export/seed_$seed/training.json" ]; then
        todo+=("$seed")
    fi
done
if [ ${#todo[@]} -eq 0 ]; then
    log "every member of '$SEEDS' is shipped or exported"
    exit 0
fi

# 1. the shipped member's demonstrations (pfd-record writes meta/pfd_gym_record.json when done)
if [ ! -f "$DATA/meta/pfd_gym_record.json" ]; then
    log "recording $DATA (mw4, 200 episodes per task)"
    nice -n 19 "$PY" -m pfd_gym.data.record --suite mw4 --episodes-per-task 200 \
        --root "$DATA" --overwrite >> "$HOME_DIR/record.log" 2>&1
fi

# 2. each member: resume when its run has a checkpoint, else start afresh; export when done
for seed in "${todo[@]}"; do
    run=$HOME_DIR/run/seed_$seed
    export_dir=$HOME_DIR/export/seed_$seed
    step=0
    if [ -f "$run/checkpoints/last/training_state/training_step.json" ]; then
        step=$("$PY" -c 'import json,sys; print(json.load(open(sys.argv[1]))["step"])' \
            "$run/checkpoints/last/training_state/training_step.json")
    fi
    if [ "$step" -ge "$STEPS" ]; then
        args=("$POLICY" --output-dir "$run" --export-only)
    elif [ "$step" -gt 0 ]; then
        args=("$POLICY" --output-dir "$run" --resume --steps "$STEPS" --save-freq "$SAVE_FREQ")
    else
        [ -d "$run" ] && rm -rf -- "$run"
        mkdir -p "$(dirname "$run")"
        args=("$POLICY" --dataset "$DATA" --output-dir "$run" --steps "$STEPS" --lr "$LR" --batch-size 32
              --num-workers 1 --save-freq "$SAVE_FREQ" --log-freq 200 --seed "$seed")
    fi
    [ "$step" -ge "$STEPS" ] || args+=(--threads 2)
    args+=(--export "$export_dir" "${EXTRA[@]}")
    log "seed $seed from step $step: pfd-train ${args[*]}"
    rc=0
    nice -n 19 "$PY" -m pfd_gym.policies.train "${args[@]}" >> "$HOME_DIR/train.log" 2>&1 || rc=$?
    log "seed $seed: pfd-train exited with status $rc"
    [ "$rc" -eq 0 ] || exit $rc
done
log "every member of '$SEEDS' is exported under $HOME_DIR/export"
