#!/usr/bin/env bash
# Create (or reuse) the project venv and install lerobot-vpwem into it, editable, with the dev extras, and the
# simulated robot / expert teleoperator plugins (plugins/: --robot.type=vpwem_sim, --teleop.type=vpwem_expert).
# The venv lives outside the checkout so every clone on this machine (CI included) reuses the one large
# torch install; override with VPWEM_VENV=/path. Prints the venv's python path on its last line.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${VPWEM_VENV:-$HOME/.cache/lerobot-vpwem/venv}"

find_python312() {
  for candidate in python3.12 "$(pyenv root 2>/dev/null)/versions/3.12"*/bin/python3.12 /usr/bin/python3.12; do
    if command -v "$candidate" >/dev/null 2>&1 && "$candidate" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 12))'; then
      echo "$candidate"; return 0
    fi
  done
  echo "Python 3.12 not found (LeRobot 0.6 needs >= 3.12): install it, e.g. 'pyenv install 3.12'." >&2
  return 1
}

if [ ! -x "$VENV/bin/python" ]; then
  PY="$(find_python312)"
  echo "Creating venv $VENV with $PY" >&2
  mkdir -p "$(dirname "$VENV")"
  "$PY" -m venv "$VENV"
  "$VENV/bin/python" -m pip install -q --upgrade pip >&2
fi
# Installs nothing new when the venv is already complete (torch, lerobot, ... are reused).
"$VENV/bin/python" -m pip install -q -e ".[dev]" -e plugins/lerobot_robot_vpwem_sim \
  -e plugins/lerobot_teleoperator_vpwem_expert >&2
echo "$VENV/bin/python"
