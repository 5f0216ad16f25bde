#!/usr/bin/env bash
# The README's test command: set up (if needed) and run the test suite (slow tests excluded;
# pass -m slow to run them, or -m "" for everything).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/bootstrap.sh
export HF_HUB_OFFLINE=1
exec .venv/bin/python -m pytest "$@"
