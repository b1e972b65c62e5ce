"""The paper's semantically informed geometric losses (SIGL, Sect. III-A/B, Eqs. 3-4).

For each image and each category region Omega (pixels of one category id in the mask),
with X_i the back-projected points (Eq. 1) and mu their mean over Omega:

- L_HP(Omega) = 1/|Omega| sum_i ((X_i - mu)^T gamma)^2, the variance of the points along
  gravity gamma (Eq. 3): zero for any plane perpendicular to gamma, at any depth scale.
- L_VP(Omega) = min_k 1/|Omega| sum_i ((X_i - mu)^T u_k)^2 over 8 unit directions u_k every
  45 degrees in the null space of gamma (Eq. 4, the paper's sampled approximation).

With ``SiglSpec.scale_invariant`` each region's term is divided by the region's mean
squared depth, 1/|Omega| sum_i Z_i^2: a dimensionless variance, unchanged when the
region's points are scaled about the camera. Planes perpendicular to gamma (L_HP) or in
N(gamma) (L_VP) still give 0. In m^2 (the paper's literal form) a pixel's gradient with
respect to its disparity d grows like Z^2 (dZ/dd = -Z/d), so far road pixels dominate
the photometric error's gradient long before the depth is right, and shrinking the scene
lowers the loss; the relative form has neither effect.

Both are quadratic forms of the region's (biased) 3x3 covariance S = 1/|Omega| sum_i
(X_i - mu)(X_i - mu)^T: the variance along a unit n is n^T S n, exactly Eq. 3/4's
expression. So one centred pass per image gives every category at once: masks are
disjoint (one id per pixel), each pixel is centred by its own region's mean (a gather),
and per-category sums are one einsum over a one-hot (B, N, C) weight. No loop over
pixels, images or categories.

Bound of the 8-direction approximation (used by the tests): for an ideal vertical plane
with unit normal n in N(gamma), every point satisfies n^T (X_i - mu) = 0, so with t = gamma
x n the in-plane horizontal direction, a sampled u = cos(phi) n + sin(phi) t gives
u^T S u = sin^2(phi) * t^T S t (the cross term n^T S t is 0). The nearest sample is at
|phi| <= 22.5 degrees (u and -u give the same variance, so the 8 samples are 4 lines 45
degrees apart), hence 0 <= L_VP <= sin^2(22.5 deg) * var_t ~= 0.146 * var_t, where var_t =
t^T S t is the points' variance along the wall; it is 0 when n is a sampled direction.

Direction 0 is the camera x axis made horizontal, e1 = normalise(x - (x.gamma) gamma) (the
camera z axis where gamma is within 25 degrees of x); direction k is cos(k 45deg) e1 +
sin(k 45deg) e2 with e2 = gamma x e1. For a level camera (gamma = +y) e1 = +x, e2 = -z.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from geoprep.train.checks import check_vectors

VOID = 255
"""Mask value of pixels with no category."""
REGIONS = ("window", "category")
"""SIGL forms: the published windows, or the paper's text (one region per category)."""
VP_DIRECTIONS = 8
"""Directions sampled in N(gamma) for L_VP, every 360/8 = 45 degrees (the paper's choice)."""
_COS_SIN = torch.tensor([[1.0, 0.0], [math.sqrt(0.5), math.sqrt(0.5)], [0.0, 1.0],
                         [-math.sqrt(0.5), math.sqrt(0.5)], [-1.0, 0.0],
                         [-math.sqrt(0.5), -math.sqrt(0.5)], [0.0, -1.0],
                         [math.sqrt(0.5), -math.sqrt(0.5)]])
"""(8, 2) exact (cos, sin) of k * 45 degrees (exact zeros, unlike torch.cos(pi / 2))."""


@dataclass(frozen=True)
class RegionVariances:
    """Per image and category, the losses before reduction over the batch.

    Attributes:
        hp: (B, C) L_HP of each region (m^2). vp: (B, C) L_VP of each region (m^2).
        depth_sq: (B, C) mean squared camera-z depth of each region (m^2; 0 if empty).
        counts: (B, C) pixels |Omega| in each region. valid: (B, C) bool, regions with at
        least ``min_pixels`` pixels; hp and vp are 0 where not valid.
    """

    hp: torch.Tensor
    vp: torch.Tensor
    depth_sq: torch.Tensor
    counts: torch.Tensor
    valid: torch.Tensor


