#!/usr/bin/env bash
# Issue 16's measurements of the broad policy smolvla_mw10 (docs/policies.md, "The broad policy"), in
# the order they are needed, each resumable (pfd-eval-success resumes from its --json, pfd-bench from
# its shards): run it again until it has finished (e.g. once per working session):
#
#   setsid nohup bash scripts/bench_broad.sh > /dev/null 2>&1 < /dev/null &
#
# 1. success table on mw10 (20 episodes per task and shift) and on mw4 (13 per task, as smolvla_mw4's);
# 2. the full benchmark of smolvla_mw10 on the mw4 tasks: the same sets, seeds and shifts as the
#    smolvla_mw4 run of docs/benchmark.md, so the matched AUROCs compare policy against policy;
# 3. pfd-choose-sigma on it (docs/sigma.md), as for smolvla_mw4.
# Runs at the lowest priority (nice 19, also its session's autogroup). Log: $OUT/bench_broad.log.
# Settings (environment variables): OUT, BENCH_OUT, WORKERS, STAGES (e.g. "2").
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

BIN=${BIN:-.venv/bin}
OUT=${OUT:-$HOME/.cache/pfd_gym/broad}
BENCH_OUT=${BENCH_OUT:-$HOME/.cache/pfd_gym/bench/smolvla_mw10_on_mw4}
WORKERS=${WORKERS:-2}
STAGES=${STAGES:-"1 2 3"}
export HF_HUB_OFFLINE=1 OMP_WAIT_POLICY=PASSIVE
[ -w /proc/self/autogroup ] && echo 19 > /proc/self/autogroup 2>/dev/null || true
mkdir -p "$OUT"
exec 9> "$OUT/lock"
flock -n 9 || { echo "bench_broad.sh: another instance holds $OUT/lock" >&2; exit 1; }
log() { echo "[$(date -Is)] $*" >> "$OUT/bench_broad.log"; }
run() {
    log "$*"
    rc=0
    nice -n 19 "$@" >> "$OUT/bench_broad.log" 2>&1 || rc=$?
    log "exited with status $rc"
    [ "$rc" -eq 0 ] || exit "$rc"
}

case " $STAGES " in *" 1 "*)
    run "$BIN/pfd-eval-success" --policies smolvla_mw10 --suite mw10 --episodes 200 --workers "$WORKERS" \
        --json "$OUT/success_mw10.json"
    run "$BIN/pfd-eval-success" --policies smolvla_mw10 --suite mw4 --episodes 52 --workers "$WORKERS" \
        --json "$OUT/success_mw4.json"
;; esac
case " $STAGES " in *" 2 "*)
    run "$BIN/pfd-bench" --full --policies smolvla_mw10 --suites mw4 --out "$BENCH_OUT" --workers "$WORKERS"
;; esac
case " $STAGES " in *" 3 "*)
    run "$BIN/pfd-choose-sigma" --policy smolvla_mw10 --suite mw4 --grid 0.02,0.05,0.1,0.2,0.5,1,2,5 \
        --episodes 80 --workers "$WORKERS" --out "$OUT/sigma_rule"
;; esac
