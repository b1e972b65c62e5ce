"""The synthetic KITTI drive: KITTI formats (read back with pykitti and plain parsing),
determinism, and truth that agrees with independent computations from the written files."""

from __future__ import annotations

import calendar
import dataclasses
import json
import math
import re
from pathlib import Path

import numpy as np
import pykitti
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from geoprep.errors import GeoprepError
from geoprep.schemas import load_schema
from geoprep.stages.synth import format_summary, run_synth
from geoprep.synth import (OXTS_FIELDS, MotionProfile, SynthConfig, kinematics, oxts_packets,
                           plan_drive, pose_world_imu, render_frame)
from geoprep.synth.camera import pixel_rays, pixel_rects, rect_pixels
from geoprep.synth.lidar import AZIMUTH_STEPS, beam_directions, candidate_rays, scan
from geoprep.synth.raycast import nearest_hits

DATE, DRIVE = "2011_01_01", "0001"
NAME = f"{DATE}_drive_{DRIVE}_sync"
FRAMES, SIZE = 4, (320, 96)
G = 9.81
GROUND = (0, 1, 9)  # road, sidewalk, terrain: the plane z = 0


@pytest.fixture(scope="module")
def out(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    run_synth(root, frames=FRAMES, size=SIZE, progress=False)
    return root


@pytest.fixture(scope="module")
def kitti(out) -> pykitti.raw:
    return pykitti.raw(str(out), DATE, DRIVE)


def _truth(out: Path) -> Path:
    return out / "truth" / NAME


def _drive(out: Path) -> Path:
    return out / DATE / NAME


def _T_cam_imu(kitti: pykitti.raw, camera: int) -> np.ndarray:
    """IMU -> rectified camera from pykitti's parsed calibration, with the full centre
    offset K^-1 P[:, 3] (pykitti itself keeps only the x part)."""
    P = getattr(kitti.calib, f"P_rect_{camera}0")
    T = np.eye(4)
    T[:3, 3] = np.linalg.solve(P[:, :3], P[:, 3])
    return T @ kitti.calib.R_rect_00 @ kitti.calib.T_cam0_velo_unrect @ kitti.calib.T_velo_imu


def _T_world_cam(out: Path, kitti: pykitti.raw, camera: int) -> np.ndarray:
    """(F, 4, 4) render pose of a camera from the truth pose and the parsed calibration."""
    T_world_imu = np.load(_truth(out) / "T_world_imu_render.npy")
    return T_world_imu @ np.linalg.inv(_T_cam_imu(kitti, camera))


def _stamps(out: Path) -> dict[str, np.ndarray]:
    return {k: np.array(v) for k, v in
            json.loads((_truth(out) / "timestamps_ns.json").read_text()).items()}


def _T_world_velo_at(out: Path, kitti: pykitti.raw, t_ns: np.ndarray) -> np.ndarray:
    """(N, 4, 4) Velodyne poses at int64 times ``t_ns``, from the motion in scene.json and
    the parsed calibration (one pose evaluation per distinct time)."""
    scene = json.loads((_truth(out) / "scene.json").read_text())
    times, inverse = np.unique(t_ns, return_inverse=True)
    t_s = (times - scene["time_origin_ns"]) / 1e9
    poses = pose_world_imu(MotionProfile(**scene["motion"]), t_s)
    return (poses @ np.linalg.inv(kitti.calib.T_velo_imu))[inverse]


def _apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 3) points through (4, 4) or per-point (N, 4, 4) transforms."""
    points = np.asarray(points, dtype=np.float64)
    if T.ndim == 2:
        return points @ T[:3, :3].T + T[:3, 3]
    return np.einsum("nij,nj->ni", T[:, :3, :3], points) + T[:, :3, 3]


def _frame_truth(out: Path, folder: str, frame: int) -> np.ndarray:
    return np.load(_truth(out) / folder / f"{frame:010d}.npy")


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def test_pykitti_loads_drive(out, kitti):
    assert len(kitti) == FRAMES and len(kitti.oxts) == FRAMES
    left, right = kitti.get_rgb(FRAMES - 1)
    assert left.size == right.size == SIZE and left.mode == "RGB"
    with Image.open(kitti.cam2_files[0]) as image:
        assert image.mode == "RGB" and image.info.get("interlace", 0) == 0
    velo = kitti.get_velo(0)
    assert velo.dtype == np.float32 and velo.shape[1] == 4 and len(velo) > 50_000
    assert kitti.calib.b_rgb == pytest.approx(0.54, abs=0.02)
    assert [p.name for p in (_drive(out) / "velodyne_points" / "data").iterdir()] \
        and sorted(p.name for p in (_drive(out) / "image_03" / "data").iterdir()) == \
        [f"{i:010d}.png" for i in range(FRAMES)]


def test_pykitti_oxts_poses_reproduce_truth(out, kitti):
    truth = np.load(_truth(out) / "T_world_imu.npy")
    assert truth.shape == (FRAMES, 4, 4) and truth.dtype == np.float64
    ours = np.stack([o.T_w_imu for o in kitti.oxts])
    np.testing.assert_allclose(ours[:, :3, 3], truth[:, :3, 3] - truth[0, :3, 3], atol=1e-6)
    np.testing.assert_allclose(ours[:, :3, :3], truth[:, :3, :3], atol=1e-12)
    assert np.linalg.norm(ours[-1, :3, 3]) > 2.0  # it moves


def test_same_arguments_give_identical_bytes(out, tmp_path):
    reference = _files(out)
    run_synth(tmp_path, frames=FRAMES + 2, size=SIZE, progress=False)
    run_synth(tmp_path, frames=FRAMES, size=SIZE, progress=False)  # over a longer run
    again = _files(tmp_path)
    assert again.keys() == reference.keys()
    assert [k for k in reference if reference[k] != again[k]] == []


def test_road_depth_matches_plane_intersection(out, kitti):
    T_world_cam = _T_world_cam(out, kitti, 2)
    K = kitti.calib.K_cam2
    checked = 0
    for frame in range(FRAMES):
        depth = np.load(_truth(out) / "depth_02" / f"{frame:010d}.npy")
        labels = np.asarray(Image.open(_truth(out) / "labels_02" / f"{frame:010d}.png"))
        assert depth.dtype == np.float32 and depth.shape == SIZE[::-1] == labels.shape
        v, u = np.nonzero(labels == 0)
        rays = np.linalg.solve(K, np.stack([u, v, np.ones_like(u)]).astype(float))
        R, o = T_world_cam[frame, :3, :3], T_world_cam[frame, :3, 3]
        expected = -o[2] / (R @ rays)[2]  # camera z, as rays have z = 1
        np.testing.assert_allclose(depth[v, u], expected, rtol=2e-6)
        assert np.all(depth[labels == 10] == 0) and np.all(depth[labels != 10] > 0)
        checked += len(u)
    assert checked > 0.2 * FRAMES * SIZE[0] * SIZE[1]


def test_stereo_pair_agrees(out, kitti):
    K = kitti.calib.K_cam2
    offset = (np.linalg.solve(K, kitti.calib.P_rect_30[:, 3])
              - np.linalg.solve(K, kitti.calib.P_rect_20[:, 3]))  # camera 3 minus camera 2
    baseline = -offset[0]
    frame = f"{FRAMES // 2:010d}"
    left = np.load(_truth(out) / "depth_02" / f"{frame}.npy").astype(float)
    right = np.load(_truth(out) / "depth_03" / f"{frame}.npy").astype(float)
    labels_l = np.asarray(Image.open(_truth(out) / "labels_02" / f"{frame}.png"))
    labels_r = np.asarray(Image.open(_truth(out) / "labels_03" / f"{frame}.png"))
    v, u = np.nonzero(labels_l == 0)
    points = left[v, u] * np.linalg.solve(K, np.stack([u, v, np.ones_like(u)]).astype(float))
    uvw = K @ (points + offset[:, None])
    u3, v3 = uvw[0] / uvw[2], uvw[1] / uvw[2]
    # mostly a horizontal shift fx b / Z (P_rect [1, 3], [2, 3] add a fraction of a pixel)
    np.testing.assert_allclose(u3, u - K[0, 0] * baseline / left[v, u], atol=0.5)
    np.testing.assert_allclose(v3, v, atol=0.5)
    inside = (u3 >= 0) & (u3 <= SIZE[0] - 1) & (v3 >= 0) & (v3 <= SIZE[1] - 1)
    # bilinear depth of image 3 where all four neighbours are road too
    u0, v0 = np.floor(u3[inside]).astype(int), np.floor(v3[inside]).astype(int)
    u0, v0 = np.minimum(u0, SIZE[0] - 2), np.minimum(v0, SIZE[1] - 2)
    au, av = u3[inside] - u0, v3[inside] - v0
    quad = [(v0, u0), (v0, u0 + 1), (v0 + 1, u0), (v0 + 1, u0 + 1)]
    road = np.all([labels_r[q] == 0 for q in quad], axis=0)
    weights = [(1 - av) * (1 - au), (1 - av) * au, av * (1 - au), av * au]
    interpolated = sum(w * right[q] for w, q in zip(weights, quad))
    rel = np.abs(interpolated[road] / uvw[2][inside][road] - 1)
    assert road.sum() > 1000 and np.median(rel) < 1e-3 and np.percentile(rel, 99) < 1e-2


def test_rolling_points_at_their_capture_pose_lie_on_the_scene(out, kitti):
    """Each raw point, moved by the Velodyne pose at its own capture time, is on the scene;
    the single pose at t_trig does not place the whole rolling scan there."""
    T_trig = _T_world_velo_at(out, kitti, _stamps(out)["velodyne_points"])
    for frame in range(FRAMES):
        velo = kitti.get_velo(frame)
        labels = _frame_truth(out, "velodyne_labels", frame)
        times = _frame_truth(out, "velodyne_time_ns", frame)
        assert labels.dtype == np.uint8 and labels.shape == (len(velo),)
        assert times.dtype == np.int64 and times.shape == (len(velo),)
        world = _apply(_T_world_velo_at(out, kitti, times), velo[:, :3])
        ground = np.isin(labels, GROUND)
        assert ground.sum() > 20_000
        np.testing.assert_allclose(world[ground, 2], 0.0, atol=1e-4)
        assert np.all(world[~ground, 2] > -1e-4)
        assert np.abs(_apply(T_trig[frame], velo[ground, :3])[:, 2]).max() > 0.01
        rng = np.linalg.norm(velo[:, :3], axis=1)
        elevation = np.degrees(np.arcsin(velo[:, 2] / rng))
        assert rng.max() <= 120.0 + 1e-3 and not np.any(labels == 10)
        assert elevation.min() > -24.95 and elevation.max() < 2.05
        assert velo[:, 3].min() >= 0.0 and velo[:, 3].max() <= 1.0
        assert np.ptp(velo[:, 3]) > 0.3  # class-dependent


def test_capture_times_follow_the_spin_convention(out, kitti):
    """t = t_trig - (phi / 2 pi) T_spin from each point's own azimuth; the spin runs from
    timestamps_start (facing backwards, phi = +pi) to timestamps_end (phi = -pi)."""
    stamps = _stamps(out)
    for frame in range(FRAMES):
        velo = kitti.get_velo(frame).astype(np.float64)
        times = _frame_truth(out, "velodyne_time_ns", frame)
        trig, start, end = (stamps[k][frame] for k in
                            ("velodyne_points", "velodyne_points_start", "velodyne_points_end"))
        phi = np.arctan2(velo[:, 1], velo[:, 0])
        expected = trig - phi / (2 * math.pi) * (end - start)
        assert np.abs(times - expected).max() < 1_000
        last_step = (end - start) / AZIMUTH_STEPS
        assert times.min() == start and end - last_step - 1 <= times.max() < end
        assert np.all(phi[times == start] > math.pi - 1e-6)
        forward = (np.abs(phi) < 1e-6) & (velo[:, 0] > 0)
        assert forward.any() and np.all(times[forward] == trig)
        left = times < trig  # before the trigger: the left half of the turn
        assert np.all(velo[left, 1] >= 0) and np.all(velo[times > trig, 1] <= 0)


def test_deskewed_points_lie_on_the_scene_at_the_trigger_pose(out, kitti):
    T_trig = _T_world_velo_at(out, kitti, _stamps(out)["velodyne_points"])
    for frame in range(FRAMES):
        velo = kitti.get_velo(frame)
        deskewed = _frame_truth(out, "velodyne_deskewed", frame)
        labels = _frame_truth(out, "velodyne_labels", frame)
        assert deskewed.dtype == np.float64 and deskewed.shape == (len(velo), 3)
        world = _apply(T_trig[frame], deskewed)
        ground = np.isin(labels, GROUND)
        np.testing.assert_allclose(world[ground, 2], 0.0, atol=1e-6)
        assert np.all(world[~ground, 2] > -1e-6)


def _render_lidar(lidar: str, frame: int):
    drive = plan_drive(SynthConfig(frames=frame + 1, size=(64, 32), lidar=lidar))
    return drive, render_frame(drive, frame)


def test_rolling_scan_differs_from_instant_by_the_motion_over_the_spin():
    frame = 2
    drive, rolling = _render_lidar("rolling", frame)
    _, instant = _render_lidar("instant", frame)
    trig = drive.times_ns["velodyne_points"][frame]
    # instant: all at t_trig, already in the trigger frame
    np.testing.assert_allclose(instant.deskewed, instant.scan.points[:, :3], atol=1e-5)
    assert np.all(instant.time_ns == trig)
    # facing forward both capture at t_trig: the same points
    fr, fi = (s.rays % AZIMUTH_STEPS == 0 for s in (rolling.scan, instant.scan))
    np.testing.assert_array_equal(rolling.scan.rays[fr], instant.scan.rays[fi])
    np.testing.assert_allclose(rolling.scan.points[fr], instant.scan.points[fi], atol=1e-5)
    # at the rear seam the sensor was (start) / will be (end) v T_spin / 2 away along
    # the motion; near points, so that the turn of the car over the spin stays below 2 cm
    t_s = (trig - drive.times_ns["oxts"][0]) / 1e9
    velocity = kinematics(drive.profile, np.array([t_s])).velocity[0]
    spin = (drive.times_ns["velodyne_points_end"] - drive.times_ns["velodyne_points_start"])[frame]
    R_velo_world = drive.T_world_velo()[frame, :3, :3].T
    half_motion = R_velo_world @ velocity * (spin / 2e9)
    assert np.linalg.norm(half_motion) > 0.3
    xyz = rolling.scan.points[:, :3].astype(np.float64)
    phi = np.arctan2(xyz[:, 1], xyz[:, 0])
    near = np.linalg.norm(xyz, axis=1) < 5.0
    for side, sign in ((phi > math.pi - 0.05, -1.0), (phi < -math.pi + 0.05, 1.0)):
        assert np.count_nonzero(side & near) > 50
        shift = rolling.deskewed[side & near] - xyz[side & near]
        np.testing.assert_allclose(shift, np.broadcast_to(sign * half_motion, shift.shape),
                                   atol=0.02)


def test_velodyne_timestamps_bracket_the_trigger(out):
    stamps = _stamps(out)
    trig, start, end = (stamps[k] for k in
                        ("velodyne_points", "velodyne_points_start", "velodyne_points_end"))
    assert np.all((start < trig) & (trig < end)) and np.array_equal(trig - start, end - trig)
    np.testing.assert_allclose(end - start, 103_260_000, atol=500_000)
    np.testing.assert_allclose(stamps["image_02"] - trig, 10_500_000, atol=300_000)
    assert np.all(np.abs(stamps["image_03"] - stamps["image_02"]) < 1_000_000)


def _bilinear_inverse_depth(depth: np.ndarray, ok: np.ndarray, u: np.ndarray, v: np.ndarray
                            ) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear 1 / depth at (u, v) (exact on a plane, where 1 / depth is affine in the
    pixel) and whether all four neighbours are ``ok``."""
    height, width = depth.shape
    inside = (u >= 0) & (v >= 0) & (u < width - 1) & (v < height - 1)
    u, v = np.where(inside, u, 0.0), np.where(inside, v, 0.0)
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    au, av = u - u0, v - v0
    quad = [(v0, u0), (v0, u0 + 1), (v0 + 1, u0), (v0 + 1, u0 + 1)]
    weights = [(1 - av) * (1 - au), (1 - av) * au, av * (1 - au), av * au]
    valid = inside & np.all([ok[q] for q in quad], axis=0)
    with np.errstate(divide="ignore"):
        inverse = sum(w * np.where(ok[q], 1.0 / depth[q], 0.0) for w, q in zip(weights, quad))
    return inverse, valid


