"""The manifest's shard checksums: BLAKE3 by default, sha256 on request, the same shard
bytes either way, and manifests of version 1 (sha256 only) still read and verified."""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import replace
from pathlib import Path

import blake3
import pytest
from typer.testing import CliRunner

from geoprep.cli import app
from geoprep.errors import GeoprepError
from geoprep.shards.manifest import MANIFEST_VERSION, read_manifest
from geoprep.shards.source import resolve_shards
from geoprep.stages.oracle import synth_workdir
from geoprep.stages.shards import ShardOptions, run_build_shards
from geoprep.stages.verify import run_verify

OPTIONS = ShardOptions(formats=("parquet", "hdf5"), samples_per_shard=3, workers=1,
                       val_fraction=0.3)
REFERENCE = {"blake3": lambda data: blake3.blake3(data).hexdigest(),
             "sha256": lambda data: hashlib.sha256(data).hexdigest()}


@pytest.fixture(scope="module")
def builds(tmp_path_factory):
    """One workdir built with --hash blake3 (the default), then copied and rebuilt with
    --hash sha256: (blake3 shards copy, sha256 shards, summary of the sha256 build)."""
    raw, work = synth_workdir(tmp_path_factory.mktemp("checksums"), frames=5)
    run_build_shards(raw, work, OPTIONS, progress=False, command="test")
    first = tmp_path_factory.mktemp("blake3") / "shards"
    shutil.copytree(work / "shards", first)
    summary = run_build_shards(raw, work, replace(OPTIONS, hash="sha256"), progress=False,
                               command="test")
    return first, work / "shards", summary


def _entries(folder: Path) -> list[dict]:
    doc = read_manifest(folder)
    return [e for split in doc["splits"].values() for e in split["shards"]]


@pytest.mark.parametrize("which, algorithm", [(0, "blake3"), (1, "sha256")])
def test_each_entry_carries_the_files_digest_of_its_algorithm(builds, which, algorithm):
    folder = builds[which]
    assert read_manifest(folder)["manifest_version"] == MANIFEST_VERSION == 2
    entries = _entries(folder)
    assert {"parquet", "hdf5"} == {e["format"] for e in entries}
    for entry in entries:
        other = ({"blake3", "sha256"} - {algorithm}).pop()
        assert other not in entry
        assert entry[algorithm] == REFERENCE[algorithm]((folder / entry["file"]).read_bytes())
    assert run_verify(folder).ok


def test_the_algorithm_changes_the_manifest_only_and_a_switch_rewrites_every_shard(builds):
    first, second, summary = builds
    assert summary.reused == 0  # a .done record with the other checksum is not reused
    def shard_files(folder: Path) -> list[str]:
        return sorted(p.relative_to(folder).as_posix() for p in folder.glob("*/*-*.*")
                      if p.suffix in (".parquet", ".h5"))

    files = shard_files(first)
    assert len(files) == 4 and files == shard_files(second)
    assert all((first / f).read_bytes() == (second / f).read_bytes() for f in files)
    strip = [{k: v for k, v in e.items() if k not in ("blake3", "sha256")}
             for e in _entries(first)]
    assert strip == [{k: v for k, v in e.items() if k not in ("blake3", "sha256")}
                     for e in _entries(second)]


def _as_version_1(src: Path, dest: Path) -> Path:
    """A copy of a sha256 build whose manifest says version 1 (the format before 2)."""
    shutil.copytree(src, dest)
    doc = json.loads((dest / "manifest.json").read_text())
    doc["manifest_version"] = 1
    (dest / "manifest.json").write_text(json.dumps(doc))
    return dest


def test_a_version_1_manifest_is_read_and_verified(builds, tmp_path):
    folder = _as_version_1(builds[1], tmp_path / "v1")
    assert run_verify(folder).ok
    assert [s.samples for s in resolve_shards(folder)] == \
        [e["samples"] for e in _entries(folder) if e["format"] == "parquet"]
    shard = folder / _entries(folder)[0]["file"]
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0x01
    shard.write_bytes(bytes(data))
    problems = run_verify(folder).problems
    assert any(p.startswith(f"{_entries(folder)[0]['file']}: sha256 differs") for p in problems)


@pytest.mark.parametrize("edit, message", [
    (lambda doc, e: doc.update(manifest_version=1), "expected one of sha256"),
    (lambda doc, e: e.update(sha256="0" * 64), "['blake3', 'sha256']"),
    (lambda doc, e: e.pop("blake3"), "no checksum"),
    (lambda doc, e: e.update(blake3="ABC"), "not 64 lower-case hex digits"),
])
def test_a_wrong_checksum_entry_is_refused_naming_the_manifest(builds, tmp_path, edit, message):
    folder = tmp_path / "shards"
    shutil.copytree(builds[0], folder)
    doc = json.loads((folder / "manifest.json").read_text())
    edit(doc, doc["splits"]["train"]["shards"][0])
    (folder / "manifest.json").write_text(json.dumps(doc))
    for read in (lambda: read_manifest(folder), lambda: resolve_shards(folder)):
        with pytest.raises(GeoprepError, match="lists shard files wrongly") as info:
            read()
        assert message in str(info.value) and "manifest.json" in str(info.value)
    result = CliRunner().invoke(app, ["verify", str(folder)])
    assert result.exit_code == 1 and "Traceback" not in result.output


def test_an_unknown_algorithm_is_refused(tmp_path):
    with pytest.raises(GeoprepError, match="--hash must be one of blake3, sha256"):
        replace(OPTIONS, hash="md5").validate()
    result = CliRunner().invoke(app, ["build-shards", str(tmp_path), "--hash", "md5"])
    assert result.exit_code == 2 and "md5" in result.output
