"""build-shards end to end on synthetic drives: every field equals its source, Parquet and
HDF5 agree, splits select exactly their samples, the leakage guard, determinism."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from geoprep.errors import GeoprepError
from geoprep.geometry.intrinsics import resized_intrinsics
from geoprep.geometry.oxts_pose import relative_camera_poses
from geoprep.io.depth_png import read_depth_units
from geoprep.kitti.calib import load_calibration
from geoprep.kitti.splits import Sample
from geoprep.shards.codec import decode_image, decode_mask
from geoprep.shards.formats import DEPTH_COLUMNS, read_hdf5_table
from geoprep.shards.manifest import read_manifest
from geoprep.shards.plan import interleave, pack_shards
from geoprep.shards.schema import ENCODED_FIELDS
from geoprep.stages.depth import DepthOptions, run_depth
from geoprep.workdir import depth_png_path, mask_path
from geoprep.stages.shards import ShardOptions, run_build_shards
from geoprep.stages.oracle import synth_workdir

FRAMES = 5
OPTIONS = ShardOptions(formats=("parquet", "hdf5"), samples_per_shard=4, workers=1,
                       val_fraction=0.4)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """Two synthetic drives, built natively in both formats; plus depth maps elsewhere."""
    root = tmp_path_factory.mktemp("shards")
    raw, work = synth_workdir(root, frames=FRAMES, drives=(1, 2))
    run_build_shards(raw, work, OPTIONS, progress=False, command="test")
    depth_work = root / "depth-work"
    run_depth(raw, depth_work, DepthOptions(cameras=(2, 3), workers=1), progress=False)
    return raw, work, depth_work


def _tables(work: Path, suffix: str):
    files = sorted((work / "shards").glob(f"*/*{suffix}"))
    reader = pq.read_table if suffix == ".parquet" else read_hdf5_table
    return [reader(f) for f in files]


def _records(work: Path) -> list[dict]:
    return [r for t in _tables(work, ".parquet") for r in t.to_pylist()]


def _column_chunks(path: Path) -> dict[str, tuple[str, tuple[str, ...]]]:
    """Parquet leaf path -> (compression, encodings) of the first row group's chunks."""
    group = pq.ParquetFile(path).metadata.row_group(0)
    return {group.column(i).path_in_schema: (group.column(i).compression,
                                             group.column(i).encodings)
            for i in range(group.num_columns)}


def test_parquet_compresses_every_column_but_the_encoded_bytes_and_the_depth(built):
    """Encoded bytes and sparse depth PLAIN and uncompressed (read in place by the
    reader), every other column zstd."""
    _, work, _ = built
    files = sorted((work / "shards").glob("*/*.parquet"))
    assert files
    for path in files:
        chunks = _column_chunks(path)
        stored = {p for p, (codec, _) in chunks.items() if codec == "UNCOMPRESSED"}
        assert stored == {f"{name}.bytes" for name in ENCODED_FIELDS} | set(DEPTH_COLUMNS), path
        assert {codec for p, (codec, _) in chunks.items() if p not in stored} == {"ZSTD"}
        assert "K.list.element" in chunks
        for column in DEPTH_COLUMNS:
            assert set(chunks[column][1]) <= {"PLAIN", "RLE"}, chunks[column]