def test_images_are_rendered_at_the_trigger_time(out, kitti):
    """The render pose is the pose at t_trig; deskewed ground points projected with the
    written calibration meet the dense truth depth, raw rolling points off-centre do not."""
    stamps = _stamps(out)
    scene = json.loads((_truth(out) / "scene.json").read_text())
    assert (scene["render_timestamps"], scene["lidar"]) == ("velodyne_points", "rolling")
    T_render = np.load(_truth(out) / "T_world_imu_render.npy")
    T_trig = _T_world_velo_at(out, kitti, stamps["velodyne_points"]) @ kitti.calib.T_velo_imu
    np.testing.assert_allclose(T_render, T_trig, atol=1e-12)
    c = kitti.calib
    P_velo = c.P_rect_20 @ c.R_rect_00 @ c.T_cam0_velo_unrect  # image 2, w = camera-2 z
    for frame in range(FRAMES):
        depth = _frame_truth(out, "depth_02", frame).astype(np.float64)
        ok = np.isin(np.asarray(Image.open(_truth(out) / "labels_02" / f"{frame:010d}.png")),
                     GROUND) & (depth > 0)
        ground = np.isin(_frame_truth(out, "velodyne_labels", frame), GROUND)
        raw = kitti.get_velo(frame)[ground, :3].astype(np.float64)
        errors = {}
        for name, points in (("deskewed", _frame_truth(out, "velodyne_deskewed", frame)[ground]),
                             ("raw", raw)):
            uvw = _apply(P_velo, points)
            u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
            inverse, valid = _bilinear_inverse_depth(depth, ok, u, v)
            valid &= uvw[:, 2] > 1.0
            errors[name] = (np.abs(uvw[valid, 2] * inverse[valid] - 1),
                            np.abs(np.arctan2(raw[valid, 1], raw[valid, 0])))
        rel, _ = errors["deskewed"]
        assert len(rel) > 3000 and rel.max() < 1e-5  # float32 depth rounding
        # Raw points slide along the road with the car's motion; what shows is the roll and
        # pitch over their capture offset, which grows with |phi|.
        rel, phi = errors["raw"]
        assert np.mean(rel[phi > math.radians(20)] > 1e-3) > 0.5
        assert np.mean(rel[phi < math.radians(5)] > 1e-3) < 0.05
