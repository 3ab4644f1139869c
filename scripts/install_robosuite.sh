#!/usr/bin/env bash
# Install the robosuite extra (--env.type=long_square) into a venv: robosuite 1.5.1 with a MuJoCo it runs
# on (1.5.1 fails on MuJoCo >= 3.9: `MjData.qM` and the joint-type enums changed), keeping LeRobot's
# headless OpenCV. Idempotent: a second run is a fast no-op.
#
#   bash scripts/install_robosuite.sh [VENV]      # VENV defaults to $VPWEM_VENV or ~/.cache/lerobot-vpwem/venv
set -euo pipefail
cd "$(dirname "$0")/.."

VENV="${1:-${VPWEM_VENV:-$HOME/.cache/lerobot-vpwem/venv}}"
PY="$VENV/bin/python"
[ -x "$PY" ] || { echo "[install_robosuite] no python at $PY (run scripts/setup.sh first)" >&2; exit 1; }
. scripts/lib/venv.sh

if [ "$(dist_version robosuite)" != "1.5.1" ] || ! "$PY" -c 'import robosuite' >/dev/null 2>&1; then
  echo "[install_robosuite] installing .[robosuite]" >&2
  "$PY" -m pip install -q -e ".[robosuite]" "$(opencv_pin)" >&2
fi
keep_headless_opencv
