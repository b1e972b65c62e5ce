"""geoprep's logging: one ``geoprep`` logger, written to stderr as ``warning: ...`` lines.

Stages log what a user should know but that is not the result (``logger.warning``) and
what ``-v`` / ``-vv`` show (``info`` / ``debug``); Python warnings go the same way.
"""

from __future__ import annotations

import logging
import sys

logger = logging.getLogger("geoprep")


class _StderrHandler(logging.StreamHandler):
    """Writes to the ``sys.stderr`` of the moment (a test runner may swap it)."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:
        pass


def setup_logging(verbose: int = 0) -> None:
    """Level WARNING, INFO at ``verbose`` 1, DEBUG at 2+; Python warnings logged too, and
    imagecodecs' (libpng's warnings on a file it decodes anyway, named by
    :mod:`geoprep.io.png_decode`). Idempotent: one handler however often it is called."""
    level = logging.WARNING - 10 * min(verbose, 2)
    for name in ("geoprep", "py.warnings", "imagecodecs"):
        log = logging.getLogger(name)
        log.setLevel(level)
        if not any(isinstance(h, _StderrHandler) for h in log.handlers):
            handler = _StderrHandler()
            handler.setFormatter(logging.Formatter("%(levelname_lower)s: %(message)s"))
            handler.addFilter(_lower_level)
            log.addHandler(handler)
    logging.captureWarnings(True)


def _lower_level(record: logging.LogRecord) -> bool:
    record.levelname_lower = record.levelname.lower()
    return True
