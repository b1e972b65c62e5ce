"""The training objective: view synthesis, regularisers and SIGL at every output scale.

Per scale s (disparity (B, O, H/2^s, W/2^s)):
- photometric: the disparity upsampled (bilinear) to the input size (monodepth2), then
  stereo: appearance error of this view synthesised from the other and of the other from
  this one (Eq. 6 and its symmetric term); mono: per-pixel minimum reprojection of the
  previous and next frames through depth, K and the OXTS poses, auto-masked (Eq. 8).
- lr (stereo): left-right consistency (Eq. 7) at the input size.
- smoothness: edge-aware, on mean-normalised disparity at the scale's size, weight / 2^s.
- SIGL: points back-projected at the scale's size with the camera's K scaled to it (Eq.
  1). ``SiglSpec.region``:
  - ``window`` (published form, :mod:`geoprep.train.sigl_window`): std ratios in K x K
    windows of the full-resolution map of each scale, the mask taken at the window grid;
    scale s weighs 0.5^s (summed, as published), the terms are dimensionless.
  - ``category`` (the paper's text, :mod:`geoprep.train.sigl`): the mask downsampled
    nearest; regions below ``min_pixels / 4^s`` pixels (at least 3) are skipped. Depth is
    clamped at ``sigl_max_depth`` (80 m, the evaluation cap) for this form only: in m^2
    a disparity collapsing towards ``min_disp`` early in training (300 m) would otherwise
    blow the variances up by orders of magnitude. ``SiglSpec.scale_invariant`` (the
    trainer's default) divides each region's term by its mean squared depth instead.
    Averaged over the scales like every other term.
The logged ``sigl/<id>`` terms are means over scales in both forms. ``total = photometric
+ w_lr lr + w_s smoothness + w_sigl sum_s a_s sum_c w_c SIGL_c(s)``, a_s = 1/4 (category)
or 0.5^s (window); the other terms are averaged over the 4 scales.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F

from geoprep.train.camera import backproject, disparity_to_depth, scale_intrinsics
from geoprep.train.photometric import appearance_error, min_reprojection_error
from geoprep.train.regularizers import edge_aware_smoothness, left_right_consistency
from geoprep.train.sigl import SiglSpec, sigl_terms, weighted_sigl
from geoprep.train.sigl_window import window_terms
from geoprep.train.warp import from_other_view, reproject


@dataclass(frozen=True)
class LossWeights:
    """lr: left-right consistency (Godard et al.: 1); smoothness: edge-aware smoothness of
    mean-normalised disparity (monodepth2: 1e-3); sigl: SIGL's overall weight (its terms
    are dimensionless when scale-invariant, else m^2; per-category weights are in :class:`SiglSpec`); sigl_max_depth: depth clamp
    (m) of the points SIGL sees; photometric_at_scale: view synthesis at each output's own
    size (Godard et al. 2017) instead of at the input size (monodepth2)."""

    lr: float = 1.0
    smoothness: float = 1e-3
    sigl: float = 0.01
    sigl_max_depth: float = 80.0
    photometric_at_scale: bool = False


def _resize(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    return x if tuple(x.shape[-2:]) == size else F.interpolate(x, size=size, mode="bilinear", align_corners=False)


def _area(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    return F.interpolate(x, size=size, mode="area")


def _downsample_labels(mask: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(B, H, W) uint8 -> (B, h * w) long, nearest."""
    if tuple(mask.shape[-2:]) != size:
        mask = F.interpolate(mask[:, None].float(), size=size, mode="nearest")[:, 0]
    return mask.reshape(mask.shape[0], -1).long()


def sigl_at_scale(disparity: torch.Tensor, batch: dict[str, torch.Tensor], spec: SiglSpec,
                  scale: int, max_depth: float) -> dict[int, torch.Tensor]:
    """SIGL terms of one scale's disparity of the input view (see the module docstring).

    Shape:
        disparity: (B, 1, h, w); batch: ``image`` (B, 3, H, W), ``K`` (B, 3, 3) for (H, W),
        ``baseline_m`` (B,), ``gravity_cam`` (B, 3), ``mask`` (B, H, W) -> {category: ()}.
    """
    size = tuple(disparity.shape[-2:])
    K = scale_intrinsics(batch["K"], tuple(batch["image"].shape[-2:]), size)
    depth = disparity_to_depth(disparity, K, batch["baseline_m"])
    if spec.region == "window":
        points = backproject(depth, K).reshape(depth.shape[0], 3, *size)
        labels = _downsample_labels(batch["mask"], size).reshape(depth.shape[0], *size)
        return window_terms(points, labels, batch["gravity_cam"], spec.horizontal, spec.vertical,
                            spec.window, spec.stride)
    points = backproject(depth.clamp(max=max_depth), K)
    labels = _downsample_labels(batch["mask"], size)
    min_pixels = max(3, round(spec.min_pixels / 4**scale))
    scaled = replace(spec, min_pixels=min_pixels)
    return sigl_terms(points, labels, batch["gravity_cam"], scaled)


