"""KITTI's five recording days as synthetic rigs: each day's rectified image size and
rectified intrinsics as its ``calib_cam_to_cam.txt`` prints them (``S_rect_02``,
``P_rect_02``), so synthetic drives of several dates mix sizes and calibrations the way
the standard splits do.

Dates outside the table get the 2011_09_26 rig (the reference size every default used
before); each date still gets its own seeded perturbations in :mod:`geoprep.synth.calib`.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Rig:
    """A recording day's rectified colour camera.

    Attributes:
        size: (width, height) of the rectified images (pixels).
        fx, cx, cy: rectified intrinsics at ``size`` (pixels; fy = fx as in KITTI).
    """

    size: tuple[int, int]
    fx: float
    cx: float
    cy: float


KITTI_RIGS: dict[str, Rig] = {
    "2011_09_26": Rig((1242, 375), 721.5377, 609.5593, 172.854),
    "2011_09_28": Rig((1224, 370), 707.0493, 604.0814, 180.5066),
    "2011_09_29": Rig((1238, 374), 718.3351, 600.3891, 181.5122),
    "2011_09_30": Rig((1226, 370), 707.0912, 601.8873, 183.1104),
    "2011_10_03": Rig((1241, 376), 718.856, 607.1928, 185.2157),
}
"""Date folder -> its rig (values of the real KITTI raw calibration files)."""
REFERENCE_DATE = "2011_09_26"


def rig_for(date: str) -> Rig:
    """The rig of ``date`` (``YYYY_MM_DD``); the 2011_09_26 rig for a date KITTI lacks."""
    return KITTI_RIGS.get(date, KITTI_RIGS[REFERENCE_DATE])