def test_labels_cover_street_classes(out):
    seen_cam, seen_lidar = set(), set()
    for frame in range(FRAMES):
        for camera in (2, 3):
            seen_cam |= set(np.unique(np.asarray(Image.open(
                _truth(out) / f"labels_0{camera}" / f"{frame:010d}.png"))).tolist())
        seen_lidar |= set(np.unique(np.load(
            _truth(out) / "velodyne_labels" / f"{frame:010d}.npy")).tolist())
    street = {0, 1, 2, 5, 8, 9, 13}  # road sidewalk building pole vegetation terrain car
    assert street | {10} <= seen_cam
    assert street <= seen_lidar
    assert seen_cam <= set(range(19))


def test_images_are_textured_and_views_differ(out):
    left = np.asarray(Image.open(_drive(out) / "image_02" / "data" / "0000000001.png"))
    right = np.asarray(Image.open(_drive(out) / "image_03" / "data" / "0000000001.png"))
    gradient = np.abs(np.diff(left.astype(int), axis=1)).mean()
    assert gradient > 3 and not np.array_equal(left, right)


def test_gravity_truth(out, kitti):
    gravity = np.load(_truth(out) / "gravity_cam.npy")
    assert gravity.shape == (FRAMES, 3) and gravity.dtype == np.float64
    np.testing.assert_allclose(np.linalg.norm(gravity, axis=1), 1.0, atol=1e-12)
    assert np.all(np.degrees(np.arccos(gravity[:, 1])) < 6.0)
    expected = np.linalg.inv(_T_world_cam(out, kitti, 2))[:, :3, :3] @ [0.0, 0.0, -1.0]
    expected /= np.linalg.norm(expected, axis=1, keepdims=True)
    np.testing.assert_allclose(gravity, expected, atol=1e-12)
    # from the OXTS attitude (~14.5 ms after the trigger time the images are rendered at)
    R_cam_imu = _T_cam_imu(kitti, 2)[:3, :3]
    from_oxts = np.stack([R_cam_imu @ o.T_w_imu[:3, :3].T @ [0.0, 0.0, -1.0]
                          for o in kitti.oxts])
    assert np.all(np.einsum("ij,ij->i", from_oxts / np.linalg.norm(from_oxts, axis=1,
                                                                     keepdims=True),
                            gravity) > math.cos(math.radians(0.1)))


