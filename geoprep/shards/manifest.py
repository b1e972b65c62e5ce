"""``<workdir>/shards/manifest.json``: validation against ``schemas/manifest.json``,
reading, writing and file checksums."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from geoprep.errors import GeoprepError
from geoprep.io.atomic import atomic_write_text
from geoprep.schemas import load_schema

MANIFEST = "manifest.json"
MANIFEST_VERSION = 1
_TYPES = {"object": dict, "array": list, "string": str, "boolean": bool, "null": type(None)}


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file (``hashlib.file_digest``: one reused buffer, where reading
    fresh 4 MiB blocks cost ~30% more on top of the hash)."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _is(value: Any, kind: str) -> bool:
    if kind == "integer":
        return isinstance(value, int) and not isinstance(value, bool)
    if kind == "number":
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    return isinstance(value, _TYPES[kind])


def schema_errors(value: Any, spec: dict, where: str = "") -> list[str]:
    """What in ``value`` breaks ``spec`` (the JSON-Schema subset of the manifest schema)."""
    kinds = spec.get("type")
    if kinds is not None:
        kinds = [kinds] if isinstance(kinds, str) else kinds
        if not any(_is(value, k) for k in kinds):
            return [f"{where or '/'}: expected {' or '.join(kinds)}, got {type(value).__name__}"]
    if "enum" in spec and value not in spec["enum"]:
        return [f"{where or '/'}: {value!r} not one of {spec['enum']}"]
    errors: list[str] = []
    if isinstance(value, dict):
        props = spec.get("properties", {})
        errors += [f"{where}/{k}: missing" for k in spec.get("required", []) if k not in value]
        extra = spec.get("additionalProperties", True)
        for key, item in value.items():
            if key in props:
                errors += schema_errors(item, props[key], f"{where}/{key}")
            elif extra is False:
                errors.append(f"{where}/{key}: unexpected key")
            elif isinstance(extra, dict):
                errors += schema_errors(item, extra, f"{where}/{key}")
    if isinstance(value, list) and "items" in spec:
        for i, item in enumerate(value):
            errors += schema_errors(item, spec["items"], f"{where}/{i}")
    return errors


def validate_manifest(doc: Any, path: str | Path) -> dict:
    """Check a manifest against ``schemas/manifest.json``.

    Raises:
        GeoprepError: naming ``path`` and the first few problems.
    """
    errors = schema_errors(doc, load_schema("manifest")["schema"])
    if errors:
        more = f" (and {len(errors) - 3} more)" if len(errors) > 3 else ""
        raise GeoprepError(f"manifest does not match schemas/manifest.json: "
                           f"{'; '.join(errors[:3])}{more}", path)
    return doc


def write_manifest(folder: Path, doc: dict) -> Path:
    """Validate and write ``folder/manifest.json`` atomically (sorted keys, stable bytes)."""
    path = folder / MANIFEST
    validate_manifest(doc, path)
    atomic_write_text(path, json.dumps(doc, indent=1, sort_keys=True) + "\n")
    return path


def no_manifest(where: str | Path) -> GeoprepError:
    """The error for a shards root without ``manifest.json`` (``where``: the missing file).
    For a workdir's ``shards/`` folder it names the exact ``geoprep build-shards`` line."""
    from geoprep.fix_commands import command
    from geoprep.workdir import SHARDS_DIR

    folder = Path(where).parent if "://" not in str(where) else None
    fix = (command("build-shards", folder.parent)
           if folder is not None and folder.name == SHARDS_DIR else "geoprep build-shards")
    return GeoprepError(f"no manifest: run `{fix}` (the manifest is written last, so an "
                        "unfinished build has none)", where)


def parse_manifest(text: str, where: str | Path) -> dict:
    """Parse and validate the text of a ``manifest.json``; ``where`` (a path or URI)
    names it in errors.

    Raises:
        GeoprepError: invalid JSON (with its line) or a schema mismatch.
    """
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise GeoprepError(f"invalid JSON: {exc.msg}", where, exc.lineno) from None
    return validate_manifest(doc, where)


def read_manifest(folder: Path) -> dict:
    """Parse and validate ``folder/manifest.json``.

    Raises:
        GeoprepError: missing (names `geoprep build-shards`), invalid JSON or schema.
    """
    path = folder / MANIFEST
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise no_manifest(path) from None
    return parse_manifest(text, path)
