# The preamble every background driver of experiments/ shares (sourced from the repository root, not run):
# offline hubs, the lowest priority, one instance at a time per lock file, and log().
#
#   source experiments/background.sh
#   background_start LOCK_FILE LOG_FILE     # exits 1 when another instance holds LOCK_FILE
#   log "message"                           # a timestamped line in LOG_FILE
background_start() {
    local lock=$1
    BACKGROUND_LOG=$2
    export HF_HUB_OFFLINE=1 OMP_WAIT_POLICY=PASSIVE TOKENIZERS_PARALLELISM=false
    # With the kernel's autogroup scheduling (on by default in many kernels) nice acts only within a
    # session: a job started with setsid competes as an equal with every other session however niced.
    # Lowering the session's own autogroup makes nice mean "yield".
    [ -w /proc/self/autogroup ] && echo 19 > /proc/self/autogroup 2>/dev/null || true
    mkdir -p "$(dirname "$lock")" "$(dirname "$BACKGROUND_LOG")"
    exec 9> "$lock"
    if ! flock -n 9; then
        echo "$(basename "$0"): another instance holds $lock" >&2
        exit 1
    fi
}

log() { echo "[$(date -Is)] $*" >> "$BACKGROUND_LOG"; }
