import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geoprep.geometry.gravity import (
    gravity_imu_from_accel,
    gravity_imu_from_accel_minimal,
    gravity_imu_from_attitude,
    roll_pitch_from_accel,
)
from geoprep.geometry.horizon import horizon_line, line_in_image
from geoprep.geometry.plane import fit_plane_ransac
from geoprep.geometry.rotations import (
    R_world_imu_from_rpy,
    angle_between_deg,
    rotate_minimal,
)

RNG = np.random.default_rng(7)
G = 9.81


def test_attitude_rotation_matches_scipy_intrinsic_zyx():
    rpy = RNG.uniform(-0.5, 0.5, (50, 3))
    ours = R_world_imu_from_rpy(rpy[:, 0], rpy[:, 1], rpy[:, 2])
    ref = Rotation.from_euler("ZYX", rpy[:, ::-1]).as_matrix()
    np.testing.assert_allclose(ours, ref, atol=1e-14)


def test_gravity_from_attitude_signs_and_closed_form():
    roll, pitch = RNG.uniform(-0.3, 0.3, 40), RNG.uniform(-0.3, 0.3, 40)
    R = R_world_imu_from_rpy(roll, pitch, RNG.uniform(-3, 3, 40))
    np.testing.assert_allclose(gravity_imu_from_attitude(roll, pitch),
                               np.einsum("nji,j->ni", R, [0, 0, -1.0]), atol=1e-15)
    front_down = gravity_imu_from_attitude(np.array([0.0]), np.array([0.1]))[0]
    left_up = gravity_imu_from_attitude(np.array([0.1]), np.array([0.0]))[0]
    assert front_down[0] > 0  # gravity leans forward when the nose dips
    assert left_up[1] < 0  # and to the right (-y) when the left side rises


def test_minimal_rotation_maps_a_onto_b_about_their_normal():
    a, b = RNG.normal(size=(30, 3)), RNG.normal(size=(30, 3))
    a[0], b[0] = [1, 2, 3], [-2, -4, -6]  # antiparallel
    a[1], b[1] = [0, 0, 5], [0, 0, 1]  # parallel
    unit = lambda v: v / np.linalg.norm(v, axis=1)[:, None]  # noqa: E731
    np.testing.assert_allclose(rotate_minimal(a, b, unit(a)), unit(b), atol=1e-12)
    axis = np.cross(a[2:], b[2:])  # the axis is fixed, so the angle is the minimal one
    np.testing.assert_allclose(rotate_minimal(a[2:], b[2:], axis), axis, atol=1e-12)
    v = RNG.normal(size=(30, 3))
    np.testing.assert_allclose(np.linalg.norm(rotate_minimal(a, b, v), axis=1),
                               np.linalg.norm(v, axis=1), rtol=1e-12)
    np.testing.assert_allclose(rotate_minimal(a[1:2], b[1:2], v[1:2]), v[1:2], atol=1e-15)
    half = rotate_minimal(a[:1], b[:1], v[:1])[0]  # R v = 2 n (n . v) - v with n normal to a
    assert np.dot(half + v[0], a[0]) == pytest.approx(0.0, abs=1e-12)


def _specific_force(roll, pitch, a_level):
    """Body and level specific force for a level-frame acceleration (N, 3)."""
    f_level = a_level - np.array([0, 0, -G])
    R_level_imu = R_world_imu_from_rpy(roll, pitch, np.zeros_like(roll))
    return np.einsum("nji,nj->ni", R_level_imu, f_level), f_level


def test_zero_yaw_solver_exact_under_any_acceleration():
    n = 200
    roll, pitch = RNG.uniform(-0.1, 0.1, n), RNG.uniform(-0.1, 0.1, n)
    a_level = np.c_[RNG.uniform(-6, 6, (n, 2)), RNG.uniform(-1, 1, n)]
    body, level = _specific_force(roll, pitch, a_level)
    r, p = roll_pitch_from_accel(body, level)
    np.testing.assert_allclose(r, roll, atol=1e-12)
    np.testing.assert_allclose(p, pitch, atol=1e-12)
    truth = gravity_imu_from_attitude(roll, pitch)
    assert angle_between_deg(gravity_imu_from_accel(body, level), truth).max() < 1e-9


