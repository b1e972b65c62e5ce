"""Robust plane fitting (RANSAC + least-squares refinement), fully vectorised."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Plane:
    """A plane ``normal . x + offset = 0`` fitted to points.

    Attributes:
        normal: (3,) unit normal, in the frame of the fitted points.
        offset: signed offset (m).
        inliers: (N,) bool mask of the points within the threshold.
        rms: root-mean-square distance of the inliers to the plane (m).
    """

    normal: np.ndarray
    offset: float
    inliers: np.ndarray
    rms: float


def _least_squares(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Total-least-squares plane through (N, 3) points: (unit normal, offset)."""
    centroid = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - centroid, full_matrices=False)
    normal = vt[-1]
    return normal, -float(normal @ centroid)


def fit_plane_ransac(points: np.ndarray, threshold: float = 0.05, hypotheses: int = 256,
                     refinements: int = 3, score_points: int = 4096, seed: int = 0) -> Plane:
    """Fit the dominant plane of ``points`` robustly.

    Scores ``hypotheses`` random 3-point planes at once on a random subset of at most
    ``score_points`` points (an (S, H) distance matrix), keeps the one with most points
    within ``threshold``, then alternates inlier selection on all points and
    total-least-squares refinement. Deterministic for a given ``seed``.

    Shape: (N, 3) points (N >= 3) in any metric frame.

    Raises:
        ValueError: fewer than 3 points or no non-degenerate sample.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    if points.shape[0] < 3:
        raise ValueError(f"need at least 3 points to fit a plane, got {points.shape[0]}")
    rng = np.random.default_rng(seed)
    sample = points[rng.integers(0, points.shape[0], size=(hypotheses, 3))]
    normals = np.cross(sample[:, 1] - sample[:, 0], sample[:, 2] - sample[:, 0])
    norms = np.linalg.norm(normals, axis=1)
    valid = norms > 1e-9
    if not valid.any():
        raise ValueError("all plane samples are degenerate (collinear points)")
    normals = normals[valid] / norms[valid, None]
    offsets = -np.einsum("hk,hk->h", normals, sample[valid, 0])
    subset = points[rng.permutation(points.shape[0])[:score_points]]
    scores = (np.abs(subset @ normals.T + offsets) < threshold).sum(axis=0)
    best = int(np.argmax(scores))
    normal, offset = normals[best], float(offsets[best])
    inliers = np.abs(points @ normal + offset) < threshold
    for _ in range(refinements):
        if inliers.sum() < 3:
            break
        normal, offset = _least_squares(points[inliers])
        inliers = np.abs(points @ normal + offset) < threshold
    residual = points[inliers] @ normal + offset
    rms = float(np.sqrt(np.mean(residual ** 2))) if residual.size else float("nan")
    return Plane(normal=normal, offset=offset, inliers=inliers, rms=rms)
