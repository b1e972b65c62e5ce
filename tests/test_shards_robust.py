"""build-shards under failure: SIGKILL part-way and resume to identical bytes; verify
finds corruption; bad inputs fail clearly or are skipped and recorded."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest

from geoprep.errors import GeoprepError
from geoprep.io.staging import staging_path
from geoprep.shards.manifest import read_manifest
from geoprep.workdir import GRAVITY_FILE
from geoprep.workdir import mask_path
from geoprep.stages.shards import ShardOptions, run_build_shards
from geoprep.stages.verify import run_verify
from geoprep.stages.oracle import synth_workdir

FRAMES = 6
OPTIONS = ShardOptions(formats=("parquet", "hdf5"), samples_per_shard=1, workers=1,
                       val_fraction=0.3)
ARGS = ["--format", "both", "--samples-per-shard", "1", "--workers", "1",
        "--val-fraction", "0.3", "-q"]


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    return synth_workdir(tmp_path_factory.mktemp("robust"), frames=FRAMES)


@pytest.fixture
def fresh(source, tmp_path):
    """A private copy of the raw root and workdir (tests modify them)."""
    raw, work = source
    shutil.copytree(raw, tmp_path / "raw")
    shutil.copytree(work, tmp_path / "work", ignore=shutil.ignore_patterns("shards"))
    return tmp_path / "raw", tmp_path / "work"


def _files(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def _cli(raw: Path, work: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "geoprep", "build-shards", str(raw), "-w",
                             str(work), *ARGS], start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def test_sigkill_part_way_then_resume_is_byte_identical(fresh, tmp_path):
    raw, work = fresh
    clean = tmp_path / "clean"
    shutil.copytree(work, clean)
    assert _cli(raw, clean).wait(120) == 0
    expected = _files(clean / "shards")
    assert len([k for k in expected if k.endswith(".h5")]) >= 6
    done = staging_path(work / "shards") / ".done"  # builds run in the staging folder
    for kill_after in (1, 3, 5):  # finished shards when the build is killed
        process = _cli(raw, work)
        deadline = time.monotonic() + 60
        while (len(list(done.glob("*.json"))) if done.is_dir() else 0) < kill_after:
            assert process.poll() is None, process.stderr.read()
            assert time.monotonic() < deadline
            time.sleep(0.005)
        os.killpg(process.pid, signal.SIGKILL)
        process.wait(30)
        assert not (work / "shards").exists()  # published only when complete
        assert not (done.parent / "manifest.json").exists()  # the manifest comes last
    assert _cli(raw, work).wait(120) == 0
    assert not list((work / "shards").rglob("*.tmp"))
    # the command line differs only in the workdir argument
    got, want = _files(work / "shards"), expected
    manifest_got = json.loads(got.pop("manifest.json"))
    manifest_want = json.loads(want.pop("manifest.json"))
    assert got == want
    for m in (manifest_got, manifest_want):
        m["provenance"]["command"] = m["provenance"]["workdir"] = ""
    assert manifest_got == manifest_want


def test_a_damaged_done_record_rebuilds_its_shard(fresh):
    """``.done`` records are not fsynced: one that a power loss emptied, truncated or
    filled with garbage reads as unfinished, and the re-run rebuilds identical bytes."""
    raw, work = fresh
    run_build_shards(raw, work, OPTIONS, progress=False, command="test")
    expected = _files(work / "shards")
    records = sorted((work / "shards" / ".done").glob("*.json"))
    damage = (b"", records[1].read_bytes()[:40], b"\xff\xfe\x00garbage", b"0")
    for record, data in zip(records, damage):
        record.write_bytes(data)
        shard = work / "shards" / json.loads(expected[record.relative_to(
            work / "shards").as_posix()])["files"][0]["file"]
        shard.unlink()  # rebuilt only because its record no longer vouches for it
    summary = run_build_shards(raw, work, OPTIONS, progress=False, command="test")
    assert summary.reused == len(records) - len(damage)
    assert _files(work / "shards") == expected


def test_verify_reports_flipped_byte_truncation_and_missing_file(fresh):
    raw, work = fresh
    run_build_shards(raw, work, OPTIONS, progress=False, command="test")
    shards = work / "shards"
    assert run_verify(shards).ok
    manifest = read_manifest(shards)
    files = [s["file"] for split in manifest["splits"].values() for s in split["shards"]]
    parquet = next(f for f in files if f.endswith(".parquet"))
    h5 = next(f for f in files if f.endswith(".h5"))
    for name in (parquet, h5):
        path = shards / name
        data = bytearray(path.read_bytes())
        data[len(data) // 2] ^= 0x01
        path.write_bytes(bytes(data))
        problems = run_verify(shards).problems
        assert any(p.startswith(f"{name}: blake3 differs") for p in problems), problems
    truncated = next(f for f in files if f.endswith(".h5") and f != h5)
    path = shards / truncated
    path.write_bytes(path.read_bytes()[:-100])
    assert any(p.startswith(f"{truncated}: ") and "truncated" in p
               for p in run_verify(shards).problems)
    missing = next(f for f in files if f.endswith(".parquet") and f != parquet)
    (shards / missing).unlink()
    assert f"{missing}: listed in the manifest but missing" in run_verify(shards).problems


def test_verify_names_the_record_that_does_not_decode(fresh):
    """A shard rewritten with a consistent checksum but a corrupt image in one record."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from geoprep.io.digest import file_digest
    from geoprep.shards.manifest import write_manifest

    raw, work = fresh
    run_build_shards(raw, work, replace(OPTIONS, samples_per_shard=4, formats=("parquet",)),
                     progress=False, command="test")
    shards = work / "shards"
    manifest = read_manifest(shards)
    entry = manifest["splits"]["train"]["shards"][0]
    table = pq.read_table(shards / entry["file"])
    rows = table.to_pylist()
    rows[1]["image"]["bytes"] = rows[1]["image"]["bytes"][:200]
    pq.write_table(pa.Table.from_pylist(rows, schema=table.schema), shards / entry["file"])
    entry.update(bytes=(shards / entry["file"]).stat().st_size,
                 blake3=file_digest(shards / entry["file"], "blake3"))
    write_manifest(shards, manifest)
    problems = run_verify(shards).problems
    assert len(problems) == 1 and f"{entry['file']} record 1 (" in problems[0], problems
    assert "field image" in problems[0]


