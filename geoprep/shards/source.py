"""Where shards are: a shards root with its ``manifest.json``, or shard files, given as
local paths or URIs (``file://``, ``s3://``, ``gs://``, ...) resolved by ``pyarrow.fs``.

Every later read goes through the :class:`pyarrow.fs.FileSystem` found here, so local
and remote shards take the same code path.
"""

from __future__ import annotations

import os
import posixpath
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow.fs as pafs

from geoprep.errors import GeoprepError
from geoprep.io.confine import inside
from geoprep.shards.formats import SUFFIX, Format
from geoprep.shards.manifest import MANIFEST, no_manifest, parse_manifest

Location = str | os.PathLike[str]
FORMAT_OF_SUFFIX: dict[str, Format] = {**{s: f for f, s in SUFFIX.items()}, ".hdf5": "hdf5"}


@dataclass(frozen=True)
class ShardFile:
    """One shard file.

    Attributes:
        fs: the filesystem holding it; ``path``: its path in ``fs`` (``/``-separated).
        uri: how to name it to a user (the local path, or the URI as given).
        format: ``parquet`` or ``hdf5``.
        samples: its record count from the manifest, or None when opened without one.
        split: its split from the manifest, or None.
    """

    fs: pafs.FileSystem
    path: str
    uri: str
    format: Format
    samples: int | None = None
    split: str | None = None


def filesystem(location: Location) -> tuple[pafs.FileSystem, str, str]:
    """(filesystem, path in it, display name) of a local path or a URI.

    Raises:
        GeoprepError: a URI that ``pyarrow.fs`` cannot resolve (unknown scheme, no
            credentials, bad bucket).
    """
    text = os.fspath(location)
    if "://" not in text:
        local = os.path.abspath(text)
        return pafs.LocalFileSystem(), Path(local).as_posix(), local
    try:
        fs, path = pafs.FileSystem.from_uri(text)
    except (ValueError, OSError) as exc:
        raise GeoprepError(f"cannot open URI {text!r} with pyarrow.fs: {exc}") from None
    return fs, path, text


def _kind(fs: pafs.FileSystem, path: str, name: str) -> pafs.FileType:
    try:
        return fs.get_file_info(path).type
    except OSError as exc:
        raise GeoprepError(f"cannot stat: {exc}", name) from None


def _format_of(name: str) -> Format:
    suffix = posixpath.splitext(name)[1].lower()
    if suffix not in FORMAT_OF_SUFFIX:
        raise GeoprepError(f"not a shard file: suffix {suffix!r}, expected one of "
                           f"{', '.join(sorted(FORMAT_OF_SUFFIX))}", name)
    return FORMAT_OF_SUFFIX[suffix]


def read_manifest_at(fs: pafs.FileSystem, root: str, name: str) -> dict[str, Any]:
    """Parse and validate ``<root>/manifest.json`` on ``fs``.

    Raises:
        GeoprepError: missing (an unfinished build has none), invalid JSON or schema.
    """
    where = posixpath.join(name, MANIFEST) if "://" in name else os.path.join(name, MANIFEST)
    try:
        with fs.open_input_stream(posixpath.join(root, MANIFEST)) as stream:
            text = stream.read().decode("utf-8")
    except FileNotFoundError:
        raise no_manifest(where) from None
    except (UnicodeDecodeError, OSError) as exc:
        raise GeoprepError(f"manifest unreadable: {exc}", where) from None
    return parse_manifest(text, where)


def shards_category_map(root: Location) -> str | None:
    """The category map the shards' masks were made with (the manifest's
    ``provenance.category_map``), None where it records none.

    Raises:
        GeoprepError: as :func:`read_manifest_at`.
    """
    return read_manifest_at(*filesystem(root))["provenance"].get("category_map")


def _wanted(names: Sequence[str], split: str | Sequence[str] | None, where: str) -> list[str]:
    if split is None:
        return sorted(names)
    wanted = [split] if isinstance(split, str) else list(split)
    missing = [s for s in wanted if s not in names]
    if missing:
        raise GeoprepError(f"split(s) {missing} not in the manifest; it has "
                           f"{sorted(names)}", where)
    return wanted


def manifest_shards(fs: pafs.FileSystem, root: str, name: str,
                    split: str | Sequence[str] | None, fmt: Format | None) -> list[ShardFile]:
    """The shards of a shards root in manifest order (splits sorted, or as asked).

    ``fmt`` None: Parquet when the build wrote it, else HDF5.

    Raises:
        GeoprepError: no/invalid manifest, an unknown split, or a format not built.
    """
    doc = read_manifest_at(fs, root, name)
    formats = doc["formats"]
    chosen = fmt or ("parquet" if "parquet" in formats else formats[0])
    if chosen not in formats:
        raise GeoprepError(f"the shards were built as {formats}, not {chosen!r}", name)
    out = []
    local = isinstance(fs, pafs.LocalFileSystem)
    for split_name in _wanted(list(doc["splits"]), split, name):
        for entry in doc["splits"][split_name]["shards"]:
            if local:  # entries are plain relative paths (validated); symlinks stay in
                inside(root, entry["file"], "shard file", posixpath.join(name, MANIFEST))
            if entry["format"] == chosen:
                out.append(ShardFile(fs, posixpath.join(root, entry["file"]),
                                     posixpath.join(name, entry["file"]), chosen,
                                     entry["samples"], split_name))
    return out


def resolve_shards(source: Location | Sequence[Location], split: str | Sequence[str] | None = None,
                   fmt: Format | None = None) -> list[ShardFile]:
    """The shard files of ``source``: a shards root (a folder or URI holding
    ``manifest.json``, e.g. ``<workdir>/shards``), one shard file, or a list of them.

    ``split`` (a name or names; None = every split) and ``fmt`` choose among a root's
    shards; for files the format follows the suffix (``.parquet``, ``.h5``/``.hdf5``)
    and ``split`` must be None.

    Raises:
        GeoprepError: a missing path, no manifest, an unknown split or format.
    """
    locations = [source] if isinstance(source, (str, os.PathLike)) else list(source)
    if not locations:
        raise GeoprepError("no shards given")
    out: list[ShardFile] = []
    for location in locations:
        fs, path, name = filesystem(location)
        kind = _kind(fs, path, name)
        if kind == pafs.FileType.Directory:
            out += manifest_shards(fs, path, name, split, fmt)
        elif kind == pafs.FileType.File:
            if split is not None:
                raise GeoprepError("split= applies to a shards root with a manifest, not to "
                                   "shard files", name)
            out.append(ShardFile(fs, path, name, _format_of(name)))
        elif "://" not in name and Path(name).name == "shards":  # a workdir's SHARDS_DIR, unbuilt
            raise no_manifest(os.path.join(name, MANIFEST))
        else:
            raise GeoprepError("no such shard file or shards folder", name)
    return out
