"""Warping and photometric losses on analytically rendered views with known geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from geoprep.train.photometric import appearance_error, min_reprojection_error
from geoprep.train.regularizers import edge_aware_smoothness, left_right_consistency
from geoprep.train.ssim import ssim
from geoprep.train.warp import from_other_view, reproject
from tests.train_scenes import BASELINE, depth_to_disparity, intrinsics, rotation, street, textured_planes

H, W = 48, 128


def as_image(a: np.ndarray) -> torch.Tensor:
    return torch.tensor(a, dtype=torch.float32).permute(2, 0, 1)[None]


def as_map(a: np.ndarray) -> torch.Tensor:
    return torch.tensor(a, dtype=torch.float32)[None, None]


def stereo_pair():
    """(left, right, disparity_left, disparity_right) of the street seen by a rectified pair."""
    K = intrinsics()
    depth_l, left, _ = textured_planes(K, H, W, street())
    depth_r, right, _ = textured_planes(K, H, W, street(), t_wc=np.array([BASELINE, 0.0, 0.0]))
    return (as_image(left), as_image(right), as_map(depth_to_disparity(depth_l, K)),
            as_map(depth_to_disparity(depth_r, K)))


def interior(error: torch.Tensor, disparity: torch.Tensor, side: str) -> torch.Tensor:
    """Mean error over pixels whose match lies inside the other image (3-pixel margin)."""
    u = torch.arange(W, dtype=torch.float32)
    shift = disparity[0, 0] * W
    inside = (u - shift >= 3) if side == "left" else (u + shift <= W - 4)
    inside[:2], inside[-2:] = False, False
    return error[0, 0][inside].mean()


RIGHT, LEFT = torch.tensor([1.0]), torch.tensor([-1.0])  # where the other camera is


def test_stereo_warp_at_the_true_disparity_reconstructs_both_views():
    left, right, d_l, d_r = stereo_pair()
    true_l = interior(appearance_error(from_other_view(right, d_l, RIGHT), left), d_l, "left")
    true_r = interior(appearance_error(from_other_view(left, d_r, LEFT), right), d_r, "right")
    assert true_l < 0.01 and true_r < 0.01
    for factor in (0.7, 0.9, 1.1, 1.3):
        wrong = interior(appearance_error(from_other_view(right, d_l * factor, RIGHT), left), d_l, "left")
        assert wrong > 3 * true_l
    wrong_side = interior(appearance_error(from_other_view(right, d_l, LEFT), left), d_l, "left")
    assert wrong_side > 10 * true_l
    assert interior(appearance_error(right, left), d_l, "left") > 5 * true_l  # no warp at all


def test_left_right_consistency_is_small_at_the_true_disparities_only():
    _, _, d_l, d_r = stereo_pair()
    assert left_right_consistency(d_l, d_r, RIGHT) < 0.05 * left_right_consistency(d_l, d_r * 1.5, RIGHT)
    assert torch.isclose(left_right_consistency(d_l, d_r, RIGHT), left_right_consistency(d_r, d_l, LEFT))


@pytest.mark.parametrize("yaw_deg", [0.0, 2.0])
def test_mono_reprojection_with_the_true_pose_and_depth_reconstructs_the_target(yaw_deg):
    K = intrinsics()
    R_ws = rotation([0.0, 1.0, 0.0], math.radians(yaw_deg))
    t_ws = np.array([0.1, 0.0, -1.0])  # the source frame one metre behind
    depth_t, target, _ = textured_planes(K, H, W, street())
    _, source, _ = textured_planes(K, H, W, street(), R_wc=R_ws, t_wc=t_ws)
    T_ws = np.eye(4)
    T_ws[:3, :3], T_ws[:3, 3] = R_ws, t_ws
    T_st = torch.tensor(np.linalg.inv(T_ws), dtype=torch.float32)[None]  # target = world frame
    Kt = torch.tensor(K, dtype=torch.float32)[None]
    warped = reproject(as_image(source), as_map(depth_t), Kt, T_st)
    inner = (slice(None), slice(None), slice(6, -6), slice(12, -12))  # all project into the source
    error = appearance_error(warped, as_image(target))[inner].mean()
    wrong_depth = appearance_error(reproject(as_image(source), as_map(depth_t * 1.3), Kt, T_st),
                                   as_image(target))[inner].mean()
    assert error < 0.01 and wrong_depth > 3 * error
    loss, mask = min_reprojection_error(as_image(target), [warped], [as_image(source)])
    assert mask[inner].float().mean() > 0.9 and loss[inner].mean() <= error


def test_auto_mask_drops_static_pixels():
    image = torch.rand(1, 3, 16, 16, generator=torch.Generator().manual_seed(0))
    shifted = image.roll(1, dims=3)
    loss, mask = min_reprojection_error(image, [shifted], [image])  # the camera did not move
    assert not mask.any() and loss.abs().max() == 0


def test_ssim_and_appearance_on_identical_and_different_images():
    a = torch.rand(2, 3, 12, 20, generator=torch.Generator().manual_seed(1))
    assert torch.allclose(ssim(a, a), torch.ones_like(a), atol=1e-5)
    assert appearance_error(a, a).abs().max() < 1e-5
    b = 1 - a
    err = appearance_error(a, b)
    assert err.shape == (2, 1, 12, 20) and (err > 0.1).float().mean() > 0.9
    with pytest.raises(ValueError, match="same shape"):
        appearance_error(a, a[:, :, :-1])


def test_smoothness_is_zero_for_constant_and_scale_free():
    image = torch.rand(1, 3, 10, 10)
    flat = torch.full((1, 1, 10, 10), 0.1)
    assert edge_aware_smoothness(flat, image) == 0
    ramp = torch.linspace(0.05, 0.2, 10).expand(1, 1, 10, 10).contiguous()
    assert edge_aware_smoothness(ramp, image) > 0
    assert torch.isclose(edge_aware_smoothness(ramp, image), edge_aware_smoothness(3 * ramp, image))
