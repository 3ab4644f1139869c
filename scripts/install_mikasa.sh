#!/usr/bin/env bash
# Install the MIKASA-Robo memory task (ManiSkill3 + mikasa-robo-suite) into a venv, plus a Vulkan
# driver that SAPIEN accepts when the machine has none. Idempotent: a second run is a fast no-op.
#
#   sudo bash scripts/install_mikasa.sh [VENV]      # VENV defaults to $VPWEM_VENV or ~/.cache/lerobot-vpwem/venv
#
# Steps:
#  1. Python: mani-skill==3.0.1 (only after a `pip install --dry-run` shows that it adds packages and
#     changes no installed version), then mikasa-robo-suite==1.0.0 with --no-deps.
#  2. Vulkan: if SAPIEN cannot create a render system (e.g. a CPU-only Debian 12 box, whose Mesa 22
#     lavapipe lacks descriptorBindingPartiallyBound), install SYSTEM_PACKAGES if missing and
#     Mesa 25 lavapipe from bookworm-backports into a private prefix (no system package is
#     replaced), and write $VULKAN_ENV with the VK_ICD_FILENAMES / LD_LIBRARY_PATH exports.
#     lerobot_vpwem.envs.vulkan reads that file, so Python users need not source it. Skipped when a
#     (GPU or system) Vulkan driver already works.
# Needs root only for apt-get (step 2, and only when packages are missing).
set -euo pipefail

VENV="${1:-${VPWEM_VENV:-$HOME/.cache/lerobot-vpwem/venv}}"
PY="$VENV/bin/python"
LVP_PREFIX="${VPWEM_LVP_PREFIX:-$HOME/.local/lvp-bpo}"
VULKAN_ENV="${VPWEM_VULKAN_ENV:-$HOME/.cache/lerobot-vpwem/vulkan.env}"
MANI_SKILL_VERSION=3.0.1
MIKASA_VERSION=1.0.0
SYSTEM_PACKAGES=(mesa-vulkan-drivers libvulkan1 vulkan-tools libosmesa6 libgl1-mesa-dri libegl-mesa0 libgles2 libglu1-mesa)

log() { echo "[install_mikasa] $*" >&2; }

[ -x "$PY" ] || { log "no python at $PY (run scripts/setup.sh first, or pass the venv as \$1)"; exit 1; }

. "$(dirname "$0")/lib/venv.sh"

# --- 1. Python packages -------------------------------------------------------------------------------
if [ "$(dist_version mani-skill)" != "$MANI_SKILL_VERSION" ]; then
  # sapien requires `opencv-python`; unpinned it resolves to 5.x and shadows the headless 4.13.
  OPENCV_PIN="$(opencv_pin)"
  REPORT="$(mktemp)"
  trap 'rm -f "$REPORT"' EXIT
  log "resolving mani-skill==$MANI_SKILL_VERSION ($OPENCV_PIN) with a dry run"
  "$PY" -m pip install -q --dry-run --report "$REPORT" "mani-skill==$MANI_SKILL_VERSION" "$OPENCV_PIN"
  # Refuse to run if the resolver would upgrade/downgrade anything that is already installed.
  "$PY" - "$REPORT" <<'EOF'
import json, sys
from importlib.metadata import PackageNotFoundError, version
changed = []
for item in json.load(open(sys.argv[1]))["install"]:
    name, new = item["metadata"]["name"], item["metadata"]["version"]
    try:
        old = version(name)
    except PackageNotFoundError:
        continue
    if old != new:
        changed.append(f"{name} {old} -> {new}")
if changed:
    sys.exit("[install_mikasa] mani-skill would change installed packages: " + ", ".join(changed))
EOF
  log "installing mani-skill==$MANI_SKILL_VERSION"
  "$PY" -m pip install -q "mani-skill==$MANI_SKILL_VERSION" "$OPENCV_PIN"
fi

keep_headless_opencv

if [ "$(dist_version mikasa-robo-suite)" != "$MIKASA_VERSION" ]; then
  # --no-deps --ignore-requires-python: mikasa-robo-suite 1.0.0 declares Requires-Python <3.12 and pins
  # mani_skill==3.0.0b15, torch==2.2.1, numpy==1.23.5, gymnasium==0.29.1, huggingface-hub<1.0, ...,
  # all of which conflict with lerobot 0.6.1 (a plain install on 3.12 even falls back to 0.0.5, which
  # fails to build). The package is pure Python and runs fine on the versions installed above.
  log "installing mikasa-robo-suite==$MIKASA_VERSION (--no-deps)"
  "$PY" -m pip install -q --no-deps --ignore-requires-python "mikasa-robo-suite==$MIKASA_VERSION"