def test_every_field_equals_its_source(built):
    raw, work, depth_work = built
    records = _records(work)
    # mode both: frames 1..3 have both neighbours; 2 drives x 3 frames x 2 sides
    assert len(records) == 2 * (FRAMES - 2) * 2
    gravity = pq.read_table(work / "gravity.parquet").to_pylist()
    gravity = {(g["drive"], g["frame"]): g["gravity_cam"] for g in gravity}
    for r in records:
        drive_dir = raw / r["date"] / r["drive"]
        camera = 2 if r["side"] == "l" else 3
        other = 5 - camera
        calib = load_calibration(drive_dir.parent)
        f = r["frame"]
        for field, cam, frame in (("image", camera, f), ("image_stereo", other, f),
                                  ("image_prev", camera, f - 1), ("image_next", camera, f + 1)):
            source = drive_dir / f"image_0{cam}" / "data" / f"{frame:010d}.png"
            assert r[field]["bytes"] == source.read_bytes(), field
            assert (raw / r[field]["path"]) == source
        assert r["mask"]["bytes"] == mask_path(work, r["drive"], camera, f).read_bytes()
        np.testing.assert_array_equal(np.reshape(r["K"], (3, 3)), calib.camera(camera).K)
        assert r["image_size"] == r["depth_size"] == list(calib.camera(camera).S_rect)
        assert r["baseline_m"] == calib.baseline_m
        assert r["gravity_cam"] == gravity[(r["drive"], f)]
        units = read_depth_units(depth_png_path(depth_work, r["drive"], camera, f)).ravel()
        assert units.any()
        np.testing.assert_array_equal(r["depth_index"], np.flatnonzero(units))
        np.testing.assert_array_equal(r["depth_value"], units[units > 0])
        truth = np.load(raw / "truth" / r["drive"] / "T_world_imu.npy", allow_pickle=False)
        T_cam_imu = calib.camera(camera).T_cam_imu
        for field, other_frame in (("T_prev_cur", f - 1), ("T_next_cur", f + 1)):
            want = relative_camera_poses(truth[other_frame], truth[f], T_cam_imu)
            np.testing.assert_allclose(np.reshape(r[field], (4, 4)), want, atol=2e-4)
        assert r["scan_path"] == f"{r['date']}/{r['drive']}/velodyne_points/data/{f:010d}.bin"


def test_parquet_and_hdf5_return_identical_records(built):
    _, work, _ = built
    parquet, hdf5 = _tables(work, ".parquet"), _tables(work, ".h5")
    assert len(parquet) == len(hdf5) > 1
    for a, b in zip(parquet, hdf5):
        assert a.equals(b) and a.schema.metadata == b.schema.metadata


def test_manifest_lists_every_shard_and_drives_are_interleaved(built):
    _, work, _ = built
    manifest = read_manifest(work / "shards")
    assert manifest["totals"]["samples"] == 2 * (FRAMES - 2) * 2
    assert manifest["totals"]["shards"] == sum(len(s["shards"])
                                               for s in manifest["splits"].values())
    for split, entry in manifest["splits"].items():
        assert entry["samples"] * 2 == sum(s["samples"] for s in entry["shards"])
        first = pq.read_table(work / "shards" / entry["shards"][0]["file"])
        if len(entry["drives"]) > 1 and first.num_rows > 2:
            assert len(set(first.column("drive").to_pylist())) > 1, split


def _without_scans(built, tmp_path: Path) -> tuple[Path, Path]:
    """(raw tree without its .bin scans, workdir with the depth maps of geoprep depth)."""
    raw, work, depth_work = built
    other = tmp_path / "work"
    shutil.copytree(work, other, ignore=shutil.ignore_patterns("shards"))
    shutil.copytree(depth_work / "depth", other / "depth")
    no_scans = tmp_path / "raw"
    shutil.copytree(raw, no_scans, ignore=shutil.ignore_patterns("*.bin"))
    return no_scans, other


def test_depth_maps_stand_in_for_absent_scans_with_identical_shards(built, tmp_path):
    """Where geoprep depth ran, scans are still projected (faster than reading the maps);
    a raw tree without its scans builds from the maps, byte-identical."""
    work = built[1]
    no_scans, other = _without_scans(built, tmp_path)
    summary = run_build_shards(no_scans, other, OPTIONS, progress=False, command="test")
    assert "where the scan is absent" in read_manifest(other / "shards")["provenance"]["depth"]
    assert summary.samples == len(_records(work)) and not summary.skipped
    shards = sorted(p for p in (work / "shards").glob("*/*") if p.suffix in (".parquet", ".h5"))
    assert len(shards) > 2  # (the .done records differ: they name the raw root)
    for a in shards:
        b = other / "shards" / a.relative_to(work / "shards")
        assert a.read_bytes() == b.read_bytes(), a.name
    bare = tmp_path / "bare"  # neither scans nor maps: a named sample cannot be built
    shutil.copytree(work, bare, ignore=shutil.ignore_patterns("shards"))
    record = _records(work)[0]
    split = tmp_path / "train_files.txt"
    split.write_text(f"{record['date']}/{record['drive']} {record['frame']:010d} l\n")
    from dataclasses import replace
    with pytest.raises(GeoprepError, match="no Velodyne scan for frame"):
        run_build_shards(no_scans, bare, replace(OPTIONS, splits=(str(split),)),
                         progress=False, command="test")


