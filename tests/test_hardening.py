"""Issue 14's defects, one test each, on a tiny synthetic drive: bad input gives exit 1
and one line naming the file (and line), nothing is written outside the workdir, and a
failed rebuild keeps the last good dataset."""

from __future__ import annotations

import errno
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from geoprep.cli import app
from geoprep.errors import GeoprepError
from geoprep.io.atomic import storage_errno
from geoprep.io.lock import LOCK_FILE, workdir_lock
from geoprep.io.staging import staging_path
from geoprep.kitti.calib import load_calibration
from geoprep.kitti.timestamps import format_timestamp, read_timestamps
from geoprep.shards.manifest import read_manifest
from geoprep.shards.source import resolve_shards
from geoprep.stages.oracle import synth_workdir
from geoprep.train.checkpoint import load_checkpoint
from tests import onnx_models

FRAMES = 4
BUILD = ["--samples-per-shard", "2", "--workers", "1", "--val-fraction", "0.3", "-q"]


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    return synth_workdir(tmp_path_factory.mktemp("hardening"), frames=FRAMES)


@pytest.fixture
def fresh(source, tmp_path):
    """Private copies (raw root, workdir) of the synthetic drive and its stage outputs."""
    raw, work = source
    shutil.copytree(raw, tmp_path / "raw")
    shutil.copytree(work, tmp_path / "work")
    return tmp_path / "raw", tmp_path / "work"


def drive_dir(raw: Path) -> Path:
    return next(raw.glob("2011_*/2011_*_drive_*_sync"))


def date_dir(raw: Path) -> Path:
    return drive_dir(raw).parent


def cli(*args: str):
    return CliRunner().invoke(app, [str(a) for a in args])


def one_line_error(result, *fragments: str) -> str:
    """Assert exit 1 and a single ``error:`` line holding every fragment; return it."""
    assert result.exit_code == 1, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    assert "Traceback" not in result.output
    for fragment in fragments:
        assert fragment in lines[0], result.output
    return lines[0]


def build(raw: Path, work: Path, *extra: str):
    return cli("build-shards", raw, "-w", work, *BUILD, *extra)


def files_under(folder: Path) -> set[Path]:
    return {p for p in folder.rglob("*") if p.is_file()}


# 1. split names and split-file lines stay inside their roots ---------------------------

def test_split_names_cannot_leave_the_workdir(fresh, tmp_path):
    raw, work = fresh
    name = drive_dir(raw).name
    split = tmp_path / "files.txt"
    split.write_text(f"{date_dir(raw).name}/{name} 0000000001 l\n")
    before = files_under(tmp_path) - files_under(work)
    for spec in (f"../../../../{tmp_path}/x/ESCAPE={split}", f"{tmp_path}/ABS={split}"):
        one_line_error(build(raw, work, "--splits", spec), "split name", "not a plain name")
    dotted = tmp_path / ".._files.txt"
    dotted.write_text(split.read_text())
    one_line_error(build(raw, work, "--splits", dotted), str(dotted), "'..'")
    assert files_under(tmp_path) - files_under(work) == before | {dotted}
    assert not (work / "shards").exists() and not staging_path(work / "shards").exists()


def test_split_lines_naming_parent_folders_are_refused(fresh, tmp_path):
    raw, work = fresh
    split = tmp_path / "train_files.txt"
    split.write_text(f"{date_dir(raw).name}/{drive_dir(raw).name} 0000000001 l\n"
                     "../.. 0000000001 l\n")
    one_line_error(build(raw, work, "--splits", split), f"{split}:2:", "date folder '..'")


# 2. the workdir lock ---------------------------------------------------------------------

HOLD = ("import sys, time; from geoprep.io.lock import workdir_lock\n"
        "with workdir_lock(sys.argv[1], 'holder'):\n"
        "    print('held', flush=True); time.sleep(60)\n")


def _holder(work: Path) -> subprocess.Popen:
    process = subprocess.Popen([sys.executable, "-c", HOLD, str(work)], stdout=subprocess.PIPE,
                               text=True)
    assert process.stdout.readline().strip() == "held"
    return process


def test_a_second_writer_is_refused_naming_the_holder(fresh):
    raw, work = fresh
    holder = _holder(work)
    try:
        for command in (["build-shards", raw, "-w", work, *BUILD], ["gravity", raw, "-w", work,
                                                                     "-q"]):
            one_line_error(cli(*command), "workdir is in use by `geoprep holder`",
                           f"pid {holder.pid}")
    finally:
        holder.kill()
        holder.wait()
    assert not (work / "shards").exists()


