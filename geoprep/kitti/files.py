"""Per-frame files of a sensor folder: listing by frame number and fast bulk reads."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

_CHUNK = 1 << 16


def list_frame_files(folder: Path, suffix: str) -> tuple[np.ndarray, list[str]]:
    """Frame files ``<digits><suffix>`` in ``folder``, sorted by frame.

    Returns:
        (F,) int32 frame numbers and the matching file names; other names are ignored,
        and a missing folder gives no frames.
    """
    try:
        names = os.listdir(folder)
    except (FileNotFoundError, NotADirectoryError):
        return np.zeros(0, dtype=np.int32), []
    cut = -len(suffix)
    stems = [n[:cut] for n in names if n.endswith(suffix)]
    if not "".join(stems).isdigit():
        stems = [s for s in stems if s.isdigit()]
    frames = np.array([int(s) for s in stems], dtype=np.int32)
    order = np.argsort(frames, kind="stable")
    return frames[order], [stems[i] + suffix for i in order.tolist()]


def read_files(folder: Path, names: list[str]) -> list[bytes]:
    """The contents of every named file in ``folder``.

    Raw ``os.open``/``os.read`` relative to an open folder descriptor: about 3x cheaper
    per file than ``open().read()`` for thousands of 300-byte OXTS packets.
    """
    out = []
    folder_fd = os.open(folder, os.O_RDONLY)
    try:
        for name in names:
            fd = os.open(name, os.O_RDONLY, dir_fd=folder_fd)
            try:
                chunks = [os.read(fd, _CHUNK)]
                while len(chunks[-1]) == _CHUNK:
                    chunks.append(os.read(fd, _CHUNK))
            finally:
                os.close(fd)
            out.append(chunks[0] if len(chunks) == 1 else b"".join(chunks))
    finally:
        os.close(folder_fd)
    return out
