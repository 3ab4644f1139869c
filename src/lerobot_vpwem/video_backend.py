"""One line instead of torchcodec's loader traceback when torchcodec is installed but cannot load.

LeRobot picks its default video decoder by importing torchcodec; on a machine without FFmpeg's shared
libraries that import fails and LeRobot logs the whole exception (a traceback per FFmpeg version, dozens of
lines) on every command before falling back to pyav. The fallback itself is right, so this only shortens
LeRobot's log record to one line that says what happened and what to install to get torchcodec.
"""

from __future__ import annotations

import logging

_LEROBOT_LOGGER = "lerobot.utils.import_utils"  # the logger of LeRobot's get_safe_default_video_backend
_NOTICE = (
    "torchcodec is installed but cannot load (no FFmpeg shared libraries found): videos are decoded with pyav. "
    "Install FFmpeg (e.g. `apt-get install ffmpeg`) to use torchcodec."
)


class _OneLineTorchcodecFallback(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        if "'torchcodec' is installed but cannot be loaded" in str(record.msg):
            record.msg, record.args = _NOTICE, ()
        return True


def shorten_torchcodec_fallback_warning() -> None:
    logger = logging.getLogger(_LEROBOT_LOGGER)
    if not any(isinstance(f, _OneLineTorchcodecFallback) for f in logger.filters):
        logger.addFilter(_OneLineTorchcodecFallback())