def test_minimal_rotation_error_grows_with_horizontal_acceleration_as_predicted():
    """The minimal rotation has no component along the measured force s, while the true
    level->body rotation (rotation vector theta) has: its twist theta.s_hat is lost, so
    the gravity error is ~ |theta . s_hat| * sin(angle(s, up)), with sin(angle) ~ a_h / g:
    zero at rest, growing with horizontal acceleration."""
    roll, pitch = np.full(6, np.radians(2.0)), np.full(6, np.radians(-1.5))
    a_h = np.array([0.0, 0.25, 0.5, 1.0, 2.0, 4.0])
    a_level = np.c_[a_h * 0.8, a_h * 0.6, np.zeros(6)]
    body, level = _specific_force(roll, pitch, a_level)
    truth = gravity_imu_from_attitude(roll, pitch)
    error = np.radians(angle_between_deg(gravity_imu_from_accel_minimal(body, level), truth))
    R_imu_level = np.swapaxes(R_world_imu_from_rpy(roll, pitch, np.zeros(6)), 1, 2)
    theta = Rotation.from_matrix(R_imu_level).as_rotvec()
    s_hat = level / np.linalg.norm(level, axis=1)[:, None]
    predicted = np.abs(np.sum(theta * s_hat, axis=1)) * np.radians(
        angle_between_deg(level, np.tile([0, 0, 1.0], (6, 1))))
    assert error[0] < 1e-12
    assert np.all(np.diff(error) > 0)
    np.testing.assert_allclose(error[1:], predicted[1:], rtol=0.03)
    assert np.degrees(error[a_h <= 0.5]).max() < 0.5


def test_ransac_recovers_plane_with_outliers():
    normal = np.array([0.02, 0.999, -0.01])
    normal /= np.linalg.norm(normal)
    xz = RNG.uniform(-10, 10, (3000, 2))
    on_plane = np.c_[xz[:, 0], np.zeros(3000), xz[:, 1]]
    on_plane[:, 1] = (1.65 - on_plane @ normal) / normal[1] + RNG.normal(0, 0.005, 3000)
    points = np.r_[on_plane, RNG.uniform(-10, 10, (1500, 3))]
    plane = fit_plane_ransac(points, threshold=0.02)
    assert angle_between_deg(plane.normal[None] * np.sign(plane.normal[1]), normal[None])[0] < 0.02
    assert plane.inliers[:3000].mean() > 0.99 and plane.inliers[3000:].mean() < 0.02
    again = fit_plane_ransac(points, threshold=0.02)
    np.testing.assert_array_equal(plane.normal, again.normal)
    with pytest.raises(ValueError, match="at least 3 points"):
        fit_plane_ransac(points[:2])


def test_horizon_of_level_camera_is_the_principal_row():
    K = np.array([[721.5, 0, 609.6], [0, 721.5, 172.9], [0, 0, 1]])
    line = horizon_line(K, np.array([0.0, 1.0, 0.0]))
    (u0, v0), (u1, v1) = line_in_image(line, 1242, 375)
    assert (u0, u1) == (0, 1241) and v0 == pytest.approx(172.9) and v1 == pytest.approx(172.9)
    gravity = np.array([0.05, 0.99, -0.1])
    gravity /= np.linalg.norm(gravity)
    ends = line_in_image(horizon_line(K, gravity), 1242, 375)
    for u, v in ends:  # points of the horizon back-project to rays perpendicular to gravity
        ray = np.linalg.solve(K, [u, v, 1.0])
        assert abs(ray @ gravity) / np.linalg.norm(ray) < 1e-12
    assert line_in_image(horizon_line(K, np.array([0.0, 0.0, 1.0])), 1242, 375) is None