def test_a_dead_holders_lock_is_taken_over(fresh):
    raw, work = fresh
    holder = _holder(work)
    os.kill(holder.pid, signal.SIGKILL)
    holder.wait()
    assert json.loads((work / LOCK_FILE).read_text())["pid"] == holder.pid  # stale record
    with workdir_lock(work, "test"):
        record = json.loads((work / LOCK_FILE).read_text())
        assert record["pid"] == os.getpid() and record["command"] == "test"
        with workdir_lock(work, "nested"):  # re-entrant in one process (demo's stages)
            pass
    assert build(raw, work).exit_code == 0


# 3, 4. timestamps increase strictly; present Velodyne timestamp files must parse ----------

def _replace_line(path: Path, index: int, text: str) -> None:
    lines = path.read_text().split("\n")
    lines[index] = text
    path.write_text("\n".join(lines))


def test_repeated_or_backward_oxts_timestamps_are_refused(fresh):
    raw, work = fresh
    stamps = drive_dir(raw) / "oxts" / "timestamps.txt"
    lines = stamps.read_text().split("\n")
    _replace_line(stamps, 2, lines[1])
    one_line_error(cli("gravity", raw, "-w", work, "-q"), f"{stamps}:3:", "repeats")
    one_line_error(cli("depth", raw, "-w", work, "-q", "--workers", "1"), f"{stamps}:3:")
    _replace_line(stamps, 2, lines[0])
    one_line_error(cli("gravity", raw, "-w", work, "-q"), f"{stamps}:3:", "back in time")


def _delete_line(path: Path, index: int) -> None:
    lines = path.read_text().rstrip("\n").split("\n")
    del lines[index]
    path.write_text("\n".join(lines) + "\n")


def _gravity_rows(work: Path) -> dict[int, dict]:
    """frame -> its row of ``gravity.parquet`` (column -> value)."""
    table = pq.read_table(work / "gravity.parquet").to_pylist()
    return {row["frame"]: row for row in table}


def test_a_line_deleted_from_the_oxts_timestamps_is_found_at_its_gap(fresh):
    """Deleting line 3 shifts no later packet's time: ``fail`` names the file, the line
    after the gap and the gap; ``skip`` records frame 2 and every other packet keeps its
    clean row (its true time; only the LiDAR check of frame 3 changes, its scan's motion
    now interpolated without packet 2)."""
    raw, work = fresh
    clean = _gravity_rows(work)
    stamps = drive_dir(raw) / "oxts" / "timestamps.txt"
    _delete_line(stamps, 2)
    one_line_error(cli("gravity", raw, "-w", work, "-q"),
                   f"{stamps}:3: 1 timestamp line(s) missing (gap of ", "ms after line 2)")
    one_line_error(cli("depth", raw, "-w", work, "-q", "--workers", "1"), f"{stamps}:3:")
    result = cli("gravity", raw, "-w", work, "-q", "--on-error", "skip")
    assert result.exit_code == 0, result.output
    rows = _gravity_rows(work)
    own = [c for c in clean[0] if not c.startswith("lidar")]
    assert sorted(rows) == [0, 1, 3] and "timestamp_ns" in own
    assert all(rows[f][c] == clean[f][c] for f in rows for c in own)
    skipped = json.loads((work / "gravity.report.json").read_text())["skipped"]
    assert [(s["path"], s["line"]) for s in skipped] == [(str(stamps), 3)], skipped
    assert skipped[0]["reason"].startswith("no timestamp line for frame 2: 1 timestamp line(s)")
    result = cli("depth", raw, "-w", work, "--on-error", "skip", "--workers", "1", "-q")
    assert result.exit_code == 0, result.output
    skipped = json.loads((work / "depth/report.json").read_text())["skipped"]
    assert {s["path"] for s in skipped} == {str(stamps)}, skipped


@pytest.mark.parametrize("index", [0, FRAMES - 1])
def test_an_oxts_timestamps_file_short_without_a_gap_is_refused_under_both_policies(fresh, index):
    """A line lost at the start or at the end leaves no gap: which one it was cannot be
    told, so no packet's time can be trusted and even ``skip`` refuses (the drive)."""
    raw, work = fresh
    stamps = drive_dir(raw) / "oxts" / "timestamps.txt"
    _delete_line(stamps, index)
    for policy in ("fail", "skip"):
        for stage in (["gravity"], ["build-shards", *BUILD]):
            one_line_error(cli(*stage, raw, "-w", work, "-q", "--on-error", policy),
                           f"{stamps}: ", f"1 timestamp line(s) missing ({FRAMES - 1} lines "
                           f"for {FRAMES} frames) and no gap")


