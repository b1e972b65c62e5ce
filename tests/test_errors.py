"""GeoprepError names its file: local paths as Path, URIs as given."""

from __future__ import annotations

from pathlib import Path

from geoprep.errors import GeoprepError, Skipped


def test_a_uri_is_kept_as_given():
    error = GeoprepError("invalid JSON", "s3://bucket/shards/manifest.json", 2)
    assert error.path == "s3://bucket/shards/manifest.json"
    assert str(error) == "s3://bucket/shards/manifest.json:2: invalid JSON"
    assert Skipped.from_error(error).path == "s3://bucket/shards/manifest.json"


def test_a_local_path_becomes_a_path():
    error = GeoprepError("missing", "work/masks")
    assert error.path == Path("work/masks") and isinstance(error.path, Path)
    assert str(error) == f"{Path('work/masks')}: missing"
    assert GeoprepError("bad", Path("a") / "b").path == Path("a/b")
    assert GeoprepError("no path").path is None and str(GeoprepError("no path")) == "no path"
