"""SIGL (Eqs. 3-4) on planes rendered analytically, against a direct evaluation of the
paper's matrix form, with its 8-direction bound, gradients and empty regions."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from geoprep.train.camera import backproject, disparity_to_depth
from geoprep.train.sigl import VOID, SiglSpec, region_variances, sigl_terms, vp_directions
from tests.train_scenes import BASELINE, depth_to_disparity, intrinsics, plane_depth, rotation

H, W = 48, 128
FLAT, VEHICLE, CONSTRUCTION = 0, 2, 3
GRAVITY = np.array([0.04, 1.0, -0.07]) / np.linalg.norm([0.04, 1.0, -0.07])  # tilted camera


def horizontal_axes(gamma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(e1, e2) as the module documents: camera x made horizontal, and gamma x e1."""
    x = np.array([1.0, 0.0, 0.0])
    e1 = x - (x @ gamma) * gamma
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(gamma, e1)


def render(normal: np.ndarray, offset: float, label: int, dtype=torch.float64):
    """(points (1, 3, N), labels (1, N), disparity (1, 1, H, W)) of the camera's view of a
    plane (seen up to 120 offsets away): disparity rendered analytically, then
    back-projected by geoprep's own path."""
    K = intrinsics()
    depth, seen = plane_depth(K, H, W, normal, offset, max_depth=120 * offset)
    disp = torch.tensor(depth_to_disparity(depth, K), dtype=dtype)[None, None]
    Kt = torch.tensor(K, dtype=dtype)[None]
    points = backproject(disparity_to_depth(disp, Kt, torch.tensor([BASELINE], dtype=dtype)), Kt)
    labels = torch.tensor(np.where(seen, label, VOID), dtype=torch.uint8).reshape(1, -1)
    return points, labels, disp


def gravity(dtype=torch.float64) -> torch.Tensor:
    return torch.tensor(GRAVITY, dtype=dtype)[None]


def variance_along(points: torch.Tensor, labels: torch.Tensor, direction: np.ndarray) -> float:
    """The paper's form, directly in numpy: 1/M ||(I - 11^T/M) X_bar n||^2 over the region
    ((I - 11^T/M) v is v minus its mean, applied without forming the M x M matrix)."""
    X = points[0].T[labels[0] != VOID].double().numpy()  # (M, 3)
    v = X @ direction
    r = v - np.ones(len(v)) * (np.ones(len(v)) @ v) / len(v)
    return float(r @ r / len(v))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("height", [0.01, 1.65, 40.0])
def test_hp_is_zero_on_planes_perpendicular_to_gravity(dtype, height):
    points, labels, _ = render(GRAVITY, height, FLAT, dtype)
    var = region_variances(points, labels, gravity(dtype), [FLAT], min_pixels=10)
    spread = float(torch.einsum("bdn,bdn->", points - points.mean(2, keepdim=True),
                                points - points.mean(2, keepdim=True))) / points.shape[2]
    eps = torch.finfo(dtype).eps
    assert var.valid.all() and var.counts[0, 0] > 1000
    assert float(var.hp[0, 0]) <= 100 * eps**2 * spread + 1e-30  # zero to rounding
    tilted = rotation([1.0, 0.0, 0.3], math.radians(5)) @ GRAVITY
    points, labels, _ = render(tilted, height, FLAT, dtype)
    hp = float(region_variances(points, labels, gravity(dtype), [FLAT], min_pixels=10).hp[0, 0])
    assert hp > 1e-4 * height**2
    assert hp == pytest.approx(variance_along(points, labels, GRAVITY), rel=1e-4)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("k", range(8))
