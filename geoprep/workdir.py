"""The workdir: every stage's outputs, plus ``geoprep.json`` recording the raw root.

The first stage run on a raw root records it, so later stages need no path argument.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from geoprep import __version__
from geoprep.errors import GeoprepError
from geoprep.io.atomic import atomic_write_text
from geoprep.log import logger

DEFAULT_WORKDIR = Path("geoprep-work")
RECORD = "geoprep.json"
RECORD_VERSION = 1


def workdir_path(workdir: str | Path | None) -> Path:
    """The workdir to use: the argument, else ``$GEOPREP_WORKDIR``, else ``./geoprep-work``."""
    chosen = workdir or os.environ.get("GEOPREP_WORKDIR") or DEFAULT_WORKDIR
    path = Path(chosen).expanduser().resolve()
    logger.debug("workdir %s", path)
    return path


def read_record(workdir: Path) -> dict:
    """The workdir's ``geoprep.json`` (empty dict if absent)."""
    path = workdir / RECORD
    if not path.exists():
        return {}
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise GeoprepError(f"invalid JSON: {exc.msg}", path, exc.lineno) from None
    if record.get("version") != RECORD_VERSION:
        raise GeoprepError(f"unsupported workdir record version {record.get('version')!r}", path)
    return record


def record_raw_root(workdir: Path, raw_root: Path) -> None:
    """Store ``raw_root`` (absolute) in the workdir record, keeping other keys."""
    record = read_record(workdir) or {"version": RECORD_VERSION}
    record["raw_root"] = str(Path(raw_root).expanduser().resolve())
    workdir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(workdir / RECORD, json.dumps(record, indent=2, sort_keys=True) + "\n")


def resolve_raw_root(raw: Path | None, workdir: Path) -> Path:
    """``raw`` if given, else the root recorded in the workdir.

    Raises:
        GeoprepError: neither is available (names the command that records one).
    """
    if raw is not None:
        return Path(raw).expanduser().resolve()
    recorded = read_record(workdir).get("raw_root")
    if recorded is None:
        raise GeoprepError("no KITTI raw root given and none recorded in this workdir: pass RAW "
                           "or run `geoprep gravity RAW` first", workdir / RECORD)
    logger.info("raw root %s (recorded in %s)", recorded, workdir / RECORD)
    return Path(recorded)


# --- layout: every stage's output paths and options records ------------------------------

GRAVITY_FILE = "gravity.parquet"
GRAVITY_REPORT = "gravity.report.json"
DEPTH_DIR = "depth"
MASK_DIR = "masks"
SHARDS_DIR = "shards"
PREVIEW_DIR = "previews"


def gravity_path(workdir: Path) -> Path:
    """``<workdir>/gravity.parquet`` (schema ``schemas/gravity.schema.json``)."""
    return workdir / GRAVITY_FILE


def gravity_report_path(workdir: Path) -> Path:
    """``<workdir>/gravity.report.json``."""
    return workdir / GRAVITY_REPORT


def depth_folder(legacy_eigen: bool = False) -> str:
    """``velodyne_raw`` (camera z, motion-compensated) or ``velodyne_raw_legacy_eigen``."""
    return "velodyne_raw_legacy_eigen" if legacy_eigen else "velodyne_raw"


def depth_png_path(workdir: Path, drive: str, camera: int, frame: int,
                   legacy_eigen: bool = False) -> Path:
    """``<workdir>/depth/<drive>/proj_depth/velodyne_raw/image_0<camera>/<frame>.png``."""
    return (workdir / DEPTH_DIR / drive / "proj_depth" / depth_folder(legacy_eigen)
            / f"image_0{camera}" / f"{frame:010d}.png")


def depth_options_path(workdir: Path, legacy_eigen: bool = False) -> Path:
    """``<workdir>/depth/velodyne_raw[_legacy_eigen].options.json``."""
    return workdir / DEPTH_DIR / f"{depth_folder(legacy_eigen)}.options.json"


def depth_fingerprint(legacy_eigen: bool, deskew: bool, min_depth: float) -> dict:
    """What determines the bytes of a depth PNG (its options record; ``deskew``: motion
    compensation requested, which ``legacy_eigen`` turns off)."""
    return {"kind": "monodepth2_eigen" if legacy_eigen else "camera_z",
            "deskew": deskew and not legacy_eigen,
            "min_depth": None if legacy_eigen else min_depth,  # --legacy-eigen ignores it
            "geoprep_version": __version__}


def mask_path(workdir: Path, drive: str, camera: int, frame: int, classes: bool = False) -> Path:
    """``<workdir>/masks/<drive>/image_0<camera>[_classes]/<frame>.png``."""
    folder = f"image_0{camera}_classes" if classes else f"image_0{camera}"
    return workdir / MASK_DIR / drive / folder / f"{frame:010d}.png"


def masks_options_path(workdir: Path) -> Path:
    """``<workdir>/masks/options.json``: model sha256, category map, preprocessing."""
    return workdir / MASK_DIR / "options.json"


def oracle_masks_path(workdir: Path) -> Path:
    """``<workdir>/masks/oracle.json``: the category map of masks written from synthetic
    truth labels (``geoprep segment`` may overwrite those masks; its options.json wins)."""
    return workdir / MASK_DIR / "oracle.json"


def report_path(workdir: Path, stage_dir: str) -> Path:
    """``<workdir>/<depth|masks>/report.json``."""
    return workdir / stage_dir / "report.json"


def preview_dir(workdir: Path, stage: str) -> Path:
    """``<workdir>/previews/<stage>`` (gravity, depth, segment)."""
    return workdir / PREVIEW_DIR / stage


def shards_dir(workdir: Path) -> Path:
    """``<workdir>/shards`` (split folders, ``.done/`` records, ``manifest.json``)."""
    return workdir / SHARDS_DIR


def read_options_record(path: Path) -> dict | None:
    """An options record written by :func:`check_options_record` (None if absent)."""
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise GeoprepError("options record is not valid JSON: delete it or pass --force",
                           path) from None


def check_options_record(path: Path, current: dict, force: bool, what: str) -> None:
    """Refuse to resume ``what`` made with other options; then record ``current``.

    ``current`` is compared as JSON reads it back (tuples become lists).

    Raises:
        GeoprepError: the record differs and ``force`` is not set (names the file).
    """
    current = json.loads(json.dumps(current))
    previous = None if force else read_options_record(path)
    if previous is not None and previous != current:
        raise GeoprepError(f"existing {what} were made with other options {previous} (now "
                           f"{current}); pass --force to rebuild them", path)
    atomic_write_text(path, json.dumps(current, indent=2, sort_keys=True) + "\n")
