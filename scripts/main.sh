#!/usr/bin/env bash
# The README's main command: set up (if needed) and run the main job.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/bootstrap.sh
exec .venv/bin/pfd-demo "$@"
