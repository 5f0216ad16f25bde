#!/usr/bin/env bash
# The ablations of PFD on the full benchmark's recordings (docs/results/aggregation_activation_noise.md): one
# pfd-bench run per stage, each adding one question to the previous ones in the same --out, so a
# stage scores only its new shards and the last one's results.md holds every table. Every shard is
# a file, so the script resumes where it stopped: run it again (e.g. once per working session):
#
#   setsid nohup bash experiments/ablations/bench_ablations.sh > /dev/null 2>&1 < /dev/null &
#
# The first run starts from a copy of the full run's directory (its shards hard-linked), $FULL (made by
# `pfd-bench --full --sigma $SIGMA --workers 2 --out $FULL`), so the recordings and the main tables' scores are
# reused and $FULL itself is left as it is.
# Runs at the lowest priority (nice 19, also its session's autogroup).
# Log: $OUT.log. Settings (environment variables): FULL, OUT, WORKERS, STAGES (e.g. "1 2"), SIGMA (the
# main tables' sigma; default the presets of the full run's day, 0.1 / 0.05, at which stage 1 was measured).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."

BENCH=${BENCH:-.venv/bin/pfd-bench}
FULL=${FULL:-$HOME/.cache/pfd_gym/bench/full_v4}
OUT=${OUT:-$HOME/.cache/pfd_gym/bench/ablations}
WORKERS=${WORKERS:-2}
STAGES=${STAGES:-"1 2 3 4 5"}
SIGMA=${SIGMA:-smolvla_mw4=0.1,act_mw4=0.05}
source experiments/background.sh
background_start "$OUT.lock" "$OUT.log"

if [ ! -d "$OUT" ]; then
    [ -f "$FULL/results.json" ] || { echo "no full run in $FULL: run pfd-bench --full --sigma $SIGMA --out $FULL first" >&2; exit 1; }
    log "copying $FULL to $OUT (the shards as hard links: pfd-bench replaces a shard, never writes into one)"
    mkdir -p "$OUT.tmp"
    for entry in "$FULL"/*; do
        if [ -d "$entry" ]; then cp -al "$entry" "$OUT.tmp/"; else cp "$entry" "$OUT.tmp/"; fi
    done
    mv "$OUT.tmp" "$OUT"
fi

# the rule-free sigma grid of each policy type holds what pfd-choose-sigma picks (0.2 SmolVLA, 0.1 ACT)
stage_args=(
    "--aggregate-ablation padded_mean,mean,max --methods pfd,sampling,ace,pca_kmeans,rnd,activation_noise"
    "--reduce-ablation mean,normalized,position"
    "--target-ablation preset,expert,vision,decoder,all"
    "--sigma-sensitivity"
    "--k-ablation 2,3,4,5,6,7,8"
)
args=()
for stage in 1 2 3 4 5; do
    # shellcheck disable=SC2206
    args+=(${stage_args[$((stage - 1))]})
    case " $STAGES " in *" $stage "*) ;; *) continue ;; esac
    log "stage $stage: pfd-bench --full --sigma $SIGMA --out $OUT --workers $WORKERS ${args[*]}"
    rc=0
    nice -n 19 "$BENCH" --full --sigma "$SIGMA" --out "$OUT" --workers "$WORKERS" "${args[@]}" >> "$OUT.log" 2>&1 || rc=$?
    log "stage $stage exited with status $rc"
    [ "$rc" -eq 0 ] || exit "$rc"
done
