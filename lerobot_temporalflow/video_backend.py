"""The video decoder this machine can run: torchcodec when it can load FFmpeg, else pyav, chosen once, said in one line.

LeRobot 0.7 picks its default in ``lerobot.utils.import_utils.get_safe_default_video_backend``, called whenever a
``LeRobotDataset`` (``__init__``, ``create``, ``resume``) or a ``DatasetConfig`` (``lerobot-train``'s
``--dataset.video_backend`` default) is made without a backend. Without FFmpeg it logs a warning each time, with
torchcodec's whole loading error (one traceback per FFmpeg major version it tried: ~60 lines on releases that raise
at import). Our recorders, readers and the ``lerobot-train`` runs pass the backend chosen here instead. Where
LeRobot still calls it (draccus evaluates every default while building ``lerobot-train``'s parser, so even
``--dataset.video_backend=pyav`` does not avoid it), ``install_log_filter`` (run when the plugin is imported, which
``lerobot-train``/``lerobot-eval`` do before parsing) turns that warning into this module's one line, once per process.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import logging

logger = logging.getLogger(__name__)


def _first_line(exc: BaseException) -> str:
    """The first sentence of an error ("Could not load libtorchcodec. Likely causes: …" -> its first four words)."""
    text = str(exc).strip()
    first = text.splitlines()[0].split(". ")[0].rstrip(".: ") if text else type(exc).__name__
    return first[:160]


def probe_torchcodec() -> tuple[bool, str]:
    """(torchcodec can decode here, why), without printing anything.

    torchcodec >= 0.8 imports without FFmpeg and sets ``torchcodec._core.ffmpeg_major_version = None``; older
    releases raise at import (RuntimeError/OSError/ImportError with one traceback per FFmpeg version tried)."""
    if importlib.util.find_spec("torchcodec") is None:
        return False, "torchcodec is not installed"
    try:
        core = importlib.import_module("torchcodec._core")
    except Exception as e:  # noqa: BLE001 - any load failure means "cannot decode"; only its first line is kept
        return False, f"torchcodec cannot load FFmpeg: {_first_line(e)}"
    version = getattr(core, "ffmpeg_major_version", True)
    if version is None:
        return False, "torchcodec cannot load the FFmpeg libraries"
    return True, "torchcodec loads FFmpeg" + (f" {version}" if version is not True else "")


def describe(backend: str, why: str) -> str:
    """The one line a run prints about its decoder."""
    if backend == "torchcodec":
        return f"video backend: torchcodec ({why})"
    return f"video backend: pyav ({why}; install FFmpeg, e.g. `apt-get install ffmpeg`, to decode with torchcodec)"


@functools.cache
def _choice() -> tuple[str, str]:
    ok, why = probe_torchcodec()
    backend = "torchcodec" if ok else "pyav"
    line = describe(backend, why)
    logger.info(line)
    return backend, line


def choose_video_backend() -> str:
    """'torchcodec' if it can load FFmpeg on this machine, else 'pyav' (probed once per process, never prints)."""
    return _choice()[0]


def video_backend_line() -> str:
    """``video backend: <name> (<why>)``: what choose_video_backend picked and why, for a run's log."""
    return _choice()[1]


_said = False  # the line was printed or logged in this process


def announce_video_backend() -> str:
    """Print the chosen backend's line once per process (to stdout, flushed) and return the backend."""
    global _said
    backend, line = _choice()
    if not _said:
        print(line, flush=True)
        _said = True
    return backend


LEROBOT_LOGGER = "lerobot.utils.import_utils"


class _OneLineFallback(logging.Filter):
    """LeRobot's "falling back to 'pyav' as a default decoder" warning (with torchcodec's loading error in it)
    becomes ``video backend: pyav (…)`` the first time, and nothing after that or after announce_video_backend."""

    def filter(self, record: logging.LogRecord) -> bool:
        global _said
        if "as a default decoder" not in str(record.msg):
            return True
        if _said:
            return False
        _said = True
        record.msg, record.args = video_backend_line(), ()
        return True


def install_log_filter() -> None:
    log = logging.getLogger(LEROBOT_LOGGER)
    if not any(isinstance(f, _OneLineFallback) for f in log.filters):
        log.addFilter(_OneLineFallback())
