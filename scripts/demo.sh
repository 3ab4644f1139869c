#!/usr/bin/env bash
# Set up (or reuse) the venv, then run the main demo: collect memory-task demos, train VPWEM and the
# memory-off DP with lerobot-train, evaluate both with lerobot-eval, print the success table and save a PNG.
# Extra args go to the demo (see `python benchmarks/demo.py --help`: --budget full, --device cuda, --out ...).
set -euo pipefail
cd "$(dirname "$0")/.."
PY="$(bash scripts/setup.sh | tail -n 1)"
export HF_HUB_OFFLINE=1 WANDB_MODE=disabled
exec "$PY" benchmarks/demo.py "$@"
