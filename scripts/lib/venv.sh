# Sourced by the install scripts; needs $PY (the venv's python).

dist_version() {  # installed version of a distribution in the venv, or nothing
  "$PY" - "$1" <<'PYEOF' 2>/dev/null || true
import sys
from importlib.metadata import PackageNotFoundError, version
try:
    print(version(sys.argv[1]))
except PackageNotFoundError:
    pass
PYEOF
}

# Simulator wheels (sapien, robosuite) require `opencv-python`, which writes
# the same `cv2` package as LeRobot's `opencv-python-headless`; uninstalling either later deletes the other's
# files. These helpers pin the GUI wheel to the headless version while pip resolves, then keep the headless
# one only (the simulators only need cv2's array functions; pip then notes their unmet `opencv-python`).

opencv_pin() {  # the requirement that makes pip install an opencv-python identical to the headless one
  local headless
  headless="$(dist_version opencv-python-headless)"
  if [ -n "$headless" ]; then echo "opencv-python==$headless"; else echo "opencv-python<4.14"; fi
}

keep_headless_opencv() {
  if [ -n "$(dist_version opencv-python)" ]; then
    local headless
    headless="$(dist_version opencv-python-headless)"
    echo "keeping one OpenCV wheel: removing opencv-python, reinstalling opencv-python-headless${headless:+==$headless}" >&2
    "$PY" -m pip uninstall -q -y opencv-python
    "$PY" -m pip install -q --force-reinstall --no-deps "opencv-python-headless${headless:+==$headless}"
  fi
}
