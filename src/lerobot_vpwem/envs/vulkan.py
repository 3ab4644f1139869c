"""Find a Vulkan driver for SAPIEN (ManiSkill3) without the user sourcing anything.

On CPU-only Debian 12 machines SAPIEN rejects the system lavapipe (Mesa 22 lacks
``descriptorBindingPartiallyBound``), so ``scripts/install_mikasa.sh`` unpacks Mesa 25 lavapipe from
bookworm-backports into a private prefix and writes ``~/.cache/lerobot-vpwem/vulkan.env`` with two
``export`` lines (``VK_ICD_FILENAMES``, ``LD_LIBRARY_PATH``). :func:`configure_vulkan` applies that file
to the running process; call it before SAPIEN creates its first render system (``mikasa.py`` does).

* ``VK_ICD_FILENAMES`` is read by the Vulkan loader when an instance is created, so setting
  ``os.environ`` at runtime is enough.
* ``LD_LIBRARY_PATH`` is read by the dynamic loader only at process start, so changing it later does
  not affect which ``libdrm.so.2`` the lavapipe driver binds to. We therefore also preload the private
  prefix's libdrm libraries with ``ctypes`` (``RTLD_GLOBAL``): a later ``dlopen`` of the driver then
  reuses the already-loaded soname. (Mesa 25.0.7's lavapipe happens to need no libdrm symbol missing
  from bookworm's 2.4.114, but the backports package is built against 2.4.123, so we load that one.)
  The updated ``LD_LIBRARY_PATH`` still reaches subprocesses (e.g. ``AsyncVectorEnv`` workers).

Nothing happens when the file does not exist (e.g. on a machine with a working GPU driver) or when
``VK_ICD_FILENAMES`` is already set by the user.
"""

from __future__ import annotations

import ctypes
import os
import re
from pathlib import Path

ENV_FILE_VARIABLE = "VPWEM_VULKAN_ENV"
DEFAULT_ENV_FILE = Path.home() / ".cache" / "lerobot-vpwem" / "vulkan.env"
_PRELOAD = ("libdrm.so.2", "libdrm_amdgpu.so.1")
_EXPORT = re.compile(r"^\s*export\s+([A-Za-z_][A-Za-z0-9_]*)=(.*)$")

_configured: dict[str, str] | None = None


def env_file() -> Path:
    return Path(os.environ.get(ENV_FILE_VARIABLE, DEFAULT_ENV_FILE)).expanduser()


def read_env_file(path: str | os.PathLike) -> dict[str, str]:
    """``NAME -> value`` of the file's ``export NAME=value`` lines; ``${VAR:+:$VAR}`` suffixes are dropped."""
    values = {}
    for line in Path(path).read_text().splitlines():
        match = _EXPORT.match(line)
        if match:
            name, value = match.groups()
            values[name] = value.strip().strip("'\"").split("${", 1)[0]
    return values


def configure_vulkan(path: str | os.PathLike | None = None) -> dict[str, str]:
    """Apply the installer's Vulkan env file to this process (idempotent); returns what was applied."""
    global _configured
    if _configured is not None and path is None:
        return _configured
    path = Path(path) if path is not None else env_file()
    applied: dict[str, str] = {}
    if path.is_file() and "VK_ICD_FILENAMES" not in os.environ:
        values = read_env_file(path)
        icd = values.get("VK_ICD_FILENAMES")
        if icd and all(Path(p).is_file() for p in icd.split(os.pathsep)):
            os.environ["VK_ICD_FILENAMES"] = applied["VK_ICD_FILENAMES"] = icd
            lib_dirs = [d for d in values.get("LD_LIBRARY_PATH", "").split(os.pathsep) if d]
            current = [d for d in os.environ.get("LD_LIBRARY_PATH", "").split(os.pathsep) if d]
            new = [d for d in lib_dirs if d not in current]
            if new:
                os.environ["LD_LIBRARY_PATH"] = applied["LD_LIBRARY_PATH"] = os.pathsep.join(new + current)
            for lib_dir in lib_dirs:
                for name in _PRELOAD:
                    candidate = Path(lib_dir) / name
                    if candidate.exists():
                        ctypes.CDLL(str(candidate), mode=ctypes.RTLD_GLOBAL)
                        applied.setdefault("preloaded", "")
                        applied["preloaded"] = f"{applied['preloaded']} {candidate}".strip()
    _configured = applied
    return applied


def vulkan_device_error() -> str | None:
    """``None`` if SAPIEN can create a render system here, else the reason (after :func:`configure_vulkan`)."""
    configure_vulkan()
    try:
        import sapien

        sapien.render.RenderSystem()
    except Exception as exc:  # ImportError, or RuntimeError("failed to find a rendering device")
        return f"{type(exc).__name__}: {exc}"
    return None
