"""Synthetic training samples with known geometry, for the trainer tests: rendered street
scenes (road = flat, walls = construction) seen by a rectified stereo pair moving forward."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.train_scenes import BASELINE, rotation, textured_planes

FLAT, CONSTRUCTION, VOID = 0, 3, 255
STEP_M = 0.8
"""Forward motion between frames (m)."""


def kitti_like_intrinsics(height: int, width: int) -> np.ndarray:
    """(3, 3) K with KITTI's f / w (0.58) and principal point near KITTI's."""
    f = 0.58 * width
    return np.array([[f, 0.0, width / 2 - 0.5], [0.0, f, 0.42 * height], [0.0, 0.0, 1.0]])


def _pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def sample(rng: np.random.Generator, height: int, width: int) -> dict[str, np.ndarray]:
    """One sample in the keys of geoprep.train.batch (numpy, unbatched)."""
    K = kitti_like_intrinsics(height, width)
    planes = [(np.array([0.0, 1.0, 0.0]), rng.uniform(1.4, 1.9)),        # road, y down
              (np.array([-1.0, 0.0, 0.0]), rng.uniform(4.0, 8.0)),       # wall on the left
              (np.array([1.0, 0.0, 0.0]), rng.uniform(4.0, 8.0)),        # wall on the right
              (np.array([0.0, 0.0, 1.0]), rng.uniform(25.0, 45.0))]      # wall ahead
    labels = np.array([FLAT, CONSTRUCTION, CONSTRUCTION, CONSTRUCTION])
    R = rotation([0.0, 1.0, 0.0], rng.uniform(-0.1, 0.1)) @ rotation([0.0, 0.0, 1.0], rng.uniform(-0.03, 0.03))
    t = np.array([rng.uniform(-1.0, 1.0), 0.0, 0.0])
    views = {"image": (R, t), "image_stereo": (R, t + R @ [BASELINE, 0, 0]),
             "image_prev": (R, t - R @ [0, 0, STEP_M]), "image_next": (R, t + R @ [0, 0, STEP_M])}
    out: dict[str, np.ndarray] = {}
    for key, (R_wc, t_wc) in views.items():
        depth, image, which = textured_planes(K, height, width, planes, R_wc=R_wc, t_wc=t_wc)
        out[key] = image.transpose(2, 0, 1).astype(np.float32)
        if key == "image":
            out["depth"] = depth.astype(np.float32)
            out["mask"] = np.where(which >= 0, labels[np.maximum(which, 0)], VOID).astype(np.uint8)
    T_cur = _pose(R, t)
    out["T_prev_cur"] = (np.linalg.inv(_pose(*views["image_prev"])) @ T_cur).astype(np.float32)
    out["T_next_cur"] = (np.linalg.inv(_pose(*views["image_next"])) @ T_cur).astype(np.float32)
    out["K"] = K.astype(np.float32)
    out["baseline_m"] = np.float32(BASELINE)
    out["stereo_side"] = np.float32(1.0)
    out["gravity_cam"] = (R.T @ np.array([0.0, 1.0, 0.0])).astype(np.float32)
    return out


def samples(count: int, height: int = 64, width: int = 128, seed: int = 0) -> dict[str, torch.Tensor]:
    """``count`` samples stacked into tensors (first dimension = sample)."""
    rng = np.random.default_rng(seed)
    rows = [sample(rng, height, width) for _ in range(count)]
    return {k: torch.from_numpy(np.stack([r[k] for r in rows])) for k in rows[0]}


@pytest.fixture(autouse=True)  # import it into a test module to apply it there
def one_thread():
    """One intra-op thread: deterministic timing on a shared 2-core machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