def horizontal_basis(gravity: torch.Tensor) -> torch.Tensor:
    """Orthonormal basis (e1, e2) of the null space of gravity (see the module docstring).

    Shape:
        gravity: (B, 3) camera frame, any non-zero norm -> (B, 2, 3) unit rows, each
        orthogonal to gamma, e2 = gamma x e1.
    """
    check_vectors(gravity, "gravity")
    gamma = F.normalize(gravity, dim=1)
    x_axis = gamma.new_tensor([1.0, 0.0, 0.0]).expand_as(gamma)
    z_axis = gamma.new_tensor([0.0, 0.0, 1.0]).expand_as(gamma)
    ref = torch.where(gamma[:, :1].abs() > 0.9, z_axis, x_axis)
    e1 = F.normalize(ref - (ref * gamma).sum(1, keepdim=True) * gamma, dim=1)
    e2 = torch.linalg.cross(gamma, e1, dim=1)
    return torch.stack([e1, e2], dim=1)


def vp_directions(gravity: torch.Tensor) -> torch.Tensor:
    """The 8 unit directions u_k of L_VP, k * 45 degrees from e1 towards e2.

    Shape:
        gravity: (B, 3) -> (B, 8, 3).
    """
    basis = horizontal_basis(gravity)
    return _COS_SIN.to(basis)[None] @ basis


def region_variances(points: torch.Tensor, labels: torch.Tensor, gravity: torch.Tensor,
                     categories: Sequence[int], min_pixels: int) -> RegionVariances:
    """L_HP and L_VP (Eqs. 3-4) of every (image, category) region.

    Args:
        points: back-projected points X (Eq. 1), camera frame, metres.
        labels: category id per pixel (``VOID`` = 255 or any id not in ``categories``
            belongs to no region).
        gravity: gamma in the camera frame (normalised here).
        categories: the C category ids, distinct.
        min_pixels: regions with fewer pixels are skipped (0, not NaN).

    Shape:
        points: (B, 3, N); labels: (B, N) integer; gravity: (B, 3) -> fields (B, C).
    """
    batch = points.shape[0]
    if points.ndim != 3 or points.shape[1] != 3 or not points.is_floating_point():
        raise ValueError(f"points must be floating (B, 3, N), got {tuple(points.shape)} {points.dtype}")
    if labels.shape != (batch, points.shape[2]) or labels.is_floating_point():
        raise ValueError(f"labels must be integer (B, N) = {(batch, points.shape[2])}, got "
                         f"{tuple(labels.shape)} {labels.dtype}")
    check_vectors(gravity, "gravity", batch)
    cats = list(categories)
    if len(set(cats)) != len(cats) or not all(0 <= c < VOID for c in cats):
        raise ValueError(f"categories must be distinct ids in 0..254, got {cats}")
    if min_pixels < 1:
        raise ValueError(f"min_pixels must be >= 1, got {min_pixels}")
    count = len(cats)
    lut = torch.full((256,), count, dtype=torch.long, device=labels.device)
    lut[torch.tensor(cats, dtype=torch.long, device=labels.device)] = torch.arange(count, device=labels.device)
    slot = lut[labels.long().clamp(0, 255)]  # (B, N), count = no region
    weight = F.one_hot(slot, count + 1)[..., :count].to(points.dtype)  # (B, N, C)
    counts = weight.sum(1)  # (B, C)
    denom = counts.clamp(min=1)
    mean = torch.einsum("bnc,bdn->bcd", weight, points) / denom[..., None]  # (B, C, 3)
    padded = torch.cat([mean, mean.new_zeros(batch, 1, 3)], dim=1)
    own_mean = torch.gather(padded, 1, slot[..., None].expand(-1, -1, 3))  # (B, N, 3)
    centred = points - own_mean.transpose(1, 2)  # (B, 3, N), 0-weight pixels: centred by 0

    gamma = F.normalize(gravity, dim=1)
    along = torch.einsum("bd,bdn->bn", gamma, centred)
    hp = torch.einsum("bnc,bn->bc", weight, along * along) / denom
    plane = torch.einsum("bkd,bdn->bkn", horizontal_basis(gravity), centred)  # (B, 2, N)
    second = torch.einsum("bnc,bkn,bln->bckl", weight, plane, plane) / denom[..., None, None]
    cs = _COS_SIN.to(points)
    per_direction = torch.einsum("kp,bcpq,kq->bck", cs, second, cs)  # (B, C, 8) u_k^T S u_k
    vp = per_direction.min(dim=2).values

    depth_sq = torch.einsum("bnc,bn->bc", weight, points[:, 2] * points[:, 2]) / denom

    valid = counts >= min_pixels
    zero = hp.new_zeros(())
    return RegionVariances(hp=torch.where(valid, hp, zero), vp=torch.where(valid, vp, zero),
                           depth_sq=depth_sq, counts=counts, valid=valid)


