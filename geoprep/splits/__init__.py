"""The standard KITTI split files, shipped with geoprep (data files, as monodepth2's
``splits/`` holds them): one sample a line, ``2011_09_26/2011_09_26_drive_0002_sync
0000000069 l``.

- ``eigen/test_files.txt``: the Eigen test split, 697 frames;
- ``eigen_benchmark/test_files.txt``: its 652 frames with KITTI's annotated depth;
- ``eigen_zhou/{train,val}_files.txt``: 39,810 / 4,424 (monocular 3-frame training);
- ``eigen_full/{train,val}_files.txt``: 45,200 / 1,776.

``geoprep build-shards --splits eigen_zhou`` names a folder here (every split file in it);
``--splits eigen/test_files.txt`` one file.
"""

from __future__ import annotations

from pathlib import Path

SPLITS_DIR = Path(__file__).resolve().parent
"""The folder of the shipped split files."""


def shipped_names() -> list[str]:
    """Names of the shipped split folders (``eigen``, ``eigen_zhou``, ...)."""
    return sorted(p.name for p in SPLITS_DIR.iterdir() if p.is_dir() and any(p.glob("*_files.txt")))


def shipped_split(name: str) -> Path | None:
    """The shipped folder or file ``name`` (``eigen_zhou``, ``eigen/test_files.txt``), or
    None when geoprep ships no such split."""
    parts = Path(name).parts
    if not parts or parts[0] not in shipped_names() or ".." in parts:
        return None
    path = SPLITS_DIR.joinpath(*parts)
    return path if path.exists() else None


def split_file(name: str | Path) -> Path:
    """A split file given as a path, or as a shipped name: ``eigen_benchmark`` (its one
    ``test_files.txt``) or ``eigen/test_files.txt``. A name that is neither is returned
    as it is (its reader reports it missing)."""
    path = Path(name)
    if path.exists():
        return path
    shipped = shipped_split(str(name))
    if shipped is not None and shipped.is_dir():
        files = sorted(shipped.glob("*_files.txt"))
        return files[0] if len(files) == 1 else path
    return shipped or path
