"""build-shards on the real KITTI sample (6 frames): records against the raw files."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest

from geoprep.geometry.scan_depth import scan_depth
from geoprep.io.depth_png import depth_to_uint16
from geoprep.kitti.calib import load_calibration
from geoprep.kitti.discovery import find_drives
from geoprep.kitti.scan_motion import drive_motion
from geoprep.kitti.velodyne import load_velodyne
from geoprep.stages.gravity import run_gravity
from geoprep.workdir import mask_path
from geoprep.stages.shards import ShardOptions, run_build_shards
from geoprep.stages.verify import run_verify

pytestmark = pytest.mark.real


def test_real_sample_records_match_the_raw_files(kitti_sample, tmp_path):
    work = tmp_path / "work"
    run_gravity(kitti_sample, work, progress=False)
    (drive,) = find_drives(kitti_sample)
    import cv2
    for camera in (2, 3):
        for frame in range(6):  # a stand-in mask: the real one needs a model
            path = mask_path(work, drive.name, camera, frame)
            path.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(path), np.full((375, 1242), frame, np.uint8))
    split = tmp_path / "train_files.txt"
    split.write_text("".join(f"2011_09_26/{drive.name} {f:010d} {s}\n"
                             for f in range(1, 5) for s in "lr"))
    run_build_shards(kitti_sample, work, ShardOptions(splits=(str(split),), mode="mono",
                                                      samples_per_shard=3, workers=1),
                     progress=False, command="test")
    assert run_verify(work / "shards").ok
    records = [r for f in sorted((work / "shards" / "train").glob("*.parquet"))
               for r in pq.read_table(f).to_pylist()]
    assert len(records) == 8  # mono triplets: frames 1-4 (0 and 5 lack a neighbour)
    calib = load_calibration(drive.date_dir)
    motion = drive_motion(drive, True)
    for r in records:
        camera = 2 if r["side"] == "l" else 3
        f = r["frame"]
        assert r["image"]["bytes"] == drive.sensor_file(f"image_0{camera}", f).read_bytes()
        assert r["image_prev"]["bytes"] == drive.sensor_file(f"image_0{camera}",
                                                            f - 1).read_bytes()
        assert r["image_stereo"] is None
        assert r["image_size"] == [1242, 375]
        np.testing.assert_array_equal(np.reshape(r["K"], (3, 3)), calib.camera(camera).K)
        depth = depth_to_uint16(scan_depth(load_velodyne(drive.sensor_file("velodyne_points", f)),
                                           calib.camera(camera), motion.motion(f, calib)))
        np.testing.assert_array_equal(r["depth_value"], depth.ravel()[r["depth_index"]])
        assert len(r["depth_index"]) == np.count_nonzero(depth) > 15000
        T = np.reshape(r["T_next_cur"], (4, 4))
        assert 0.25 < -T[2, 3] < 0.45  # 3.5 m/s at 10 Hz: the next camera is 0.35 m ahead
        assert abs(r["baseline_m"] - 0.54) < 0.01
        assert abs(r["gravity_cam"][1] - 0.9998) < 1e-3
