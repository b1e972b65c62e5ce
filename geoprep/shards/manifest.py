"""``<workdir>/shards/manifest.json``: validation against ``schemas/manifest.json``,
reading, writing, and each shard entry's checksum.

Manifest version 2 names each shard's checksum by its algorithm (``"blake3": hex``, the
default, or ``"sha256": hex``); version 1 (every manifest before) has ``"sha256"`` only
and is still read and verified.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from geoprep.errors import GeoprepError
from geoprep.io.atomic import atomic_write_text
from geoprep.io.digest import HASHES, Hash
from geoprep.io.confine import plain_name, relative_parts
from geoprep.schemas import load_schema

MANIFEST = "manifest.json"
MANIFEST_VERSION = 2
"""The version this geoprep writes; it reads every version in :data:`ENTRY_HASHES`."""
ENTRY_HASHES: dict[int, tuple[str, ...]] = {1: ("sha256",), 2: HASHES}
"""Manifest version -> the checksum keys a shard entry of it may carry (exactly one)."""
_TYPES = {"object": dict, "array": list, "string": str, "boolean": bool, "null": type(None)}


def entry_digest(entry: dict) -> tuple[Hash, str]:
    """(algorithm, hex digest) of a validated manifest's shard entry."""
    algorithm = next(h for h in HASHES if h in entry)
    return algorithm, entry[algorithm]  # type: ignore[return-value]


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


SUFFIX = {"parquet": ".parquet", "hdf5": ".h5"}
"""Shard file suffix of each format."""
_HEX256 = re.compile(r"[0-9a-f]{64}")


def entry_errors(doc: dict, where: str | Path) -> list[str]:
    """What the schema cannot say about the shard entries: each ``file`` is a plain
    relative path ``<split>/<name><suffix of its format>`` (confined to the manifest's
    folder), listed once; counts are non-negative; each entry has exactly one checksum
    its manifest version allows (:data:`ENTRY_HASHES`), of 64 lower-case hex digits."""
    allowed = ENTRY_HASHES[doc["manifest_version"]]
    errors: list[str] = []
    seen: set[str] = set()
    for split, entry in doc["splits"].items():
        try:
            plain_name(split, "split name", where)
        except GeoprepError as error:
            errors.append(f"/splits: {error.reason}")
        for i, shard in enumerate(entry["shards"]):
            at, file = f"/splits/{split}/shards/{i}", shard["file"]
            try:
                parts = relative_parts(file, "file", where)
            except GeoprepError as error:
                errors.append(f"{at}/file: {error.reason}")
                continue
            if len(parts) != 2 or parts[0] != split:
                errors.append(f"{at}/file: {file!r} is not in the split's folder {split}/")
            if not file.endswith(SUFFIX[shard["format"]]):
                errors.append(f"{at}/file: {file!r} does not end in "
                              f"{SUFFIX[shard['format']]} (format {shard['format']})")
            if file in seen:
                errors.append(f"{at}/file: {file!r} listed twice")
            seen.add(file)
            if shard["samples"] < 0 or shard["bytes"] < 0:
                errors.append(f"{at}: negative samples or bytes")
            hashes = [h for h in HASHES if h in shard]
            if len(hashes) != 1 or hashes[0] not in allowed:
                errors.append(f"{at}: {hashes or 'no checksum'}, expected one of "
                              f"{', '.join(allowed)} (manifest version "
                              f"{doc['manifest_version']})")
            elif not _HEX256.fullmatch(shard[hashes[0]]):
                errors.append(f"{at}/{hashes[0]}: not 64 lower-case hex digits")
    return errors


def validate_manifest(doc: Any, path: str | Path) -> dict:
    """Check a manifest against ``schemas/manifest.json`` and :func:`entry_errors`.

    Raises:
        GeoprepError: naming ``path`` and the first few problems.
    """
    errors = schema_errors(doc, load_schema("manifest")["schema"])
    what = "does not match schemas/manifest.json"
    if not errors:
        errors, what = entry_errors(doc, path), "lists shard files wrongly"
    if errors:
        more = f" (and {len(errors) - 3} more)" if len(errors) > 3 else ""
        raise GeoprepError(f"manifest {what}: "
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
    except (UnicodeDecodeError, OSError) as exc:
        raise GeoprepError(f"manifest unreadable: {exc}", path) from None
    return parse_manifest(text, path)
