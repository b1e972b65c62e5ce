"""SIGL's window form (the published std ratios) on planes rendered analytically: zero on
planes perpendicular to gravity and on walls facing a sampled direction (also two
parallel facades in one category, where the region form is not zero), scale-free, 0 for
empty categories, finite gradients, and the unfold layout against a direct evaluation."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from geoprep.errors import GeoprepError
from geoprep.train.camera import backproject, disparity_to_depth
from geoprep.train.objective import LossWeights, objective, sigl_at_scale
from geoprep.train.sigl import VOID, region_variances
from geoprep.train.sigl_window import (STRIDE, WINDOW, std_ratios, window_directions, window_grid,
                                       window_labels, window_terms)
from geoprep.train.trainer import TrainConfig
from tests.train_batches import samples
from tests.train_scenes import BASELINE, depth_to_disparity, intrinsics, plane_depth, rotation

H, W = 48, 128
FLAT, VEHICLE, CONSTRUCTION = 0, 2, 3
GRAVITY = np.array([0.04, 1.0, -0.07]) / np.linalg.norm([0.04, 1.0, -0.07])  # tilted camera


def whole_windows(seen: np.ndarray, label: int) -> np.ndarray:
    """(H, W) uint8 labels: ``label`` at the centre pixel of every window lying wholly on
    ``seen`` pixels (where the window form reads a window's label), VOID elsewhere."""
    rows, cols = window_grid(*seen.shape)
    out = np.full(seen.shape, VOID, dtype=np.uint8)
    for i in range(rows):
        for j in range(cols):
            r, c = STRIDE * i, STRIDE * j
            if seen[r:r + WINDOW, c:c + WINDOW].all():
                out[r + WINDOW // 2, c + WINDOW // 2] = label
    return out


def points_of(depth: np.ndarray, dtype=torch.float64, requires_grad: bool = False):
    """(points (1, 3, H, W), disparity leaf) back-projected by geoprep's own path."""
    K = intrinsics()
    disp = torch.tensor(depth_to_disparity(depth, K), dtype=dtype)[None, None].requires_grad_(requires_grad)
    Kt = torch.tensor(K, dtype=dtype)[None]
    points = backproject(disparity_to_depth(disp, Kt, torch.tensor([BASELINE], dtype=dtype)), Kt)
    return points.reshape(1, 3, *depth.shape), disp


def render(normal: np.ndarray, offset: float, label: int, dtype=torch.float64):
    """(points (1, 3, H, W), labels (1, H, W)) of the camera's view of one plane."""
    depth, seen = plane_depth(intrinsics(), H, W, normal, offset, max_depth=120 * offset)
    points, _ = points_of(depth, dtype)
    return points, torch.tensor(whole_windows(seen, label))[None]


def gravity(dtype=torch.float64) -> torch.Tensor:
    return torch.tensor(GRAVITY, dtype=dtype)[None]


def sampled_normal(k: int) -> np.ndarray:
    """The k-th of the 8 directions 45 degrees apart in N(gamma), turned to face the camera."""
    e1, e2 = window_directions(gravity())[0, 1].numpy(), window_directions(gravity())[0, 3].numpy()
    n = math.cos(math.radians(45 * k)) * e1 + math.sin(math.radians(45 * k)) * e2
    return -n if n[2] < 0 else n


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-4), (torch.float64, 1e-9)])
@pytest.mark.parametrize("height", [0.01, 1.65, 40.0])
def test_hp_is_zero_on_planes_perpendicular_to_gravity(dtype, tol, height):
    points, labels = render(GRAVITY, height, FLAT, dtype)
    assert (labels == FLAT).sum() > 50
    hp = window_terms(points, labels, gravity(dtype), [FLAT], [])[FLAT]
    assert 0 <= hp.item() < tol
    tilted = rotation([1.0, 0.0, 0.3], math.radians(5)) @ GRAVITY
    points, labels = render(tilted, height, FLAT, dtype)
    assert window_terms(points, labels, gravity(dtype), [FLAT], [])[FLAT].item() > 0.01


@pytest.mark.parametrize("k", range(8))
def test_vp_is_zero_for_walls_facing_a_sampled_direction(k):
    points, labels = render(sampled_normal(k), 6.0, CONSTRUCTION)
    assert (labels == CONSTRUCTION).sum() > 20
    assert window_terms(points, labels, gravity(), [], [CONSTRUCTION])[CONSTRUCTION].item() < 1e-9
    between = sampled_normal(k) + 0.4 * np.cross(GRAVITY, sampled_normal(k))  # ~22 degrees off
    points, labels = render(between / np.linalg.norm(between), 6.0, CONSTRUCTION)
    assert window_terms(points, labels, gravity(), [], [CONSTRUCTION])[CONSTRUCTION].item() > 0.01


