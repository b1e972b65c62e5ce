"""The horizon implied by gravity: the image of the plane through the camera centre
perpendicular to gravity, ``l = K^-T gamma`` (pixels x with ``x . l = 0``)."""

from __future__ import annotations

import numpy as np


def horizon_line(K: np.ndarray, gravity_cam: np.ndarray) -> np.ndarray:
    """Homogeneous image line ``(a, b, c)`` with ``a u + b v + c = 0``, unit ``(a, b)``
    (the line at infinity, ``(0, 0, 1)``, when gravity is along the optical axis).

    Shape: (3, 3) intrinsics, (3,) gravity in that camera's frame -> (3,).
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be (3, 3), got {K.shape}")
    line = np.linalg.solve(K.T, np.asarray(gravity_cam, dtype=np.float64))
    scale = np.hypot(line[0], line[1])
    return line / (scale if scale > 1e-12 else np.linalg.norm(line))


def line_in_image(line: np.ndarray, width: int, height: int
                  ) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """The segment of ``line`` inside the image ``[0, width-1] x [0, height-1]``.

    Returns:
        Two (u, v) end points, or None when the line misses the image.
    """
    a, b, c = line
    w, h = width - 1, height - 1
    candidates = []
    if abs(b) > 1e-12:
        candidates += [(0.0, -c / b), (w, -(c + a * w) / b)]
    if abs(a) > 1e-12:
        candidates += [(-c / a, 0.0), (-(c + b * h) / a, h)]
    inside = sorted({(round(u, 9), round(v, 9)) for u, v in candidates
                     if -1e-9 <= u <= w + 1e-9 and -1e-9 <= v <= h + 1e-9})
    if len(inside) < 2:
        return None
    return inside[0], inside[-1]
