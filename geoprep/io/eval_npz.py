"""Evaluation ground truth of a split as one ``.npz``: geoprep's pickle-free format and
monodepth2's ``gt_depths.npz``.

- ``geoprep``: keys ``samples`` ((N,) unicode split lines) and ``depth_00000`` ... one
  float32 (H, W) map per sample, native size; loads with ``allow_pickle=False``.
- ``monodepth2`` (what its ``export_gt_depth.py`` writes): key ``data``, an (N,) object
  array of float32 (H, W) maps in split order. Object arrays are pickled, so geoprep
  writes this format on request and never reads it back (a ``data`` key holding a plain
  (N, H, W) float array, which needs no pickle, is read).
"""

from __future__ import annotations

import zlib
from pathlib import Path
from zipfile import BadZipFile

import numpy as np

from geoprep.errors import GeoprepError
from geoprep.io.atomic import atomic_path

EVAL_FORMATS = ("geoprep", "monodepth2")
"""``--eval-format`` choices of :func:`write_eval_npz`."""
MONODEPTH2_PICKLED = ("a monodepth2 gt_depths.npz (a pickled object array), which geoprep "
                      "does not load; write the same maps in geoprep's format with `geoprep "
                      "depth --legacy-eigen --export-eval SPLIT OUT.npz`, or point "
                      "--ground-truth at a KITTI data_depth_annotated tree")


def check_eval_format(fmt: str) -> None:
    """Raise ValueError unless ``fmt`` is one of :data:`EVAL_FORMATS`."""
    if fmt not in EVAL_FORMATS:
        raise ValueError(f"unknown eval format {fmt!r}; choose one of {', '.join(EVAL_FORMATS)}")


def write_eval_npz(out: Path, samples: list[str], maps: list[np.ndarray], fmt: str = "geoprep"
                   ) -> None:
    """Write ``maps`` (float32 (H, W) each, one per split line ``samples``) atomically."""
    check_eval_format(fmt)
    with atomic_path(out) as tmp:
        with open(tmp, "wb") as f:
            if fmt == "monodepth2":
                data = np.empty(len(maps), dtype=object)
                for i, depth in enumerate(maps):  # (N,) of maps, whatever their sizes
                    data[i] = depth.astype(np.float32)
                np.savez_compressed(f, data=data)  # pickled object array: this format's contract
            else:
                np.savez_compressed(f, samples=np.array(samples), **{
                    f"depth_{i:05d}": d.astype(np.float32) for i, d in enumerate(maps)})


def read_eval_npz(path: Path) -> tuple[list[str] | None, list[np.ndarray]]:
    """The split lines (None for monodepth2's ``data``, which has none) and the maps.

    Raises:
        GeoprepError: not an npz, neither format, a pickled monodepth2 file, or a map
            that is not one (:func:`_checked_map`).
    """
    try:
        with np.load(path, allow_pickle=False) as data:
            keys = set(data.files)
            if "samples" in keys:
                samples = [str(s) for s in data["samples"]]
                names = [f"depth_{i:05d}" for i in range(len(samples))]
                return samples, [_checked_map(data[k], k, path) for k in names]
            if "data" in keys:
                stack = data["data"]
                if stack.ndim != 3:
                    raise GeoprepError(f"key 'data' must hold (N, H, W) maps, got {stack.shape}",
                                       path)
                return None, [_checked_map(m, f"data[{i}]", path).astype(np.float32)
                              for i, m in enumerate(stack)]
    except FileNotFoundError:
        raise GeoprepError("ground-truth npz missing", path) from None
    except KeyError as exc:
        raise GeoprepError(f"geoprep ground-truth npz without {exc.args[0]}", path) from None
    except ValueError as exc:
        if "allow_pickle" in str(exc):
            raise GeoprepError(f"this is {MONODEPTH2_PICKLED}", path) from None
        raise GeoprepError(f"not a ground-truth npz ({exc})", path) from None
    except (BadZipFile, OSError, EOFError, zlib.error) as exc:  # EOFError: an empty file
        raise GeoprepError(f"not an npz file ({exc or 'empty'})", path) from None
    raise GeoprepError("neither geoprep's ground truth (key 'samples') nor monodepth2's (key "
                       f"'data'): keys {sorted(keys)}", path)


def _checked_map(depth: np.ndarray, key: str, path: Path) -> np.ndarray:
    """``depth`` if it is an (H, W) map of metres (0 = none): floating point, finite, >= 0.

    Raises:
        GeoprepError: naming ``path`` and ``key``: another rank, an integer or other
            dtype (integers are likely KITTI's PNG units, depth * 256), NaN/inf or a
            negative depth (which the protocol's masks would drop silently).
    """
    if depth.ndim != 2 or depth.dtype.kind != "f":
        hint = (" (integers: KITTI's PNG units, depth * 256? the npz holds float metres)"
                if depth.dtype.kind in "iu" else "")
        raise GeoprepError(f"{key!r} must be an (H, W) float depth map in metres, got "
                           f"{depth.dtype} with shape {depth.shape}{hint}", path)
    bad = int((~np.isfinite(depth) | (depth < 0)).sum())
    if bad:
        raise GeoprepError(f"{key!r} holds {bad} NaN, infinite or negative depth(s)", path)
    return depth