def test_vp_is_zero_for_walls_facing_a_sampled_direction(k, dtype):
    e1, e2 = horizontal_axes(GRAVITY)
    angle = math.radians(45 * k)
    normal = math.cos(angle) * e1 + math.sin(angle) * e2
    normal = -normal if normal[2] < 0 else normal  # the same line; the wall is now in view
    points, labels, _ = render(normal, 6.0, CONSTRUCTION, dtype)
    assert (labels != VOID).sum() > 500
    var = region_variances(points, labels, gravity(dtype), [CONSTRUCTION], min_pixels=10)
    spread = variance_along(points, labels, np.cross(GRAVITY, normal))  # along the wall, metres^2
    assert spread > 1 and float(var.vp[0, 0]) <= 100 * torch.finfo(dtype).eps * spread


@pytest.mark.parametrize("degrees", [5.0, 12.0, 22.5, 30.0, 61.0])
def test_vp_between_sampled_directions_meets_the_sin2_bound(degrees):
    e1, e2 = horizontal_axes(GRAVITY)
    angle = math.radians(-90 + degrees)  # walls ahead-left of a camera looking along +z
    normal = math.cos(angle) * e1 + math.sin(angle) * e2
    normal = normal if normal[2] > 0 else -normal
    points, labels, _ = render(normal, 8.0, VEHICLE)
    vp = float(region_variances(points, labels, gravity(), [VEHICLE], min_pixels=10).vp[0, 0])
    along_wall = np.cross(GRAVITY, normal)
    var_t = variance_along(points, labels, along_wall)
    offset = (degrees % 45.0)
    nearest = math.radians(min(offset, 45.0 - offset))
    assert vp == pytest.approx(math.sin(nearest) ** 2 * var_t, rel=1e-6, abs=1e-12)
    assert vp <= math.sin(math.radians(22.5)) ** 2 * var_t * (1 + 1e-9)
    if offset != 0:
        assert vp > 0


def test_vp_is_positive_for_a_horizontal_plane():
    points, labels, _ = render(GRAVITY, 1.65, CONSTRUCTION)
    vp = float(region_variances(points, labels, gravity(), [CONSTRUCTION], min_pixels=10).vp[0, 0])
    directions = vp_directions(gravity())[0].numpy()
    assert vp > 1.0  # metres^2: a road seen to 200 m spreads along every horizontal line
    assert vp == pytest.approx(min(variance_along(points, labels, u) for u in directions), rel=1e-9)


def test_directions_are_unit_every_45_degrees_in_the_null_space():
    g = torch.tensor([[0.0, 1.0, 0.0], [0.3, 0.9, 0.1], [1.0, 0.05, 0.0]], dtype=torch.float64)
    u = vp_directions(g)
    gamma = torch.nn.functional.normalize(g, dim=1)
    assert torch.allclose(u.norm(dim=2), torch.ones(3, 8, dtype=torch.float64))
    assert torch.einsum("bkd,bd->bk", u, gamma).abs().max() < 1e-12
    cos_next = torch.einsum("bkd,bkd->bk", u, u.roll(1, dims=1))
    assert torch.allclose(cos_next, torch.full((3, 8), math.sqrt(0.5), dtype=torch.float64))
    assert torch.allclose(u[0, 0], torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))


def test_batched_regions_match_the_matrix_form_per_image_and_category():
    gen = torch.Generator().manual_seed(0)
    points = torch.randn(3, 3, 400, generator=gen, dtype=torch.float64) * torch.tensor([4.0, 1.0, 9.0],
                                                                                  dtype=torch.float64)[:, None]
    labels = torch.randint(0, 7, (3, 400), generator=gen).to(torch.uint8)
    labels[:, :40] = VOID
    g = torch.randn(3, 3, generator=gen, dtype=torch.float64)
    cats = [0, 2, 3, 5]
    var = region_variances(points, labels, g, cats, min_pixels=1)
    for b in range(3):
        gamma = (g[b] / g[b].norm()).numpy()
        dirs = vp_directions(g[b:b + 1])[0].numpy()
        for i, c in enumerate(cats):
            lab = torch.where(labels[b] == c, labels[b], torch.tensor(VOID, dtype=torch.uint8))[None]
            assert float(var.hp[b, i]) == pytest.approx(variance_along(points[b:b + 1], lab, gamma), rel=1e-9)
            expected_vp = min(variance_along(points[b:b + 1], lab, u) for u in dirs)
            assert float(var.vp[b, i]) == pytest.approx(expected_vp, rel=1e-9)