def test_a_dropped_oxts_packet_with_all_its_lines_still_works(fresh):
    """A real drive's gap: a packet dropped by the logger leaves a 2-period step in the
    times with as many lines as packets; it is no error and changes no other row."""
    raw, work = fresh
    stamps = drive_dir(raw) / "oxts" / "timestamps.txt"
    lines = stamps.read_text().rstrip("\n").split("\n")
    ns = read_timestamps(stamps).ns
    for i in range(2, FRAMES):  # packets 2.. logged one period later: a gap after line 2
        lines[i] = format_timestamp(int(ns[i]) + 100_000_000)
    stamps.write_text("\n".join(lines) + "\n")
    result = cli("gravity", raw, "-w", work, "-q")
    assert result.exit_code == 0, result.output
    rows = _gravity_rows(work)
    assert sorted(rows) == list(range(FRAMES))
    assert [rows[f]["timestamp_ns"] for f in range(FRAMES)] == [int(ns[0]), int(ns[1])] + [
        int(ns[i]) + 100_000_000 for i in range(2, FRAMES)]
    assert cli("depth", raw, "-w", work, "-q", "--workers", "1").exit_code == 0


def _depth_pngs(work: Path) -> dict[str, bytes]:
    return {p.relative_to(work).as_posix(): p.read_bytes()
            for p in sorted(work.glob("depth/*/proj_depth/*/*/*.png"))}


@pytest.mark.parametrize("name", ["timestamps.txt", "timestamps_start.txt", "timestamps_end.txt"])
def test_a_line_deleted_from_a_velodyne_timestamps_file_shifts_no_scan(fresh, name):
    """A middle line deleted: the later scans keep their true times (their depth maps are
    the clean ones), the scan at the gap falls back with a warning naming the file. The
    first line deleted: the three files disagree and the stage refuses."""
    raw, work = fresh
    assert cli("depth", raw, "-w", work, "-q", "--workers", "1").exit_code == 0
    clean = _depth_pngs(work)
    stamps = drive_dir(raw) / "velodyne_points" / name
    original = stamps.read_text()
    _delete_line(stamps, 1)
    result = cli("depth", raw, "-w", work, "--workers", "1", "--force")
    assert result.exit_code == 0, result.output
    assert f"{name} (1 scan(s)) without a time" in result.output
    changed = {k for k, v in _depth_pngs(work).items() if clean[k] != v}
    assert changed and all(k.endswith("0000000001.png") for k in changed), changed
    stamps.write_text(original)
    _delete_line(stamps, 0)
    one_line_error(cli("depth", raw, "-w", work, "-q", "--workers", "1", "--force"),
                   str(stamps), "is not inside its spin")


@pytest.mark.parametrize("name", ["timestamps.txt", "timestamps_start.txt"])
def test_unreadable_velodyne_timestamps_are_not_dropped_silently(fresh, name):
    raw, work = fresh
    stamps = drive_dir(raw) / "velodyne_points" / name
    _replace_line(stamps, 1, "garbage")
    one_line_error(cli("depth", raw, "-w", work, "-q", "--workers", "1"), f"{stamps}:2:",
                   "not a timestamp")


def test_scans_left_without_a_time_are_warned_about(fresh):
    raw, work = fresh
    stamps = drive_dir(raw) / "velodyne_points" / "timestamps_start.txt"
    stamps.write_text("\n".join(stamps.read_text().split("\n")[:2]) + "\n")
    result = cli("depth", raw, "-w", work, "-q", "--workers", "1")
    assert result.exit_code == 0
    assert f"timestamps_start.txt ({FRAMES - 2} scan(s)) without a time" in result.output


def test_blank_timestamp_lines_stay_allowed(fresh):
    raw, work = fresh
    stamps = drive_dir(raw) / "velodyne_points" / "timestamps_start.txt"
    _replace_line(stamps, 1, "")
    assert cli("depth", raw, "-w", work, "-q", "--workers", "1").exit_code == 0


# 5, 6. calibration: rotations are rotations, keys appear once, S_rect fits the images ----

