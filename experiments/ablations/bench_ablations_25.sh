#!/usr/bin/env bash
# The ablations of PFD on the first 25 evaluation seeds per task and shift
# (docs/results/ablations_25.md): the full configuration's sets (same pool, reference and calibration rollouts,
# seeds and strengths) with a quarter of its evaluation rollouts and PFD only, so that recording and
# every stage fit in one working session on 2 cores. Stage 0 records and scores the sigma sensitivity
# (the main tables at the rule's sigma, --sigma rule); each later stage adds one question to the ones
# before in the same --out, so it scores only its new shards, and its results.json is copied to
# $OUT.stage<N>.json. Resumable: run it again and finished shards are reused.
#
#   setsid nohup bash experiments/ablations/bench_ablations_25.sh > /dev/null 2>&1 < /dev/null &
#
# Log: $OUT.log. Settings (environment variables): OUT, WORKERS, STAGES (e.g. "0 1"), GRID (the
# sensitivity's sigmas, default 0.05,0.1,0.2; the docs' wider curve: GRID=0.02,0.05,0.1,0.2,0.5), and CUMULATIVE
# (default 1; 0: a stage adds only its own question to stage 0's, so that on a machine without the
# earlier stages' shards, e.g. STAGES="0 4" CUMULATIVE=0, it does not re-score them; its results.json
# then holds stage 0's tables and its own).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."

BENCH=${BENCH:-.venv/bin/pfd-bench}
OUT=${OUT:-$HOME/.cache/pfd_gym/bench/sigma_sens}
WORKERS=${WORKERS:-2}
STAGES=${STAGES:-"0 1 2 3 4"}
GRID=${GRID:-0.05,0.1,0.2}
source experiments/background.sh
background_start "$OUT.lock" "$OUT.log"

base=(--full --methods pfd --eval-per-task 25 --sigma-sensitivity --sigma-grid "$GRID")
stage_args=(
    ""                                                      # 0: the sigma sensitivity
    "--sigma-sweep smolvla_mw4,act_mw4"                     # 1: the paper's rule's sweep, time-budget labels
    "--k-ablation 2,3,4,5,6,7,8"                            # 2: K
    "--target-ablation preset,expert,vision,decoder,all"    # 3: where to perturb
    "--reduce-ablation mean,normalized,position --aggregate-ablation padded_mean,mean,max"  # 4: reductions and aggregations
)
args=()
for stage in 0 1 2 3 4; do
    [ "${CUMULATIVE:-1}" = 1 ] || args=()
    # shellcheck disable=SC2206
    args+=(${stage_args[$stage]})
    case " $STAGES " in *" $stage "*) ;; *) continue ;; esac
    log "stage $stage: pfd-bench ${base[*]} ${args[*]} --workers $WORKERS --out $OUT"
    rc=0
    start=$(date +%s)
    nice -n 19 "$BENCH" "${base[@]}" "${args[@]}" --workers "$WORKERS" --out "$OUT" >> "$OUT.log" 2>&1 || rc=$?
    log "stage $stage exited with status $rc after $(( $(date +%s) - start )) s"
    [ "$rc" -eq 0 ] || exit "$rc"
    cp "$OUT/results.json" "$OUT.stage$stage.json"
done
