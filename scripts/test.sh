#!/usr/bin/env bash
# Set up (or reuse) the venv and the MIKASA/Vulkan and robosuite extras, then run the whole test suite offline.
# Extra args go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
PY="$(bash scripts/setup.sh | tail -n 1)"
# The MIKASA tests need ManiSkill + a Vulkan driver. If this machine cannot get them (no root for apt, no
# mirror), those tests skip with the reason; everything else still runs.
if ! bash scripts/install_mikasa.sh "$(dirname "$(dirname "$PY")")"; then
  echo "WARNING: scripts/install_mikasa.sh failed; the MIKASA tests will be skipped." >&2
fi
# robosuite (the long_square env): without it those tests skip with the reason.
if ! bash scripts/install_robosuite.sh "$(dirname "$(dirname "$PY")")"; then
  echo "WARNING: scripts/install_robosuite.sh failed; the robosuite tests will be skipped." >&2
fi
export HF_HUB_OFFLINE=1 WANDB_MODE=disabled
# Most of the suite's time goes to subprocesses (lerobot-train / lerobot-eval / the simulators) that keep about
# one core busy (a test takes about as long beside a second worker as alone), so tests run in parallel, one
# worker per core, at most 4 (each worker starts its own torch subprocesses), each torch on one thread so the
# workers do not oversubscribe the cores. VPWEM_TEST_WORKERS=1 runs them one at a time.
CORES="$(nproc)"
WORKERS="${VPWEM_TEST_WORKERS:-$(( CORES < 4 ? CORES : 4 ))}"
if [ "$WORKERS" -gt 1 ]; then
  export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
  exec "$PY" -m pytest tests -q -n "$WORKERS" "$@"
fi
exec "$PY" -m pytest tests -q "$@"