def _read_packets(out: Path) -> np.ndarray:
    return np.stack([np.loadtxt(p) for p in sorted((_drive(out) / "oxts" / "data").glob("*.txt"))])


def _tilt(packets: np.ndarray) -> Rotation:
    """R_level_imu = Ry(pitch) Rx(roll)."""
    return Rotation.from_euler("YX", packets[:, [4, 3]])


def test_oxts_packets_written_exactly_and_consistent(out):
    packets = _read_packets(out)
    drive = plan_drive(SynthConfig(frames=FRAMES, size=SIZE))
    np.testing.assert_array_equal(packets, drive.oxts)
    col = {name: packets[:, i] for i, name in enumerate(OXTS_FIELDS)}
    line = (_drive(out) / "oxts" / "data" / "0000000000.txt").read_text()
    assert line.endswith(" 4 10 4 4 0\n") and line.count("\n") == 1
    f_body = packets[:, 11:14]
    f_level = packets[:, 14:17]
    np.testing.assert_allclose(_tilt(packets).apply(f_body), f_level, atol=1e-12)
    np.testing.assert_allclose(_tilt(packets).apply(packets[:, 17:20]), packets[:, 20:23],
                               atol=1e-12)
    np.testing.assert_allclose(col["au"], G, atol=1e-12)
    np.testing.assert_allclose(np.hypot(col["vn"], col["ve"]), col["vf"], rtol=1e-12)
    np.testing.assert_allclose(col["vl"], 0.0, atol=1e-12)
    np.testing.assert_array_equal(col["vu"], 0.0)


