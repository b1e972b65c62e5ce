"""Temporary files a killed run left behind (``.<name>.<random>.tmp``, the names that
:func:`geoprep.io.atomic.atomic_path` gives): removed when the next run of the stage
starts (the workdir's writers are then none but this run)."""

from __future__ import annotations

import os
from pathlib import Path


def remove_temp_files(root: Path) -> list[Path]:
    """Delete every ``.*.tmp`` file under ``root`` (symlinks not followed); the paths."""
    removed = []
    if not root.is_dir():
        return removed
    for folder, _, files in os.walk(root):
        for name in files:
            if name.startswith(".") and name.endswith(".tmp"):
                path = Path(folder) / name
                path.unlink(missing_ok=True)
                removed.append(path)
    return sorted(removed)