def test_a_rotation_that_is_not_one_is_refused(fresh):
    raw, work = fresh
    path = date_dir(raw) / "calib_velo_to_cam.txt"
    text = path.read_text()
    line = next(i for i, l in enumerate(text.split("\n"), 1) if l.startswith("R:"))
    values = text.split("\n")[line - 1].split()
    _replace_line(path, line - 1, " ".join(["R:", "5.0"] + values[2:]))
    one_line_error(cli("gravity", raw, "-w", work, "-q"), f"{path}:{line}:",
                   "'R' is not a rotation")


def test_the_real_calibration_passes_the_rotation_check(kitti_sample):
    calib = load_calibration(kitti_sample / "2011_09_26")
    assert abs(np.linalg.det(calib.R_cam_imu) - 1) < 1e-5


def test_a_key_given_twice_is_refused(fresh):
    raw, work = fresh
    path = date_dir(raw) / "calib_imu_to_velo.txt"
    path.write_text(path.read_text().rstrip("\n") + "\nT: 1 2 3\n")
    count = len(path.read_text().rstrip("\n").split("\n"))
    one_line_error(cli("gravity", raw, "-w", work, "-q"), f"{path}:{count}:",
                   "key 'T' given twice")


def test_s_rect_disagreeing_with_the_images_is_refused(fresh):
    raw, work = fresh
    path = date_dir(raw) / "calib_cam_to_cam.txt"
    lines = path.read_text().split("\n")
    index = next(i for i, l in enumerate(lines) if l.startswith("S_rect_02:"))
    _replace_line(path, index, "S_rect_02: 2.000000e+02 6.400000e+01")
    image = drive_dir(raw) / "image_02" / "data" / "0000000000.png"
    one_line_error(cli("depth", raw, "-w", work, "-q", "--workers", "1"), str(image),
                   "expected 200x64", "S_rect_02")


# 7, 20. segmentation models that break the contract; images that do --------------------

def _nan_model(path: Path) -> Path:
    from onnx import helper
    nodes = [helper.make_node("Sub", ["image", "image"], ["zero"]),
             helper.make_node("Div", ["zero", "zero"], ["logits"])]
    return onnx_models.save(nodes, [onnx_models.tensor("image", onnx_models.DYNAMIC)],
                            [onnx_models.tensor("logits", onnx_models.DYNAMIC)], path)


def _rank_lie(path: Path) -> Path:
    from onnx import TensorProto, helper
    shape = helper.make_tensor("shape", TensorProto.INT64, [3], [0, 3, -1])
    return onnx_models.save([helper.make_node("Reshape", ["image", "shape"], ["logits"])],
                            [onnx_models.tensor("image", onnx_models.DYNAMIC)],
                            [onnx_models.tensor("logits", onnx_models.DYNAMIC)], path, [shape])


def _segment(raw: Path, work: Path, model: Path, *extra: str):
    return cli("segment", raw, "--model", model, "-w", work, "-q", "--force", *extra)


def test_a_model_that_outputs_nan_writes_no_mask(fresh, tmp_path):
    raw, work = fresh
    before = {p: p.read_bytes() for p in files_under(work / "masks")}
    model = _nan_model(tmp_path / "nan.onnx")
    one_line_error(_segment(raw, work / "new", model), str(model), "NaN or inf")
    assert not list((work / "new" / "masks").rglob("*.png"))
    assert {p: p.read_bytes() for p in files_under(work / "masks")} == before


def test_a_model_lying_about_its_rank_is_named_by_the_shape_it_produces(fresh, tmp_path):
    raw, work = fresh
    model = _rank_lie(tmp_path / "lie.onnx")
    line = one_line_error(_segment(raw, work / "new", model), str(model), "expected (N, C, h, w)")
    assert "shape []" not in line and "has shape (" in line


def test_segment_refuses_wrong_size_and_non_rgb_images(fresh, tmp_path):
    import cv2
    raw, work = fresh
    model = onnx_models.colour_classes(tmp_path / "c.onnx")
    image = drive_dir(raw) / "image_02" / "data" / "0000000001.png"
    original = cv2.imread(str(image))
    cv2.imwrite(str(image), original[:, :-2])
    one_line_error(_segment(raw, work / "a", model), str(image), "158x64", "expected 160x64")
    cv2.imwrite(str(image), cv2.cvtColor(original, cv2.COLOR_BGR2GRAY))
    one_line_error(_segment(raw, work / "b", model), str(image), "1 channel(s)",
                   "8-bit RGB")
    skipped = _segment(raw, work / "b", model, "--on-error", "skip")
    assert skipped.exit_code == 0 and "skipped 1 image(s)" in skipped.output


# 8. an empty dataset is an error ---------------------------------------------------------