def test_a_bad_depth_map_standing_in_for_a_scan_is_named_and_skipped(built, tmp_path):
    work = built[1]
    no_scans, other = _without_scans(built, tmp_path)
    drive = _records(work)[0]["drive"]
    garbage = depth_png_path(other, drive, 2, 2)
    garbage.write_bytes(b"not a png")
    small = depth_png_path(other, drive, 3, 2)
    cv2.imwrite(str(small), np.ones((4, 6), np.uint16))
    from dataclasses import replace
    with pytest.raises(GeoprepError, match="not a PNG file") as failed:
        run_build_shards(no_scans, other, replace(OPTIONS, on_error="fail"), progress=False,
                         command="test")
    assert failed.value.path == garbage
    summary = run_build_shards(no_scans, other, replace(OPTIONS, on_error="skip"),
                               progress=False, command="test")
    reasons = {(Path(s["path"]), s["sample"].split()[-1]): s["reason"] for s in summary.skipped}
    assert "not a PNG file" in reasons[(garbage, "l")]
    assert "is 6x4, the camera's image" in reasons[(small, "r")]
    assert summary.samples == len(_records(work)) - 2


def test_pool_build_is_byte_identical(built, tmp_path):
    raw, work, _ = built
    other = tmp_path / "work"
    shutil.copytree(work, other, ignore=shutil.ignore_patterns("shards"))
    from dataclasses import replace
    run_build_shards(raw, other, replace(OPTIONS, workers=2), progress=False, command="test")
    digests = [{p.relative_to(w).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in (w / "shards").rglob("*") if p.is_file() and ".done" not in p.parts
                and p.name != "manifest.json"} for w in (work, other)]
    assert digests[0] == digests[1] and len(digests[0]) > 2
    ma = read_manifest(work / "shards")
    mb = read_manifest(other / "shards")
    ma["provenance"]["workdir"] = mb["provenance"]["workdir"]
    assert ma == mb


def test_resized_records_match_a_resize_of_the_sources(built, tmp_path):
    raw, work, _ = built
    other = tmp_path / "work"
    shutil.copytree(work, other, ignore=shutil.ignore_patterns("shards"))
    size = (96, 40)
    for codec in ("raw", "png"):
        from dataclasses import replace
        run_build_shards(raw, other, replace(OPTIONS, resize=size, codec=codec,
                                             formats=("parquet",), mode="stereo"),
                         progress=False, command="test")
        r = _records(other)[0]
        chunks = _column_chunks(next((other / "shards").glob("*/*.parquet")))
        assert chunks["image.bytes"][0] == "UNCOMPRESSED"  # raw too: zstd reads ~5x slower
        camera = 2 if r["side"] == "l" else 3
        src = raw / r["image"]["path"]
        want = cv2.resize(cv2.imread(str(src)), size, interpolation=cv2.INTER_AREA)[..., ::-1]
        np.testing.assert_array_equal(decode_image(r["image"]["bytes"], codec, size), want)
        assert r["image_prev"] is None and r["image_stereo"] is not None
        mask = cv2.imread(str(mask_path(work, r["drive"], camera, r["frame"])),
                          cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(
            decode_mask(r["mask"]["bytes"], size),
            cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST_EXACT))
        calib = load_calibration(src.parents[3]).camera(camera)
        np.testing.assert_allclose(np.reshape(r["K"], (3, 3)),
                                   resized_intrinsics(calib.K, calib.S_rect, size))
        assert r["image_size"] == list(size) and r["depth_size"] == list(calib.S_rect)
        assert max(r["depth_index"]) < calib.S_rect[0] * calib.S_rect[1]
        assert r["T_prev_cur"] is None


