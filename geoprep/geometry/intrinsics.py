"""Intrinsics of a resized image.

Convention (the projection core's and ``cv2.resize``'s): pixel centres sit at integer
coordinates, pixel (0, 0) spans [-0.5, 0.5]. Resizing W x H to W' x H' maps a
coordinate u to (u + 0.5) * W'/W - 0.5, so fx' = fx * sx and cx' = (cx + 0.5) * sx - 0.5
(likewise fy, cy with sy = H'/H). The plain ``cx * sx`` used by some loaders assumes
pixel corners at integers and is off by (sx - 1) / 2 pixels.
"""

from __future__ import annotations

import numpy as np


def resized_intrinsics(K: np.ndarray, native: tuple[int, int], stored: tuple[int, int]
                       ) -> np.ndarray:
    """K of the image resized from ``native`` (W, H) to ``stored`` (W', H').

    Shape: (3, 3) -> (3, 3) float64.
    """
    sx, sy = stored[0] / native[0], stored[1] / native[1]
    pixel_map = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
    return pixel_map @ np.asarray(K, dtype=np.float64)