def test_oxts_at_rest_reads_gravity():
    t = np.linspace(0.0, 3.0, 31)
    level = oxts_packets(MotionProfile(accel_scale=0.0, tilt_scale=0.0), t)
    np.testing.assert_allclose(level[:, 11:14], np.tile([0.0, 0.0, G], (31, 1)), atol=1e-12)
    tilted = oxts_packets(MotionProfile(accel_scale=0.0), t)
    np.testing.assert_allclose(np.linalg.norm(tilted[:, 11:14], axis=1), G, rtol=1e-12)
    assert np.abs(tilted[:, 12]).max() > 0.1  # ay picks up gravity through roll
    np.testing.assert_allclose(tilted[:, 14:17], np.tile([0.0, 0.0, G], (31, 1)), atol=1e-12)


@pytest.mark.parametrize("scale", [1.0, 0.3])
def test_oxts_fields_are_derivatives_of_the_pose(scale):
    """Velocity, acceleration and angular rate agree with finite differences of poses."""
    profile = MotionProfile(heading=0.7, curve_phase=1.1, accel_scale=scale)
    t, h = np.linspace(0.0, 4.0, 9), 1e-4
    packets = oxts_packets(profile, t)
    before, now, after = (pose_world_imu(profile, t + dt) for dt in (-h, 0.0, h))
    velocity = (after[:, :3, 3] - before[:, :3, 3]) / (2 * h)
    np.testing.assert_allclose(velocity[:, :2], packets[:, [7, 6]], atol=1e-6)
    accel = (after[:, :3, 3] - 2 * now[:, :3, 3] + before[:, :3, 3]) / h**2
    f_world = now[:, :3, :3] @ packets[:, 11:14, None]
    np.testing.assert_allclose(f_world[:, :, 0] - [0.0, 0.0, G], accel, atol=2e-3)
    spin = np.einsum("nji,njk->nik", now[:, :3, :3], after[:, :3, :3] - before[:, :3, :3]) / (2 * h)
    np.testing.assert_allclose(np.stack([spin[:, 2, 1], spin[:, 0, 2], spin[:, 1, 0]], -1),
                               packets[:, 17:20], atol=1e-6)


