#!/usr/bin/env bash
# The README's main command: set up (if needed) and run the quick benchmark
# (pfd-bench: suite mw4, the shipped SmolVLA, every monitor on the same rollouts).
# Extra arguments go to pfd-bench, e.g. `bash scripts/main.sh --full`.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/bootstrap.sh
exec .venv/bin/pfd-bench "$@"
