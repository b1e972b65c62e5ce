"""The run's metric logs: one JSON object per line (JSONL), rewritten atomically.

Records live in memory and the whole file is rewritten at each checkpoint, so the log
on disk always matches the latest checkpoint: a resumed run reads it back, keeps the
records up to the checkpoint's step and carries on, with no duplicated or lost steps.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from geoprep.errors import GeoprepError
from geoprep.io.atomic import atomic_write_text


def _clean(value: Any) -> Any:
    """JSON-safe: non-finite floats become null (JSON has no NaN)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_jsonl(path: Path, records: list[dict[str, Any]]) -> None:
    """Write ``records`` as JSONL, atomically."""
    text = "".join(json.dumps({k: _clean(v) for k, v in r.items()}, sort_keys=True) + "\n" for r in records)
    atomic_write_text(path, text)


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    """Records of a JSONL file ([] if absent). Raises GeoprepError naming a bad line."""
    path = Path(path)
    if not path.is_file():
        return []
    records = []
    for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if line.strip():
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise GeoprepError(f"not JSON ({exc.msg})", path, i) from exc
    return records