def test_default_drive_accelerates_and_brakes():
    t = np.linspace(0.0, 2.0, 21)
    packets = oxts_packets(MotionProfile(), t)
    assert packets[:, 14].max() > 2.0 and packets[:, 14].min() < -2.0
    assert np.abs(packets[:, 14]).max() <= 3.1
    assert np.ptp(np.degrees(packets[:, 3])) > 1.0 and np.ptp(np.degrees(packets[:, 4])) > 1.0
    rates = np.degrees(packets[:, 17:19])  # wx, wy: of the order of the real sample's
    assert 1.0 < np.abs(rates).max() < 2.5


def test_timestamps_exact(out):
    expected = json.loads((_truth(out) / "timestamps_ns.json").read_text())
    files = {"oxts": "oxts/timestamps.txt", "image_02": "image_02/timestamps.txt",
             "image_03": "image_03/timestamps.txt",
             "velodyne_points": "velodyne_points/timestamps.txt",
             "velodyne_points_start": "velodyne_points/timestamps_start.txt",
             "velodyne_points_end": "velodyne_points/timestamps_end.txt"}
    assert expected.keys() == files.keys()
    pattern = re.compile(r"(\d{4})-(\d{2})-(\d{2}) (\d{2}):(\d{2}):(\d{2})\.(\d{9})")
    for sensor, rel in files.items():
        text = (_drive(out) / rel).read_text()
        assert text.endswith("\n")
        ns = []
        for line in text.splitlines():
            y, mo, d, hh, mm, ss, frac = pattern.fullmatch(line).groups()
            seconds = calendar.timegm((int(y), int(mo), int(d), int(hh), int(mm), int(ss)))
            ns.append(seconds * 10**9 + int(frac))
        assert ns == expected[sensor]
    oxts, image = np.array(expected["oxts"]), np.array(expected["image_02"])
    assert np.all(np.abs(np.diff(oxts) - 100_000_000) < 3_000_000)
    assert np.all((oxts - image > 1_000_000) & (oxts - image < 10_000_000))