def _corrupt(raw: Path, work: Path) -> dict[str, Path]:
    """One bad input of each kind, in the train split's frames of the synthetic drive."""
    drive = next((raw / "2011_01_01").glob("*_sync"))
    png = drive / "image_02" / "data" / f"{2:010d}.png"
    png.write_bytes(png.read_bytes()[:-40])
    scan = drive / "velodyne_points" / "data" / f"{3:010d}.bin"
    scan.write_bytes(scan.read_bytes()[:-6])
    mask = mask_path(work, drive.name, 3, 2)
    mask.unlink()
    import pyarrow.compute as pc
    import pyarrow.parquet as pq
    table = pq.read_table(work / GRAVITY_FILE)
    keep = pc.invert(pc.equal(table.column("frame"), 4))
    pq.write_table(table.filter(keep), work / GRAVITY_FILE)
    return {"png": png, "scan": scan, "mask": mask}


def test_bad_inputs_fail_with_a_clear_message_and_keep_finished_shards(fresh):
    raw, work = fresh
    _corrupt(raw, work)
    with pytest.raises(GeoprepError) as info:
        run_build_shards(raw, work, OPTIONS, progress=False)
    message = str(info.value)
    assert (f"mask missing: run `geoprep segment --camera 3 --model pspnet.onnx -w {work}`" in message
            or "no gravity row" in message and f"run `geoprep gravity {raw} -w {work}` again" in message)
    os.remove(work / GRAVITY_FILE)  # planning errors come first; now the worker ones
    with pytest.raises(GeoprepError, match=f"run `geoprep gravity {raw} -w {work}` first"):
        run_build_shards(raw, work, OPTIONS, progress=False)


def test_worker_errors_fail_and_finished_shards_stay(fresh):
    raw, work = fresh
    drive = next((raw / "2011_01_01").glob("*_sync"))
    scan = drive / "velodyne_points" / "data" / f"{3:010d}.bin"
    original = scan.read_bytes()
    scan.write_bytes(original[:-6])
    with pytest.raises(GeoprepError, match="not a multiple of 16") as info:
        run_build_shards(raw, work, OPTIONS, progress=False)
    assert str(scan) in str(info.value)
    assert not (work / "shards").exists()  # nothing published by a failed build
    written = list(staging_path(work / "shards").glob("*/*.parquet"))  # kept to resume
    assert written
    scan.write_bytes(original)
    png = drive / "image_02" / "data" / f"{2:010d}.png"
    png.write_bytes(png.read_bytes()[:-40])
    with pytest.raises(GeoprepError, match="PNG (truncated|corrupt|incomplete)"):
        run_build_shards(raw, work, OPTIONS, progress=False)
    assert all(p.exists() for p in written)


def test_skip_records_every_bad_input_in_the_manifest(fresh):
    raw, work = fresh
    bad = _corrupt(raw, work)
    summary = run_build_shards(raw, work, replace(OPTIONS, on_error="skip"), progress=False,
                               command="test")
    manifest = read_manifest(work / "shards")
    reasons = {s["path"]: s["reason"] for s in manifest["skipped"]}
    assert "mask missing" in reasons[str(bad["mask"])]
    assert any("no gravity row" in r for r in reasons.values())
    assert "PNG" in reasons[str(bad["png"])]
    assert "multiple of 16" in reasons[str(bad["scan"])]
    assert manifest["totals"]["skipped"] == len(manifest["skipped"]) == len(summary.skipped)
    built = {(r["frame"], r["side"]) for f in (work / "shards").glob("*/*.parquet")
             for r in __import__("pyarrow.parquet", fromlist=["x"]).read_table(
                 f, columns=["frame", "side"]).to_pylist()}
    skipped = {(int(s["sample"].split()[1]), s["sample"].split()[2]) for s in manifest["skipped"]}
    assert built and not built & skipped
    assert manifest["totals"]["samples"] + len(skipped) == 2 * (FRAMES - 2)
    assert run_verify(work / "shards").ok


def test_split_line_naming_a_missing_frame(fresh, tmp_path):
    raw, work = fresh
    drive = next((raw / "2011_01_01").glob("*_sync")).name
    split = tmp_path / "train_files.txt"
    split.write_text(f"2011_01_01/{drive} {2:010d} l\n\n2011_01_01/{drive} {99:010d} r\n")
    options = replace(OPTIONS, splits=(str(split),))
    with pytest.raises(GeoprepError, match="does not exist: no image_03 frame 99") as info:
        run_build_shards(raw, work, options, progress=False)
    assert f"{split}:3:" in str(info.value)
    run_build_shards(raw, work, replace(options, on_error="skip"), progress=False)
    manifest = read_manifest(work / "shards")
    assert manifest["totals"]["samples"] == 1
    assert manifest["skipped"][0]["line"] == 3
