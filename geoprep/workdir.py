"""The workdir: every stage's outputs, plus ``geoprep.json`` recording the raw root.

The first stage run on a raw root records it, so later stages need no path argument.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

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