def test_gradients_are_finite_and_flow_to_the_disparity_in_the_region_only():
    tilted = rotation([1.0, 0.0, 0.0], math.radians(8)) @ GRAVITY
    _, labels, disp = render(tilted, 1.65, FLAT, torch.float32)
    disp = disp.clone().requires_grad_(True)
    K = torch.tensor(intrinsics(), dtype=torch.float32)[None]
    points = backproject(disparity_to_depth(disp, K, torch.tensor([BASELINE])), K)
    spec = SiglSpec(horizontal=(FLAT,), vertical=(VEHICLE,), weights={}, min_pixels=10)
    terms = sigl_terms(points, labels, gravity(torch.float32), spec)
    sum(terms.values()).backward()
    grad = disp.grad.reshape(-1)
    region = labels[0] != VOID
    assert torch.isfinite(grad).all()
    assert grad[region].abs().sum() > 0 and grad[~region].abs().sum() == 0
    assert terms[VEHICLE].item() == 0.0  # no vehicle pixels


def test_empty_and_small_regions_give_zero_not_nan():
    points = torch.randn(2, 3, 50, dtype=torch.float32, requires_grad=True)
    labels = torch.full((2, 50), VOID, dtype=torch.uint8)
    labels[1, :4] = CONSTRUCTION  # below min_pixels
    spec = SiglSpec(horizontal=(FLAT,), vertical=(VEHICLE, CONSTRUCTION), weights={}, min_pixels=5)
    terms = sigl_terms(points, labels, gravity(torch.float32).expand(2, 3), spec)
    assert all(t.item() == 0.0 for t in terms.values())
    sum(terms.values()).backward()
    assert torch.isfinite(points.grad).all() and points.grad.abs().sum() == 0


def test_bad_inputs_raise_clear_errors():
    points = torch.zeros(1, 3, 10)
    with pytest.raises(ValueError, match="labels"):
        region_variances(points, torch.zeros(1, 9, dtype=torch.uint8), gravity(torch.float32), [0], 1)
    with pytest.raises(ValueError, match="gravity"):
        region_variances(points, torch.zeros(1, 10, dtype=torch.uint8), torch.zeros(1, 2), [0], 1)
    with pytest.raises(ValueError, match="distinct"):
        region_variances(points, torch.zeros(1, 10, dtype=torch.uint8), gravity(torch.float32), [0, 0], 1)
    with pytest.raises(ValueError, match="both"):
        SiglSpec(horizontal=(0,), vertical=(0,), weights={}, min_pixels=1)


def test_scale_invariant_sigl_is_unchanged_by_scaling_the_scene_and_zero_on_planes():
    torch.manual_seed(0)
    gravity = torch.tensor([[0.0, 1.0, 0.0]])
    points = torch.rand(1, 3, 400) * torch.tensor([[[10.0], [2.0], [40.0]]]) + torch.tensor([[[0.0], [0.0], [2.0]]])
    labels = torch.zeros(1, 400, dtype=torch.long)
    spec = SiglSpec(horizontal=(0,), vertical=(), weights={}, min_pixels=10, scale_invariant=True)
    base = sigl_terms(points, labels, gravity, spec)[0]
    assert base > 0
    torch.testing.assert_close(sigl_terms(points * 7.0, labels, gravity, spec)[0], base)
    m2 = sigl_terms(points, labels, gravity, replace(spec, scale_invariant=False))[0]
    torch.testing.assert_close(base, m2 / (points[0, 2] ** 2).mean())
    level = points.clone()
    level[:, 1] = 1.6
    assert sigl_terms(level, labels, gravity, spec)[0].abs() < 1e-10