def test_calibration_written_in_kitti_format(out, kitti):
    number = r"-?\d\.\d{6}e[+-]\d{2}"
    line_re = re.compile(rf"[A-Za-z_0-9]+: {number}( {number})*")
    camera_keys = ["S", "K", "D", "R", "T", "S_rect", "R_rect", "P_rect"]
    expected_keys = {
        "calib_cam_to_cam.txt": ["corner_dist"] + [f"{k}_0{n}" for n in range(4)
                                                   for k in camera_keys],
        "calib_velo_to_cam.txt": ["R", "T", "delta_f", "delta_c"],
        "calib_imu_to_velo.txt": ["R", "T"]}
    for name, keys in expected_keys.items():
        text = (out / DATE / name).read_text()
        lines = text.splitlines()
        assert text.endswith("\n") and re.fullmatch(
            r"calib_time: \d{2}-[A-Z][a-z]{2}-\d{4} \d{2}:\d{2}:\d{2}", lines[0])
        assert all(line_re.fullmatch(line) for line in lines[1:])
        assert [line.split(":")[0] for line in lines[1:]] == keys
    calib = pykitti.utils.read_calib_file(str(out / DATE / "calib_cam_to_cam.txt"))
    for n in range(4):
        np.testing.assert_array_equal(calib[f"S_rect_0{n}"], SIZE)
    P2 = calib["P_rect_02"].reshape(3, 4)
    assert P2[1, 3] != 0 and P2[2, 3] != 0 and calib["P_rect_03"][11] != 0
    assert P2[0, 0] == pytest.approx(721.5377 * SIZE[0] / 1242, rel=1e-6)
    angle = np.degrees(Rotation.from_matrix(kitti.calib.R_rect_00[:3, :3]).magnitude())
    assert 0.4 < angle < 0.6
    velo_in_cam = kitti.calib.T_cam0_velo_unrect[:3, :3]
    assert np.allclose(velo_in_cam, [[0, -1, 0], [0, 0, -1], [1, 0, 0]], atol=0.03)
    T_velo_imu = kitti.calib.T_velo_imu
    assert np.allclose(T_velo_imu[:3, 3], [-0.81, 0.32, -0.80], atol=0.05)


def test_dataformat_and_field_order_follow_schema(out):
    fields = load_schema("kitti_oxts")["fields"]
    assert [f["name"] for f in fields] == list(OXTS_FIELDS)
    lines = (_drive(out) / "oxts" / "dataformat.txt").read_text().splitlines()
    assert [line.split(":")[0] for line in lines] == list(OXTS_FIELDS)
    assert all(line.endswith(f["description"]) for line, f in zip(lines, fields))


def test_scene_json_describes_drive(out):
    scene = json.loads((_truth(out) / "scene.json").read_text())
    assert (scene["seed"], scene["frames"], scene["size"], scene["date"], scene["drive"]) == \
        (0, FRAMES, list(SIZE), DATE, 1)
    profile = MotionProfile(**scene["motion"])
    expected = pose_world_imu(profile, np.array([0.0]))
    np.testing.assert_array_equal(np.load(_truth(out) / "T_world_imu.npy")[0], expected[0])
    classes = {o["class"] for o in scene["objects"]}
    assert {"building", "car", "truck", "pole", "vegetation", "traffic sign"} <= classes


def test_per_ray_poses_equal_to_one_pose_give_the_same_scan():
    drive = plan_drive(SynthConfig(frames=1, size=(64, 32)))
    T = drive.T_world_velo()[0]
    single = scan(drive.scene, T)
    same = scan(drive.scene, np.broadcast_to(T, (len(beam_directions()), 4, 4)).copy())
    np.testing.assert_array_equal(same.points, single.points)
    np.testing.assert_allclose(same.world, single.world, rtol=0, atol=1e-9)
    np.testing.assert_allclose(_apply(T, single.points[:, :3]), single.world, atol=1e-4)


@pytest.mark.parametrize("kwargs, message", [
    ({"frames": 0}, "frames must be an integer >= 1"),
    ({"size": (63, 40)}, "size must be two integers"),
    ({"size": (320,)}, "size must be two integers"),
    ({"date": "2011-01-01"}, "date must be a calendar day"),
    ({"date": "2011_02_30"}, "date must be a calendar day"),
    ({"drive": 10_000}, "drive must be an integer in 0..9999"),
    ({"seed": -1}, "seed must be an integer >= 0"),
    ({"lidar": "global"}, "lidar must be one of rolling, instant"),
    ({"lidar": None}, "lidar must be one of rolling, instant"),
])
def test_bad_arguments_rejected(tmp_path, kwargs, message):
    with pytest.raises(GeoprepError, match=re.escape(message)):
        run_synth(tmp_path, progress=False, **kwargs)
    assert not any(tmp_path.iterdir())


