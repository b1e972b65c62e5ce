"""KITTI's annotated depth (``data_depth_annotated``, the Eigen benchmark split's
"improved" ground truth): ``<root>/<train|val>/<drive>/proj_depth/groundtruth/image_0X/
<frame>.png``, uint16 depth * 256, 0 = none."""

from __future__ import annotations

from pathlib import Path

from geoprep.kitti.splits import Sample

ANNOTATED_SUBSETS = ("train", "val")
"""The subsets of ``data_depth_annotated``; a root may also be one of them itself."""


def annotated_depth_path(root: Path, sample: Sample) -> Path | None:
    """The annotated map of ``sample`` under ``root`` (the tree, or its train/ or val/),
    or None if there is none."""
    tail = Path(sample.drive, "proj_depth", "groundtruth", f"image_0{sample.camera}",
                f"{sample.frame:010d}.png")
    for base in (root / s for s in ANNOTATED_SUBSETS):
        if (base / tail).is_file():
            return base / tail
    return root / tail if (root / tail).is_file() else None


def expected_annotated_path(root: Path, sample: Sample) -> Path:
    """Where a missing annotated map of ``sample`` was looked for (for messages)."""
    return root / "{train,val}" / sample.drive / "proj_depth" / "groundtruth" / \
        f"image_0{sample.camera}" / f"{sample.frame:010d}.png"