def test_an_empty_dataset_is_not_a_success(fresh):
    raw, work = fresh
    shutil.rmtree(drive_dir(raw) / "image_02")
    one_line_error(build(raw, work), "nothing to build")
    assert not (work / "shards" / "manifest.json").exists()


# 9, 10, 11. manifests: confined, consistent, no duplicates ------------------------------

@pytest.fixture
def built(fresh):
    raw, work = fresh
    assert build(raw, work).exit_code == 0
    return raw, work, work / "shards"


def _edit_manifest(folder: Path, edit) -> None:
    path = folder / "manifest.json"
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))


def _first(doc: dict) -> dict:
    return doc["splits"]["train"]["shards"][0]


@pytest.mark.parametrize("file", ["/etc/passwd", "../../../../etc/passwd", "train/../../x.parquet",
                                  "train/.hidden.parquet"])
def test_manifest_entries_cannot_leave_the_shards_folder(built, file):
    _, _, folder = built
    _edit_manifest(folder, lambda doc: _first(doc).update(file=file))
    line = one_line_error(cli("verify", folder), "manifest.json", "lists shard files wrongly")
    assert "root:" not in line  # /etc/passwd was never read
    for read in (lambda: read_manifest(folder), lambda: resolve_shards(folder)):
        with pytest.raises(GeoprepError, match="lists shard files wrongly"):
            read()


def test_a_symlinked_shard_pointing_outside_is_refused(built, tmp_path):
    _, _, folder = built
    shard = folder / _first(json.loads((folder / "manifest.json").read_text()))["file"]
    outside = tmp_path / "outside.parquet"
    shutil.move(shard, outside)
    shard.symlink_to(outside)
    result = cli("verify", folder)
    assert result.exit_code == 1 and "resolves outside" in result.output
    with pytest.raises(GeoprepError, match="resolves outside"):
        resolve_shards(folder)


def test_verify_catches_a_format_mismatch(built):
    _, _, folder = built
    _edit_manifest(folder, lambda doc: _first(doc).update(format="hdf5"))
    one_line_error(cli("verify", folder), "does not end in .h5")
    doc = json.loads((folder / "manifest.json").read_text())
    entry = _first(doc)
    renamed = entry["file"].replace(".parquet", ".h5")
    (folder / entry["file"]).rename(folder / renamed)  # Parquet bytes under an HDF5 name
    entry["file"] = renamed
    (folder / "manifest.json").write_text(json.dumps(doc))
    result = cli("verify", folder)
    assert result.exit_code == 1 and "unreadable as hdf5" in result.output


def test_a_duplicated_manifest_entry_is_refused(built):
    _, _, folder = built
    _edit_manifest(folder, lambda doc: doc["splits"]["train"]["shards"].append(_first(doc)))
    one_line_error(cli("verify", folder), "listed twice")


# 12. disk full ---------------------------------------------------------------------------