def test_resized_intrinsics_follow_the_pixel_centre_convention():
    """A horizontal ramp I(u, v) = u resized with INTER_AREA holds, at each new pixel,
    the native coordinate of its centre: K' must map that pixel to the same ray."""
    native, stored = (300, 90), (100, 30)  # an integer factor: INTER_AREA averages exactly
    ramp = np.tile(np.arange(native[0], dtype=np.float32), (native[1], 1))
    small = cv2.resize(ramp, stored, interpolation=cv2.INTER_AREA)
    K = np.array([[250.0, 0.0, 151.3], [0.0, 240.0, 44.1], [0.0, 0.0, 1.0]])
    K2 = resized_intrinsics(K, native, stored)
    u2 = np.arange(stored[0])[1:-1]
    np.testing.assert_allclose((u2 - K2[0, 2]) / K2[0, 0],
                               (small[0, 1:-1] - K[0, 2]) / K[0, 0], atol=1e-6)
    naive = K[0, 2] * stored[0] / native[0]
    assert abs(naive - K2[0, 2]) > 0.25  # the corner convention would fail this test


def test_split_files_select_exactly_their_samples(built, tmp_path):
    raw, work, _ = built
    other = tmp_path / "work"
    shutil.copytree(work, other, ignore=shutil.ignore_patterns("shards"))
    drive1, drive2 = sorted(p.name for p in (raw / "2011_01_01").iterdir() if p.is_dir())
    splits = tmp_path / "splits"
    splits.mkdir()
    train = [f"2011_01_01/{drive1} {f:010d} {s}" for f, s in ((1, "l"), (3, "r"), (2, "l"))]
    test = [f"2011_01_01/{drive2} {2:010d} l"]
    (splits / "train_files.txt").write_text("\n".join(train) + "\n")
    (splits / "test_files.txt").write_text("\n".join(test) + "\n")
    from dataclasses import replace
    run_build_shards(raw, other, replace(OPTIONS, splits=(str(splits),)), progress=False,
                     command="test")
    records = _records(other)
    got = {r["split"]: set() for r in records}
    for r in records:
        got[r["split"]].add(f"{r['date']}/{r['drive']} {r['frame']:010d} {r['side']}")
    assert got == {"train": set(train), "test": set(test)}
    manifest = read_manifest(other / "shards")
    assert [s["split"] for s in manifest["provenance"]["split_files"]] == ["test", "train"]

    (splits / "train_files.txt").write_text("\n".join(train + [test[0].replace(" l", " r")]))
    with pytest.raises(GeoprepError, match="test-split leakage.*--allow-test-leakage"):
        run_build_shards(raw, other, replace(OPTIONS, splits=(str(splits),)), progress=False)
    run_build_shards(raw, other, replace(OPTIONS, splits=(str(splits),),
                                         allow_test_leakage=True), progress=False)
    leakage = read_manifest(other / "shards")["leakage"]
    assert leakage == {"allowed": True, "leaked": {"train": 1}}


def test_interleave_spreads_drives_and_packing_respects_limits():
    samples = [Sample("d", "A", f, "l") for f in range(8)] + [Sample("d", "B", f, "l")
                                                              for f in range(2)]
    order = [s.drive for s in interleave(samples)]
    assert order.count("B") == 2 and order.index("B") in (1, 2) and order[-1] == "A"
    assert "B" in order[:5] and "B" in order[5:]
    assert [len(r) for r in pack_shards(np.ones(10, np.int64), 4, None)] == [4, 4, 2]
    ranges = pack_shards(np.array([5, 5, 5, 20, 1, 1]), None, 10)
    assert [list(r) for r in ranges] == [[0, 1], [2], [3], [4, 5]]


def test_missing_stage_outputs_name_the_command(built, tmp_path):
    raw, work, _ = built
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(GeoprepError, match=f"run `geoprep gravity {raw} -w {empty}`"):
        run_build_shards(raw, empty, OPTIONS, progress=False)
    shutil.copy(work / "gravity.parquet", empty / "gravity.parquet")
    with pytest.raises(GeoprepError, match="no masks for .*drive_0001_sync image_02: run "
                                           "`geoprep segment --camera 2 --model pspnet.onnx -w"):
        run_build_shards(raw, empty, OPTIONS, progress=False)