def test_two_parallel_facades_in_one_category_give_zero_where_the_region_form_does_not():
    normal = sampled_normal(0)  # camera x made horizontal: walls left and right of the street
    right, seen_r = plane_depth(intrinsics(), H, W, normal, 4.0, max_depth=60.0)
    left, seen_l = plane_depth(intrinsics(), H, W, -normal, 7.0, max_depth=60.0)
    depth = np.where(seen_r, right, left)
    seen = seen_r | seen_l
    points, _ = points_of(depth)
    # windows wholly on one facade (those straddling both are the only non-planar ones)
    labels = torch.tensor(np.minimum(whole_windows(seen_r, CONSTRUCTION), whole_windows(seen_l, CONSTRUCTION)))[None]
    assert (labels[0, :, : W // 2] == CONSTRUCTION).any() and (labels[0, :, W // 2:] == CONSTRUCTION).any()
    vp = window_terms(points, labels, gravity(), [], [CONSTRUCTION])[CONSTRUCTION].item()
    assert vp < 1e-9
    pixels = torch.tensor(np.where(seen, CONSTRUCTION, VOID), dtype=torch.uint8).reshape(1, -1)
    region = region_variances(points.reshape(1, 3, -1), pixels, gravity(), [CONSTRUCTION], 10).vp[0, 0]
    assert region.item() > 1.0  # m^2: the facades are 11 m apart


def smooth_scene(seed: int = 0, dtype=torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    """A curved surface (no plane) and a random mask of three categories and void."""
    gen = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    depth = 8.0 + 3.0 * np.sin(u / 9.0) * np.cos(v / 7.0) + 0.05 * u
    points, _ = points_of(depth, dtype)
    labels = torch.tensor(gen.choice([FLAT, VEHICLE, CONSTRUCTION, VOID], size=(H, W)).astype(np.uint8))[None]
    return points, labels


def test_terms_are_scale_free():
    points, labels = smooth_scene()
    base = window_terms(points, labels, gravity(), [FLAT], [VEHICLE, CONSTRUCTION])
    scaled = window_terms(2.0 * points, labels, gravity(), [FLAT], [VEHICLE, CONSTRUCTION])
    assert all(base[c].item() > 0.01 for c in base)
    for c in base:
        assert scaled[c].item() == pytest.approx(base[c].item(), rel=1e-12)


def test_std_ratios_match_a_direct_evaluation_per_window():
    points, _ = smooth_scene()
    gen = torch.Generator().manual_seed(1)
    points = points + 0.05 * torch.randn(points.shape, generator=gen, dtype=torch.float64)
    batch = torch.cat([points, 0.5 * points.flip(3)])
    g = torch.tensor(np.stack([[0.0, 1.0, 0.0], GRAVITY]), dtype=torch.float64)
    ratios = std_ratios(batch, g, window=6, stride=3)
    rows, cols = window_grid(H, W, 6, 3)
    assert ratios.shape == (2, 5, rows, cols)
    dirs = window_directions(g).numpy()
    for b in range(2):
        for i, j in [(0, 0), (rows - 1, cols - 1), (5, 17), (rows // 2, 3)]:
            X = batch[b, :, 3 * i:3 * i + 6, 3 * j:3 * j + 6].reshape(3, -1).numpy().T  # (36, 3)
            std = (X - X.mean(0)) @ dirs[b].T
            std = np.sqrt((std ** 2).mean(0))
            np.testing.assert_allclose(ratios[b, :, i, j].numpy(), std / std.sum(), rtol=1e-9)
    torch.testing.assert_close(ratios.sum(1), torch.ones(2, rows, cols, dtype=torch.float64))


def test_directions_are_gravity_then_four_horizontal_lines_45_degrees_apart():
    g = torch.tensor([[0.0, 2.0, 0.0], [0.3, 0.9, 0.1]], dtype=torch.float64)
    d = window_directions(g)
    gamma = torch.nn.functional.normalize(g, dim=1)
    torch.testing.assert_close(d[:, 0], gamma)
    torch.testing.assert_close(d.norm(dim=2), torch.ones(2, 5, dtype=torch.float64))
    assert torch.einsum("bkd,bd->bk", d[:, 1:], gamma).abs().max() < 1e-12
    cos = torch.einsum("bkd,bld->bkl", d[:, 1:], d[:, 1:])
    expected = torch.tensor([[math.cos(math.radians(45 * abs(k - j))) for j in range(4)] for k in range(4)],
                            dtype=torch.float64)
    torch.testing.assert_close(cos, expected.expand(2, 4, 4))
    torch.testing.assert_close(d[0, 1], torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))


def test_window_label_is_the_centre_pixel():
    mask = torch.arange(H * W).reshape(1, H, W)
    labels = window_labels(mask)
    rows, cols = window_grid(H, W)
    assert labels.shape == (1, rows, cols) == (1, (H - 8) // 4 + 1, (W - 8) // 4 + 1)
    assert labels[0, 2, 5].item() == (4 * 2 + 4) * W + 4 * 5 + 4
    assert labels[0, -1, -1].item() == (4 * (rows - 1) + 4) * W + 4 * (cols - 1) + 4


def test_empty_categories_and_tiny_maps_give_zero_not_nan():
    points, _ = smooth_scene(dtype=torch.float32)
    points.requires_grad_(True)
    void = torch.full((1, H, W), VOID, dtype=torch.uint8)
    terms = window_terms(points, void, gravity(torch.float32), [FLAT], [VEHICLE])
    assert all(t.item() == 0.0 for t in terms.values())
    sum(terms.values()).backward()
    assert torch.isfinite(points.grad).all() and points.grad.abs().sum() == 0
    tiny = window_terms(points[..., :6, :6].detach(), void[..., :6, :6], gravity(torch.float32), [FLAT], [])
    assert tiny[FLAT].item() == 0.0


def test_gradients_are_finite_on_exact_planes_and_flow_only_from_labelled_windows():
    depth, seen = plane_depth(intrinsics(), H, W, GRAVITY, 1.65, max_depth=200.0)
    points, disp = points_of(depth, torch.float32, requires_grad=True)
    labels = torch.tensor(whole_windows(seen, FLAT))[None]
    labels[..., : H // 2, :] = VOID
    terms = window_terms(points, labels, gravity(torch.float32), [FLAT], [CONSTRUCTION])
    (terms[FLAT] + terms[CONSTRUCTION]).backward()
    grad = disp.grad[0, 0]
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0
    assert grad[: H // 2 - WINDOW].abs().sum() == 0  # rows of no labelled window


def test_bad_inputs_raise_clear_errors():
    points, labels = smooth_scene()
    with pytest.raises(ValueError, match="mask"):
        window_terms(points, labels[..., 1:], gravity(), [FLAT], [])
    with pytest.raises(ValueError, match="distinct"):
        window_terms(points, labels, gravity(), [FLAT], [FLAT])
    with pytest.raises(ValueError, match="points"):
        std_ratios(points[0], gravity())


def test_config_resolves_the_published_weights_and_the_objective_weighs_scale_s_by_half_to_the_s():
    assert TrainConfig().sigl_region == "category"  # the default (pipelines/ablation_results.md)
    assert TrainConfig().category_weights == {}
    config = TrainConfig(height=64, width=128, batch_size=2, sigl_region="window")
    assert (config.sigl_region, config.sigl_window, config.sigl_stride) == ("window", 8, 4)
    assert config.category_weights == {"flat": 1.0, "vehicle": 0.5, "construction": 0.5}
    assert TrainConfig(category_weights={"flat": 2.0}).category_weights == {"flat": 2.0}
    before = json.loads(TrainConfig().to_json())
    for key in ("sigl_region", "sigl_window", "sigl_stride"):
        del before[key]  # a config written before the window form: the category form it ran
    assert TrainConfig.from_json(json.dumps({**before, "category_weights": {}})).sigl_region == "category"
    assert TrainConfig.from_json(config.to_json()) == config
    with pytest.raises(GeoprepError, match="sigl_region"):
        TrainConfig(sigl_region="pixels")
    spec = config.sigl_spec()
    assert (spec.region, spec.window, spec.stride, spec.weights) == ("window", 8, 4, {0: 1.0, 2: 0.5, 3: 0.5})
    batch = samples(2, 64, 128, seed=0)
    gen = torch.Generator().manual_seed(0)
    disparities = [0.01 + 0.02 * torch.rand(2, 2, 64 // 2**s, 128 // 2**s, generator=gen) for s in range(4)]
    terms = objective(disparities, batch, LossWeights(), spec)
    expected = sum(0.5**s * sum(spec.weights.get(c, 1.0) * t for c, t in
                                sigl_at_scale(d[:, :1], batch, spec, s, 80.0).items())
                   for s, d in enumerate(disparities))
    torch.testing.assert_close(terms["sigl"], expected)
    assert terms["sigl/0"] > 0 and terms["sigl/3"] > 0