def test_disk_full_is_one_line_naming_the_file(fresh, monkeypatch):
    raw, work = fresh
    real_fsync = os.fsync

    def full(fd):  # the disk fills while a shard is written
        if ".parquet." in os.readlink(f"/proc/self/fd/{fd}"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_fsync(fd)

    monkeypatch.setattr(os, "fsync", full)
    line = one_line_error(build(raw, work), "no space left on device", ".parquet")
    assert str(work / "shards") in line or str(staging_path(work / "shards")) in line
    monkeypatch.undo()
    assert not list(staging_path(work / "shards").rglob("*.tmp"))


def test_storage_errors_reported_in_a_message_only_are_recognised():
    assert storage_errno(OSError("IOError: [Errno 28] No space left on device")) == errno.ENOSPC
    assert storage_errno(OSError(errno.EDQUOT, "quota")) == errno.EDQUOT
    assert storage_errno(OSError(errno.EACCES, "denied")) is None


# 13. Velodyne scans: exact size, finite, plausible range ---------------------------------

@pytest.mark.parametrize("extra", [1, 2, 3])
def test_a_scan_with_stray_bytes_is_refused_with_its_true_size(fresh, extra):
    raw, work = fresh
    scan = drive_dir(raw) / "velodyne_points" / "data" / "0000000001.bin"
    size = scan.stat().st_size + extra
    scan.write_bytes(scan.read_bytes() + b"\0" * extra)
    one_line_error(cli("depth", raw, "-w", work, "-q", "--workers", "1"), str(scan),
                   f"size {size} bytes")


def test_a_point_at_1e30_m_is_refused_not_clipped(fresh):
    raw, work = fresh
    scan = drive_dir(raw) / "velodyne_points" / "data" / "0000000001.bin"
    points = np.fromfile(scan, dtype="<f4").reshape(-1, 4)
    points[7, 0] = 1e30
    points.tofile(scan)
    one_line_error(cli("depth", raw, "-w", work, "-q", "--workers", "1"), str(scan),
                   "point 7 is 1e+30 m away")


# 14, 15. checkpoints: empty and diverged ----------------------------------------------

def _checkpoint(path: Path, value: float) -> Path:
    from geoprep.train.checkpoint import FORMAT
    torch.save({"format": FORMAT, "model": {"w": torch.full((2,), value)}, "optimizer": {},
                "rng": torch.zeros(1, dtype=torch.uint8), "epoch": 0, "batch": 0, "step": 0,
                "config": "{}"}, path)
    return path


def test_empty_and_diverged_checkpoints_are_refused(tmp_path):
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    with pytest.raises(GeoprepError, match="not a loadable state-dict checkpoint"):
        load_checkpoint(empty)
    assert load_checkpoint(_checkpoint(tmp_path / "ok.pt", 1.0))["model"]["w"].sum() == 2
    with pytest.raises(GeoprepError, match="'w' holds NaN or inf"):
        load_checkpoint(_checkpoint(tmp_path / "nan.pt", float("nan")))


@pytest.mark.parametrize("kind", ["empty", "diverged"])
def test_evaluate_of_a_bad_checkpoint_is_one_line(built, tmp_path, kind):
    _, work, folder = built
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    last = run / "checkpoints" / "last.pt"
    if kind == "empty":
        last.write_bytes(b"")
    else:
        _checkpoint(last, float("nan"))
    result = cli("evaluate", run, folder, "--split", "train")
    line = one_line_error(result, str(last))
    assert "IndexError" not in line and "depths must be positive" not in line


# 19. a failed rebuild keeps the last good dataset ----------------------------------------

def test_a_failed_rebuild_keeps_the_last_good_dataset(built):
    raw, work, folder = built
    good = {p.relative_to(folder): p.read_bytes() for p in files_under(folder)}
    image = drive_dir(raw) / "image_02" / "data" / "0000000002.png"
    intact = image.read_bytes()
    image.write_bytes(intact[:200])
    one_line_error(build(raw, work, "--samples-per-shard", "1"), str(image))
    assert {p.relative_to(folder): p.read_bytes() for p in files_under(folder)} == good
    verified = cli("verify", folder)
    assert verified.exit_code == 0 and "OK" in verified.output
    assert len(resolve_shards(folder)) == sum(len(s["shards"]) for s in
                                              read_manifest(folder)["splits"].values())
    image.write_bytes(intact)
    assert build(raw, work, "--samples-per-shard", "1").exit_code == 0
    assert not staging_path(folder).exists()
    manifest = read_manifest(folder)
    assert all(s["samples"] == 1 for split in manifest["splits"].values()
               for s in split["shards"])
    assert cli("verify", folder).exit_code == 0


def test_an_interrupted_publish_is_recovered(built):
    raw, work, folder = built
    old = folder.parent / f".{folder.name}.old"
    folder.rename(old)  # as if killed between the fallback's two renames
    assert build(raw, work).exit_code == 0
    assert not old.exists() and cli("verify", folder).exit_code == 0


# issue 14 (b): what the fault suite found in train and evaluate -------------------------

TINY_TRAIN = ["--height", "64", "--width", "64", "--batch-size", "2", "--max-steps", "1",
              "--keep-checkpoints", "0", "--quiet"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory, source):
    """(shards, run folder) of one clean training step, shared (tests mutate copies)."""
    root = tmp_path_factory.mktemp("trained")
    raw, work = source
    shutil.copytree(work, root / "work")
    assert build(raw, root / "work").exit_code == 0
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    result = cli("train", root / "work" / "shards", *TINY_TRAIN, "--workers", "0",
                 "--out", root / "run")
    torch.set_num_threads(threads)
    assert result.exit_code == 0, result.output
    return root / "work" / "shards", root / "run"


def _copy_run(trained, tmp_path) -> tuple[Path, Path]:
    shards, run = trained
    shutil.copytree(run, tmp_path / "run")
    return shards, tmp_path / "run"


@pytest.mark.parametrize("workers", ["0", "1"])
def test_a_corrupt_image_in_a_shard_is_one_line_naming_the_shard(trained, tmp_path, capfd,
                                                                 workers):
    """A flipped byte in a PNG inside a shard: the error names the shard and the record,
    libpng prints nothing (the CRCs are checked first), and a DataLoader worker's error
    is not printed with the worker's traceback."""
    shards, _ = trained
    shutil.copytree(shards, tmp_path / "shards")
    shard = sorted((tmp_path / "shards").glob("train/*.parquet"))[0]
    data = bytearray(shard.read_bytes())
    data[8423] ^= 5  # inside the first record's left image
    shard.write_bytes(bytes(data))
    capfd.readouterr()
    result = cli("train", tmp_path / "shards", *TINY_TRAIN, "--workers", workers,
                 "--out", tmp_path / "run")
    one_line_error(result, f"{shard}: ", "frame 1 side l: PNG corrupt: CRC mismatch")
    assert capfd.readouterr().err == ""


def test_a_shard_string_that_is_not_utf8_is_one_line_naming_the_shard(trained, tmp_path):
    """A flipped byte in a record's drive name used to end in a UnicodeDecodeError
    traceback from pyarrow."""
    shards, _ = trained
    shutil.copytree(shards, tmp_path / "shards")
    shard = sorted((tmp_path / "shards").glob("train/*.parquet"))[0]
    data = bytearray(shard.read_bytes())
    data[data.index(b"2011_01_01_drive") + 12] ^= 0xE5  # 'r' -> 0x97: not UTF-8
    shard.write_bytes(bytes(data))
    one_line_error(cli("train", tmp_path / "shards", *TINY_TRAIN, "--workers", "0",
                       "--out", tmp_path / "run"), str(shard), "cannot read records")


def test_a_library_error_of_several_lines_is_printed_as_one(trained, tmp_path):
    """pyarrow's message for a damaged page header spans two lines."""
    shards, _ = trained
    shutil.copytree(shards, tmp_path / "shards")
    shard = sorted((tmp_path / "shards").glob("train/*.parquet"))[0]
    data = bytearray(shard.read_bytes())
    data[10] ^= 2  # the first page header
    shard.write_bytes(bytes(data))
    one_line_error(cli("train", tmp_path / "shards", *TINY_TRAIN, "--workers", "0",
                       "--out", tmp_path / "run"), str(shard), "cannot read records")


@pytest.mark.parametrize("edit, message", [
    (lambda m: m.reshape(-1), "'depth_00000' must be an (H, W) float depth map in metres"),
    (lambda m: m.astype(bool), "'depth_00000' must be an (H, W) float depth map in metres, "
                               "got bool"),
    (lambda m: (m * 256).astype(np.uint16), "got uint16 with shape (8, 16) (integers: KITTI's "
                                            "PNG units, depth * 256?"),
    (lambda m: np.where(m > 0, np.nan, m), "'depth_00000' holds 64 NaN, infinite or negative"),
    (lambda m: -m, "'depth_00000' holds 64 NaN, infinite or negative depth(s)"),
])
def test_ground_truth_maps_that_are_not_depth_are_refused(tmp_path, edit, message):
    """A 1-D map used to end in a TypeError traceback; NaN or negative depths, and integer
    maps (KITTI's PNG units by mistake), in metrics that differed silently."""
    from geoprep.io.eval_npz import write_eval_npz
    line = "2011_09_26/2011_09_26_drive_0002_sync 0000000069 l"
    (tmp_path / "split.txt").write_text(line + "\n")
    np.save(tmp_path / "p.npy", np.full((1, 8, 16), 0.1, np.float32))
    depth = np.zeros((8, 16), np.float32)
    depth[::2] = 5.0
    gt = tmp_path / "gt.npz"
    write_eval_npz(gt, [line], [depth])
    with np.load(gt) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["depth_00000"] = edit(arrays["depth_00000"])
    np.savez(gt, **arrays)
    result = cli("evaluate", "--predictions", tmp_path / "p.npy", "--ground-truth", gt,
                 "--split-file", tmp_path / "split.txt", "--crop", "none", "-q",
                 "--out", tmp_path / "e.json")
    one_line_error(result, f"{gt}: ", message)


def test_a_flipped_byte_in_a_checkpoint_is_refused_not_loaded(trained, tmp_path):
    """torch's reader checks no CRC: a flipped weight byte used to resume and evaluate
    silently with another weight."""
    shards, run = _copy_run(trained, tmp_path)
    last = run / "checkpoints" / "last.pt"
    data = bytearray(last.read_bytes())
    data[49991] ^= 66  # inside a weight tensor
    last.write_bytes(bytes(data))
    one_line_error(cli("evaluate", run, shards, "--split", "train", "--pictures", "0", "-q"),
                   str(last), "fails its CRC")
    one_line_error(cli("train", shards, *TINY_TRAIN[:6], "--max-steps", "2", "--quiet",
                       "--resume", "--out", run), str(last), "fails its CRC")


def _rewrite(last: Path, edit) -> None:
    state = torch.load(last, weights_only=True)
    edit(state)
    torch.save(state, last)


@pytest.mark.parametrize("edit, message", [
    (lambda s: s.update(config=s["config"][:40]), "checkpoint's config is not JSON"),
    (lambda s: s.update(config="[1, 2]"), "checkpoint's config is a JSON list, not an object"),
    (lambda s: s.update(config=json.dumps({k: v for k, v in json.loads(s["config"]).items()
                                           if k != "width"})),
     "checkpoint's config lacks width (the network's shape and input)"),
    (lambda s: s.update(config=s["config"].replace('"width": 64', '"width": "x"')),
     "config field 'width' must be an integer, got 'x'"),
    (lambda s: s.update(config=s["config"].replace('"height": 64', '"height": -1')),
     "config field 'height' must be positive"),
    (lambda s: s.update(config=s["config"].replace('"max_disp": 0.3', '"max_disp": 1e308')),
     "min_disp < max_disp <= 1"),
    (lambda s: s.update(config=s["config"].replace('"mode": "stereo"', '"mode": "x"')),
     "config field 'mode' must be one of stereo, mono"),
    (lambda s: s["model"].update({k: v.half() for k, v in list(s["model"].items())[:1]}),
     "is torch.float16, the network's is torch.float32"),
    (lambda s: s["model"].update(extra=torch.zeros(2)), "checkpoint does not fit the network"),
    (lambda s: s.update(epoch=-1), "checkpoint's 'epoch' must be an integer >= 0, got -1"),
    (lambda s: s.update(rng="x"), "checkpoint's rng, config or optimizer entry"),
])
def test_a_damaged_checkpoint_is_one_line_for_evaluate_and_resume(trained, tmp_path, edit,
                                                                  message):
    """Each used to be a traceback (JSONDecodeError, TypeError, cv2 or torch errors) or a
    silent cast (float16 weights loaded into float32)."""
    shards, run = _copy_run(trained, tmp_path)
    last = run / "checkpoints" / "last.pt"
    _rewrite(last, edit)
    one_line_error(cli("evaluate", run, shards, "--split", "train", "--pictures", "0", "-q"),
                   str(last), message)
    one_line_error(cli("train", shards, *TINY_TRAIN[:6], "--max-steps", "2", "--quiet",
                       "--resume", "--out", run), str(last))


def test_empty_predictions_and_ground_truth_files_are_one_line(tmp_path):
    """np.load raises EOFError on an empty file, which click turned into "Aborted!"."""
    from geoprep.io.eval_npz import write_eval_npz
    line = "2011_09_26/2011_09_26_drive_0002_sync 0000000069 l"
    (tmp_path / "split.txt").write_text(line + "\n")
    np.save(tmp_path / "p.npy", np.full((1, 8, 16), 0.1, np.float32))
    write_eval_npz(tmp_path / "gt.npz", [line], [np.full((8, 16), 5.0, np.float32)])
    for empty in ("p.npy", "gt.npz"):
        (tmp_path / empty).rename(tmp_path / f"{empty}.good")
        (tmp_path / empty).write_bytes(b"")
        result = cli("evaluate", "--predictions", tmp_path / "p.npy", "--ground-truth",
                     tmp_path / "gt.npz", "--split-file", tmp_path / "split.txt", "--crop",
                     "none", "-q", "--out", tmp_path / "e.json")
        one_line_error(result, str(tmp_path / empty))
        (tmp_path / f"{empty}.good").replace(tmp_path / empty)


def test_a_corrupt_ground_truth_png_is_named_with_no_libpng_noise(tmp_path, capfd):
    from geoprep.io.depth_png import encode_depth_png, read_depth_png
    path = tmp_path / "0000000069.png"
    data = bytearray(encode_depth_png(np.full((8, 16), 5.0)))
    data[45] ^= 1  # inside IDAT's data
    path.write_bytes(bytes(data))
    capfd.readouterr()
    with pytest.raises(GeoprepError, match=re.escape(f"{path}: PNG corrupt: CRC mismatch in "
                                                      "chunk b'IDAT'")):
        read_depth_png(path)
    assert capfd.readouterr().err == ""
