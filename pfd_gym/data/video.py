"""Which video decoder lerobot uses, chosen up front, and one line instead of torchcodec's traceback.

lerobot 0.6.1 decodes with torchcodec when it can load it and falls back to pyav. On a machine
without FFmpeg's shared libraries (a fresh Debian or a container with only Python and pip) torchcodec
is installed but cannot load, and lerobot's `get_safe_default_video_backend` logs the whole loading
error, about 90 lines of tracebacks for FFmpeg 4 to 8, each time a dataset or a dataset config is made.
Nothing is wrong: pyav ships its own FFmpeg and decodes the same frames.

- `video_backend()` makes that choice quietly, once per process; pfd-gym passes it wherever it
  opens or creates a LeRobotDataset, or trains on one, so lerobot has nothing to fall back from.
- `quiet_torchcodec_fallback()` (installed when this module is imported, which the lerobot plugin
  does) shortens lerobot's own warning, where lerobot's commands make the choice themselves, to the
  one line `FALLBACK_MESSAGE`; the choice lerobot makes is unchanged.

Install FFmpeg's shared libraries (Debian: ``apt install libavcodec-dev libavformat-dev
libavutil-dev libswscale-dev``, or any FFmpeg 4-8) and torchcodec loads, both stay silent and
lerobot decodes with torchcodec.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import logging

#: the logger lerobot 0.6.1 reports the fallback on (`lerobot.utils.import_utils`)
LEROBOT_LOGGER = "lerobot.utils.import_utils"
FALLBACK_MESSAGE = (
    "torchcodec cannot load FFmpeg's shared libraries (none installed); lerobot decodes videos with pyav "
    "(see pfd_gym.data.video)"
)


@functools.cache
def video_backend() -> str:
    """``"torchcodec"`` if it loads here, else ``"pyav"``: lerobot's own choice, without its warning."""
    if importlib.util.find_spec("torchcodec") is None:
        return "pyav"
    try:
        importlib.import_module("torchcodec")
    except (ImportError, OSError, RuntimeError):  # what lerobot catches: FFmpeg missing or mismatched
        return "pyav"
    return "torchcodec"


class _ShortFallback(logging.Filter):
    """Rewrites lerobot's torchcodec fallback warning (the loading error, then one sentence) to one line."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str) and "'torchcodec' is installed but cannot be loaded" in record.msg:
            record.msg, record.args = FALLBACK_MESSAGE, ()
        return True


_FILTER = _ShortFallback()


def quiet_torchcodec_fallback() -> None:
    """Shorten lerobot's torchcodec fallback warning to `FALLBACK_MESSAGE` in this process (idempotent)."""
    logger = logging.getLogger(LEROBOT_LOGGER)
    if _FILTER not in logger.filters:
        logger.addFilter(_FILTER)


quiet_torchcodec_fallback()
