#!/usr/bin/env bash
# Set up (or reuse) the venv, then run the whole test suite offline. Extra args go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
PY="$(bash scripts/setup.sh | tail -n 1)"
export HF_HUB_OFFLINE=1 WANDB_MODE=disabled
exec "$PY" -m pytest tests -q "$@"