@dataclass(frozen=True)
class SiglSpec:
    """Which categories get which loss, and how much.

    Attributes:
        horizontal: category ids regularised by L_HP (e.g. flat = 0).
        vertical: category ids regularised by L_VP (e.g. vehicle = 2, construction = 3).
        weights: per category id, the weight of its term (missing ids weigh 1).
        min_pixels: smallest region (pixels at the map's resolution) that is used.
        scale_invariant: divide each region's term by its mean squared depth (see the
            module docstring); False keeps the paper's m^2.
        region: ``category`` (this module: one variance per category region, Eqs. 3-4)
            or ``window`` (the published std ratios in windows, :mod:`geoprep.train.sigl_window`).
        window, stride: the window form's window size and stride (pixels at each scale).
    """

    horizontal: tuple[int, ...]
    vertical: tuple[int, ...]
    weights: dict[int, float]
    min_pixels: int
    scale_invariant: bool = False
    region: str = "category"
    window: int = 8
    stride: int = 4

    def __post_init__(self) -> None:
        both = set(self.horizontal) & set(self.vertical)
        if both:
            raise ValueError(f"categories {sorted(both)} cannot be both horizontal and vertical")
        if not self.horizontal and not self.vertical:
            raise ValueError("SIGL needs at least one category")
        if self.region not in REGIONS:
            raise ValueError(f"SIGL region must be one of {', '.join(REGIONS)}, got {self.region!r}")
        if self.window < 2 or self.stride < 1:
            raise ValueError(f"SIGL window must be >= 2 and stride >= 1, got {self.window}, {self.stride}")

    @property
    def categories(self) -> tuple[int, ...]:
        return self.horizontal + self.vertical


def sigl_terms(points: torch.Tensor, labels: torch.Tensor, gravity: torch.Tensor,
               spec: SiglSpec) -> dict[int, torch.Tensor]:
    """Each category's SIGL term, averaged over the batch (skipped regions count 0).

    A horizontal category's term is mean_b L_HP, a vertical one's mean_b L_VP, unweighted
    (weights apply in :func:`weighted_sigl`), so each can be logged on its own; divided by
    the region's mean squared depth where ``spec.scale_invariant``.

    Shape:
        points: (B, 3, N); labels: (B, N); gravity: (B, 3) -> {category id: () m^2, or
        dimensionless when scale-invariant}.
    """
    var = region_variances(points, labels, gravity, spec.categories, spec.min_pixels)
    n_h = len(spec.horizontal)
    per_region = torch.cat([var.hp[:, :n_h], var.vp[:, n_h:]], dim=1)  # (B, C)
    if spec.scale_invariant:
        per_region = per_region / var.depth_sq.clamp(min=1e-6)
    means = per_region.mean(0)
    return {c: means[i] for i, c in enumerate(spec.categories)}


def weighted_sigl(terms: dict[int, torch.Tensor], spec: SiglSpec) -> torch.Tensor:
    """sum_c weight_c * term_c.

    Shape:
        terms: {category id: ()} -> ().
    """
    return sum(spec.weights.get(c, 1.0) * t for c, t in terms.items())