def test_a_group_of_shards_reads_each_scan_once_with_the_same_depths(built, tmp_path,
                                                                     monkeypatch):
    """The two sides of a frame land in different shards; a group reads the scan once."""
    from geoprep.shards import records
    from geoprep.shards.shard_job import group_shards
    from geoprep.stages.shards import plan_build
    raw, work, _ = built
    plan = plan_build(raw, work, OPTIONS, folder=tmp_path / "shards")
    jobs = [s for job in plan.shards for s in job.samples]
    alone = [records.window_depths([j])[0] for j in jobs]
    reads = []
    load = records.load_velodyne
    monkeypatch.setattr(records, "load_velodyne", lambda path: reads.append(path) or load(path))
    grouped = records.ScanDepths(jobs)
    together = [d for i in range(len(jobs)) for d in grouped.window(i, i + 1)]
    assert len(reads) == len(set(reads)) == len({j.scan.path for j in jobs}) < len(jobs)
    for (ia, va), (ib, vb) in zip(alone, together):
        assert np.array_equal(ia, ib) and np.array_equal(va, vb)
    groups = group_shards(plan.shards, processes=1)
    assert [j for g in groups for j in g.jobs] == plan.shards and len(groups) >= 2


@pytest.mark.parametrize("budget", [0, 1 << 30])
def test_a_group_reads_each_image_once_while_it_holds_it_with_the_same_records(
        built, tmp_path, monkeypatch, budget):
    """A frame is the target, stereo, previous or next image of up to four samples in
    different shards; within the store's budget it is read once, with none held at the
    end; with no budget, at every use; the records are the same."""
    from geoprep.shards import records
    from geoprep.stages.shards import plan_build
    raw, work, _ = built
    plan = plan_build(raw, work, OPTIONS, folder=tmp_path / "shards")
    jobs = [s for job in plan.shards for s in job.samples]
    encoding = plan.shards[0].encoding
    depths = records.window_depths(jobs)
    alone = [records.build_record(j, encoding, d) for j, d in zip(jobs, depths)]
    reads = []
    stored = records.stored_image
    monkeypatch.setattr(records, "stored_image",
                        lambda path, *args: reads.append(path) or stored(path, *args))
    images = records.StoredImages(jobs, encoding, budget=budget)
    together = [records.build_record(j, encoding, d, images) for j, d in zip(jobs, depths)]
    uses = [s.path for j in jobs for s in j.images if s is not None]
    assert len(set(uses)) < len(uses)
    assert sorted(reads) == (sorted(set(uses)) if budget else sorted(uses))
    assert not images._held and images._bytes == 0
    for a, b in zip(alone, together):
        assert a.keys() == b.keys()
        for key in a:
            assert np.array_equal(a[key], b[key]) if isinstance(a[key], np.ndarray) \
                else a[key] == b[key], key


def test_groups_of_shards_end_where_the_fewest_scans_straddle():
    """Drive-interleaved order: frame-major, then side, then drive, as the plan's; a group
    ends at a frame boundary when there is one within its window, else where fewest
    scans are shared; every shard in order, at most the group size, >= 2 per process."""
    from types import SimpleNamespace as NS
    from geoprep.shards import shard_job
    drives, frames, per_shard = 5, 30, 3
    samples = [NS(scan=NS(path=f"d{d}/{f}.bin"))
               for f in range(frames) for _ in "lr" for d in range(drives)]
    jobs = [NS(samples=samples[i:i + per_shard], name=f"s{i}")
            for i in range(0, len(samples), per_shard)]

    def straddling(cut: int) -> int:
        before = {s.scan.path for j in jobs[:cut] for s in j.samples}
        return len(before & {s.scan.path for j in jobs[cut:] for s in j.samples})

    for processes in (1, 2, 4):
        groups = shard_job.group_shards(jobs, processes)
        assert [j for g in groups for j in g.jobs] == jobs
        size = min(-(-shard_job.GROUP_SAMPLES // per_shard), len(jobs) // (2 * processes))
        assert max(len(g.jobs) for g in groups) <= size
        assert len(groups) >= 2 * processes
        cuts = np.cumsum([len(g.jobs) for g in groups])[:-1]
        start = 0
        for cut in cuts:
            window = range(start + max(1, size // 2), start + size + 1)
            assert cut in window and straddling(cut) == min(straddling(c) for c in window)
            start = cut
        # a frame is 2 * drives = 10 samples, 10 / 3 shards: every third frame boundary
        # is a shard boundary, where no scan straddles
        assert sum(straddling(c) for c in cuts) == 0
        if size % 10:  # groups of a fixed size cut frames
            assert sum(straddling(c) for c in range(size, len(jobs), size)) > 0