def scale_weight(spec: SiglSpec, scale: int, scales: int) -> float:
    """SIGL's weight at ``scale``: 0.5^s for the window form (published), 1/scales (a mean,
    like the other terms) for the category form."""
    return 0.5 ** scale if spec.region == "window" else 1.0 / scales


def _view_synthesis(disparity: torch.Tensor, batch: dict[str, torch.Tensor], mono: bool,
                    at_scale: bool) -> dict[str, torch.Tensor]:
    """Photometric (and, for stereo, LR) terms of one scale's disparity: upsampled to the
    input (monodepth2), or with the images area-downsampled to the disparity's size
    (``at_scale``, Godard et al. 2017: a coarse scale sees a large disparity error as a
    small shift, so its photometric gradient reaches further)."""
    image, K = batch["image"], batch["K"]
    size = tuple(image.shape[-2:])
    if at_scale and tuple(disparity.shape[-2:]) != size:
        scaled = tuple(disparity.shape[-2:])
        K = scale_intrinsics(K, size, scaled)
        batch = {k: _area(v, scaled) if k.startswith("image") else v for k, v in batch.items()}
        image, up = batch["image"], disparity
    else:
        up = _resize(disparity, size)
    if mono:
        depth = disparity_to_depth(up, K, batch["baseline_m"])
        sources = [batch["image_prev"], batch["image_next"]]
        warped = [reproject(src, depth, K, batch[key])
                  for src, key in zip(sources, ("T_prev_cur", "T_next_cur"))]
        error, mask = min_reprojection_error(image, warped, sources)
        return {"photometric": error.mean(), "automask": mask.float().mean().detach()}
    other, side = batch["image_stereo"], batch["stereo_side"]
    here, there = up[:, :1], up[:, 1:]
    photometric = (appearance_error(from_other_view(other, here, side), image).mean()
                   + appearance_error(from_other_view(image, there, -side), other).mean())
    return {"photometric": photometric, "lr_consistency": left_right_consistency(here, there, side)}


def objective(disparities: list[torch.Tensor], batch: dict[str, torch.Tensor], weights: LossWeights,
              spec: SiglSpec | None) -> dict[str, torch.Tensor]:
    """All loss terms and their weighted total, averaged over scales.

    Args:
        disparities: the model's outputs, finest first; 2 channels (this view, the other)
            selects stereo, 1 selects mono.
        batch: see :mod:`geoprep.train.batch` (stereo needs ``image_stereo`` and
            ``stereo_side``; mono ``image_prev``, ``image_next``, ``T_prev_cur``, ``T_next_cur``).
        spec: SIGL categories and weights, or None for no SIGL.

    Returns:
        {"total", "photometric", "smoothness", ["lr_consistency"], ["automask"], ["sigl", "sigl/<id>"...]}
        scalars; only ``total`` is meant for backward. (The trainer logs ``sigl/<id>`` by
        its category's name, e.g. ``sigl/flat``.)
    """
    mono = disparities[0].shape[1] == 1
    sums: dict[str, torch.Tensor] = {}
    for s, disp in enumerate(disparities):
        terms = _view_synthesis(disp, batch, mono, weights.photometric_at_scale)
        size = tuple(disp.shape[-2:])
        smooth = edge_aware_smoothness(disp[:, :1], _resize(batch["image"], size))
        if not mono:
            smooth = smooth + edge_aware_smoothness(disp[:, 1:], _resize(batch["image_stereo"], size))
        terms["smoothness"] = smooth / 2**s
        if spec is not None:
            per_category = sigl_at_scale(disp[:, :1], batch, spec, s, weights.sigl_max_depth)
            terms.update({f"sigl/{c}": t.detach() for c, t in per_category.items()})
            sigl = weighted_sigl(per_category, spec) * scale_weight(spec, s, len(disparities))
            sums["sigl"] = sums.get("sigl", 0.0) + sigl
        for k, v in terms.items():
            sums[k] = sums.get(k, 0.0) + v / len(disparities)
    total = sums["photometric"] + weights.smoothness * sums["smoothness"]
    if not mono:
        total = total + weights.lr * sums["lr_consistency"]
    if spec is not None:
        total = total + weights.sigl * sums["sigl"]
    return {"total": total, **sums}