fi

# --- 2. Vulkan ----------------------------------------------------------------------------------------
sapien_ok() {  # can SAPIEN create a render system with the current environment (+ optional env file)?
  (
    [ -n "${1:-}" ] && . "$1"
    "$PY" -c 'import sapien; sapien.render.RenderSystem()' >/dev/null 2>&1
  )
}

missing_system_packages() {
  local p
  for p in "${SYSTEM_PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || echo "$p"
  done
}

system_sapien_ok() {  # as sapien_ok, but ignoring our own lavapipe if the caller's shell sourced it
  (
    [ "${VK_ICD_FILENAMES:-}" = "$LVP_PREFIX/lvp_icd.json" ] && unset VK_ICD_FILENAMES
    sapien_ok
  )
}

if system_sapien_ok; then
  log "Vulkan: the system (e.g. GPU) driver works; nothing to do"
  # A stale env file would make lerobot_vpwem.envs.vulkan force lavapipe over the working driver.
  [ -f "$VULKAN_ENV" ] && { rm -f "$VULKAN_ENV"; log "removed $VULKAN_ENV"; }
elif [ -f "$VULKAN_ENV" ] && sapien_ok "$VULKAN_ENV"; then
  log "Vulkan: private lavapipe from $VULKAN_ENV works"
else
  if command -v dpkg-query >/dev/null; then
    mapfile -t MISSING < <(missing_system_packages)
    if [ "${#MISSING[@]}" -gt 0 ]; then
      log "apt-get install ${MISSING[*]}"
      apt-get update -q >&2
      DEBIAN_FRONTEND=noninteractive apt-get install -y -q "${MISSING[@]}" >&2
    fi
  fi
  rm -f "$VULKAN_ENV"
  if system_sapien_ok; then
    log "Vulkan: the system driver works after installing the base packages"
  else
    # Mesa 25 lavapipe (+ the libdrm it needs) from bookworm-backports, unpacked privately.
    log "Vulkan: installing Mesa lavapipe from bookworm-backports into $LVP_PREFIX"
    D="$LVP_PREFIX"
    mkdir -p "$D/lists/partial" "$D/archives/partial" "$D/root"
    MIRROR="$(awk '/^URIs:/{print $2; exit}' /etc/apt/sources.list.d/debian.sources 2>/dev/null || true)"
    MIRROR="${MIRROR:-http://deb.debian.org/debian}"
    echo "deb [signed-by=/usr/share/keyrings/debian-archive-keyring.gpg] $MIRROR bookworm-backports main" >"$D/sources.list"
    APT=(-o "Dir::Etc::SourceList=$D/sources.list" -o Dir::Etc::SourceParts=/nonexistent
      -o "Dir::State::Lists=$D/lists" -o "Dir::Cache::Archives=$D/archives" -o APT::Sandbox::User=root)
    apt-get "${APT[@]}" update -q >&2
    rm -f "$D"/*.deb
    (cd "$D" && apt-get "${APT[@]}" download -q \
      mesa-vulkan-drivers/bookworm-backports libdrm2/bookworm-backports libdrm-amdgpu1/bookworm-backports >&2)
    for f in "$D"/*.deb; do dpkg -x "$f" "$D/root"; done
    LIB="$D/root/usr/lib/x86_64-linux-gnu"
    sed "s#\"library_path\": *\"[^\"]*\"#\"library_path\": \"$LIB/libvulkan_lvp.so\"#" \
      "$D/root/usr/share/vulkan/icd.d/lvp_icd.json" >"$D/lvp_icd.json"
    mkdir -p "$(dirname "$VULKAN_ENV")"
    TMP_ENV="$VULKAN_ENV.tmp"
    {
      echo "# Mesa lavapipe from bookworm-backports (scripts/install_mikasa.sh); source before creating envs."
      echo "export VK_ICD_FILENAMES=$D/lvp_icd.json"
      echo "export LD_LIBRARY_PATH=$LIB\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}"
    } >"$TMP_ENV"
    if ! sapien_ok "$TMP_ENV"; then
      rm -f "$TMP_ENV"
      log "Vulkan: SAPIEN still finds no device with the backports lavapipe (check VK_ICD_FILENAMES and vulkaninfo)"
      exit 1
    fi
    mv "$TMP_ENV" "$VULKAN_ENV"
    log "Vulkan: wrote $VULKAN_ENV"
  fi
fi
log "done"