def test_summary_and_other_drive_names(tmp_path):
    summary = run_synth(tmp_path, frames=1, size=(64, 32), seed=3, date="2012_03_04",
                        drive=17, lidar="instant", progress=False)
    assert summary.drive_dir == tmp_path / "2012_03_04" / "2012_03_04_drive_0017_sync"
    assert summary.truth_dir == tmp_path / "truth" / "2012_03_04_drive_0017_sync"
    assert dataclasses.astuple(summary)[4:8] == (1, (64, 32), 3, "instant")
    text = format_summary(summary)
    assert "1 frames 64x32" in text and "instant LiDAR" in text and str(summary.drive_dir) in text
    assert json.loads((summary.truth_dir / "scene.json").read_text())["lidar"] == "instant"
    stamps = json.loads((summary.truth_dir / "timestamps_ns.json").read_text())
    times = np.load(summary.truth_dir / "velodyne_time_ns" / "0000000000.npy")
    assert np.all(times == stamps["velodyne_points"][0])
    assert len(pykitti.raw(str(tmp_path), "2012_03_04", "0017")) == 1


def test_drives_of_one_date_share_its_calibration(tmp_path):
    """One rig per day, as in KITTI: a second drive (another seed) of the date keeps the
    calibration files, so the first drive's truth stays right; another image size under
    the same date is refused, naming the file, before anything of it is written."""
    first = run_synth(tmp_path, frames=1, size=(64, 32), seed=1, drive=1, progress=False)
    calib = {p.name: p.read_bytes() for p in first.date_dir.glob("calib_*.txt")}
    run_synth(tmp_path, frames=1, size=(64, 32), seed=2, drive=2, progress=False)
    assert {p.name: p.read_bytes() for p in first.date_dir.glob("calib_*.txt")} == calib
    other = run_synth(tmp_path, frames=1, size=(64, 32), seed=1, date="2011_01_02",
                      drive=1, progress=False)
    assert (other.date_dir / "calib_velo_to_cam.txt").read_bytes() \
        != calib["calib_velo_to_cam.txt"]
    with pytest.raises(GeoprepError, match="calibration is another one") as error:
        run_synth(tmp_path, frames=1, size=(96, 32), seed=3, drive=3, progress=False)
    assert error.value.path.parent == first.date_dir
    assert not (first.date_dir / "2011_01_01_drive_0003_sync").exists()
    assert {p.name: p.read_bytes() for p in first.date_dir.glob("calib_*.txt")} == calib


def test_culling_keeps_every_ray_that_hits():
    """Per-object culling (pixel rectangles, LiDAR cones) gives the brute-force result."""
    drive = plan_drive(SynthConfig(frames=1, size=SIZE))
    scene, calib = drive.scene, drive.calib
    T_cam = drive.T_world_cam(2)[0]
    dirs = pixel_rays(calib.K, SIZE) @ T_cam[:3, :3].T
    T_cam_world = np.linalg.inv(T_cam)
    corners = scene.corners() @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    culled = [rect_pixels(r, SIZE[0]) for r in pixel_rects(corners, calib.K, SIZE)]
    everything = [np.arange(len(dirs))] * len(culled)
    for fast, brute in zip(nearest_hits(scene, T_cam[:3, 3], dirs, culled, 300.0),
                           nearest_hits(scene, T_cam[:3, 3], dirs, everything, 300.0)):
        np.testing.assert_array_equal(fast, brute)
    assert sum(map(len, culled)) < 0.2 * len(culled) * len(dirs)

    T_velo = drive.T_world_velo()[0]
    velo_dirs = beam_directions() @ T_velo[:3, :3].T
    T_velo_world = np.linalg.inv(T_velo)
    corners = scene.corners() @ T_velo_world[:3, :3].T + T_velo_world[:3, 3]
    culled = candidate_rays(corners)
    near = [k for k, c in enumerate(culled) if 0 < len(c) < len(velo_dirs)][:40]
    for k in near:  # brute force on a sample of objects keeps the test fast
        _, ids = nearest_hits(scene, T_velo[:3, 3], velo_dirs,
                              [np.empty(0, int)] * k + [np.arange(len(velo_dirs))], 120.0)
        on_object = np.flatnonzero(ids == k)
        assert np.isin(on_object, culled[k]).all()
    assert sum(map(len, culled)) < 0.1 * len(culled) * len(velo_dirs)
