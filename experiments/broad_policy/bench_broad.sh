#!/usr/bin/env bash
# The measurements of the broad policy smolvla_mw10 (docs/policies.md, "The broad policy";
# docs/results/broad_policy.md), cheapest answer first, each stage
# resumable (pfd-bench reuses its shards, pfd-eval-success resumes from its --json): run it again
# until it has finished (e.g. once per working session):
#
#   setsid nohup bash experiments/broad_policy/bench_broad.sh > /dev/null 2>&1 < /dev/null &
#
# 1. the length-controlled benchmark of smolvla_mw10 on the mw4 tasks, the sets and seeds of
#    smolvla_mw4's full run (its first 50 evaluation seeds per task and shift), PFD and the two
#    embedding baselines (one policy pass each; Sampling and ACE cost K passes like PFD);
# 2. the success table on mw10 (10 episodes per task and shift);
# 3. the same benchmark with Sampling and ACE added (reuses stage 1's recordings and scores);
# 4. all 100 evaluation seeds per task, every method (smolvla_mw4's set sizes);
# 5. pfd-choose-sigma on it (docs/sigma.md), as for smolvla_mw4;
# 6. issue 24's measurement: stage 1's sets, methods and sigma with the baseline-relative scores
#    (every variant of the full configuration) and the deployment mix, in its own output directory
#    (the reference sets' baselines and the mix's tables; docs/results/baseline_relative.md);
# 7. the same with every method (Sampling and ACE added), on 50 and then on 100 evaluation seeds per task;
# 8. stage 7's first step under --fixed-length (every episode runs to the time limit), with the CUSUM variant
#    (PFD and the embedding baselines first, then Sampling and ACE added).
# Measured on the 2 cores with nothing beside it (docs/results/broad_policy.md): stage 1 took 1 h 26 min.
# Runs at the lowest priority (nice 19, also its session's autogroup). Log: $OUT/bench_broad.log.
# Settings (environment variables): OUT, BENCH_OUT, RELATIVE_OUT, FIXED_OUT, WORKERS, STAGES (e.g. "2 3").
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."

BIN=${BIN:-.venv/bin}
OUT=${OUT:-$HOME/.cache/pfd_gym/broad}
BENCH_OUT=${BENCH_OUT:-$HOME/.cache/pfd_gym/bench/smolvla_mw10_on_mw4}
RELATIVE_OUT=${RELATIVE_OUT:-$HOME/.cache/pfd_gym/bench/smolvla_mw10_relative}
FIXED_OUT=${FIXED_OUT:-$HOME/.cache/pfd_gym/bench/smolvla_mw10_fixed}
WORKERS=${WORKERS:-2}
STAGES=${STAGES:-"1 2 3 4 5"}
source experiments/background.sh
background_start "$OUT/lock" "$OUT/bench_broad.log"
run() {
    log "$*"
    rc=0
    nice -n 19 "$@" >> "$OUT/bench_broad.log" 2>&1 || rc=$?
    log "exited with status $rc"
    [ "$rc" -eq 0 ] || exit "$rc"
}

# sigma 0.1: the SmolVLA preset when these stages were measured (docs/results/broad_policy.md); the preset is now 0.2
BENCH=("$BIN/pfd-bench" --full --policies smolvla_mw10 --suites mw4 --sigma 0.1 --out "$BENCH_OUT" --workers "$WORKERS")
case " $STAGES " in *" 1 "*)
    run "${BENCH[@]}" --eval-per-task 50 --methods pfd,pca_kmeans,rnd
;; esac
case " $STAGES " in *" 2 "*)
    run "$BIN/pfd-eval-success" --policies smolvla_mw10 --suite mw10 --episodes 100 --workers "$WORKERS" \
        --json "$OUT/success_mw10.json"
;; esac
case " $STAGES " in *" 3 "*)
    run "${BENCH[@]}" --eval-per-task 50
;; esac
case " $STAGES " in *" 4 "*)
    run "${BENCH[@]}"
;; esac
case " $STAGES " in *" 5 "*)
    run "$BIN/pfd-choose-sigma" --policy smolvla_mw10 --suite mw4 --grid 0.02,0.05,0.1,0.2,0.5,1,2,5 \
        --episodes 80 --workers "$WORKERS" --out "$OUT/sigma_rule"
;; esac
case " $STAGES " in *" 6 "*)
    run "$BIN/pfd-bench" --full --policies smolvla_mw10 --suites mw4 --sigma 0.1 --out "$RELATIVE_OUT" \
        --workers "$WORKERS" --eval-per-task 50 --methods pfd,pca_kmeans,rnd
;; esac
case " $STAGES " in *" 7 "*)
    # issue 24's point 4 on this policy: every method, first on stage 6's 50 seeds (reusing its shards),
    # then on all 100 evaluation seeds per task (smolvla_mw4's set sizes), the main variant only (at 100
    # seeds also its sum over the episode, CUSUM, as measured on 2026-12-25)
    for n in 50 100; do
        variants=index:log_ratio:running_mean
        [ "$n" = 100 ] && variants="$variants,index:log_ratio:cusum"
        run "$BIN/pfd-bench" --full --policies smolvla_mw10 --suites mw4 --sigma 0.1 --out "$RELATIVE_OUT" \
            --workers "$WORKERS" --eval-per-task "$n" --methods pfd,sampling,ace,pca_kmeans,rnd \
            --baseline-variants "$variants"
    done
;; esac
case " $STAGES " in *" 8 "*)
    # in two steps on one output directory, as smolvla_mw4's fixed-length run: PFD and the embedding
    # baselines first (one policy pass each beside PFD's), then Sampling and ACE added (reusing every shard)
    for methods in pfd,pca_kmeans,rnd pfd,sampling,ace,pca_kmeans,rnd; do
        run "$BIN/pfd-bench" --full --policies smolvla_mw10 --suites mw4 --sigma 0.1 --fixed-length \
            --out "$FIXED_OUT" --workers "$WORKERS" --eval-per-task 50 \
            --methods "$methods" --baseline-variants index:log_ratio:running_mean,index:log_ratio:cusum
    done
;; esac
