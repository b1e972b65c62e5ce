"""``geoprep evaluate --predictions P.npy --ground-truth GT``: predictions made elsewhere
(monodepth2's ``--save_pred_disps``, any (N, h, w) array in split order) scored with the
protocol of :mod:`geoprep.evaluate.protocol`, against KITTI's annotated depth tree or an
evaluation npz (:mod:`geoprep.io.eval_npz`). Needs no torch.

Writes ``eval.json`` with the same ``caps`` section as the evaluation of a run.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from geoprep.errors import GeoprepError
from geoprep.evaluate.predictions import prediction_depth, prediction_problem
from geoprep.evaluate.protocol import EvalOptions, EvalResult, aggregate, evaluate_image
from geoprep.evaluate.table import format_table
from geoprep.io.atomic import atomic_write_text
from geoprep.io.depth_png import read_depth_png
from geoprep.io.eval_npz import read_eval_npz
from geoprep.kitti.annotated import annotated_depth_path, expected_annotated_path
from geoprep.kitti.splits import Sample, read_split


@dataclass(frozen=True)
class PredictionsSummary:
    """results: cap -> EvalResult; table: the printed tables; eval_json: its path;
    scales: per-image median-scaling ratios (empty without median scaling)."""

    results: dict[float, EvalResult]
    table: str
    eval_json: Path
    scales: list[float]

    def lines(self) -> list[str]:
        lines = [self.table]
        if self.scales:
            med = float(np.median(self.scales))
            lines.append(f"scaling ratios: median {med:.3f}, std {np.std(np.array(self.scales) / med):.3f}")
        return lines + [f"eval: {self.eval_json}"]


def load_predictions(path: Path) -> np.ndarray:
    """(N, h, w) predictions of a ``.npy`` file (memory-mapped; (N, 1, h, w) squeezed).

    Raises:
        GeoprepError: missing, not an npy, pickled, or of another shape.
    """
    try:
        preds = np.load(path, mmap_mode="r", allow_pickle=False)
    except FileNotFoundError:
        raise GeoprepError("predictions file missing", path) from None
    except ValueError as exc:
        reason = ("holds pickled objects, which geoprep never loads; save a numeric array "
                  "with np.save") if "allow_pickle" in str(exc) else f"not an .npy array ({exc})"
        raise GeoprepError(reason, path) from None
    except (OSError, EOFError) as exc:  # EOFError: an empty file
        raise GeoprepError(f"not an .npy array ({exc or 'empty'})", path) from None
    if not isinstance(preds, np.ndarray) or preds.dtype.kind not in "fiu":
        raise GeoprepError("expected a numeric .npy array of predictions", path)
    if preds.ndim == 4 and preds.shape[1] == 1:
        preds = preds[:, 0]
    if preds.ndim != 3:
        raise GeoprepError(f"expected an (N, h, w) array, one map per split line, got shape "
                           f"{preds.shape}", path)
    return preds


def _line_numbers(split_file: Path) -> list[int]:
    """1-based numbers of the non-blank lines of a split file (the samples' lines)."""
    text = split_file.read_text(encoding="utf-8")
    return [i for i, line in enumerate(text.splitlines(), 1) if line.split()]


class GroundTruthSource:
    """Ground-truth maps by split line: a KITTI annotated tree or an evaluation npz.

    Raises:
        GeoprepError: a bad npz (on construction).
    """

    def __init__(self, path: Path):
        self.path = Path(path)
        self.names: list[str] | None = None
        self.maps: list[np.ndarray] = []
        if not self.path.is_dir():
            self.names, self.maps = read_eval_npz(self.path)
        self._by_name = dict(zip(self.names or (), self.maps))

    @property
    def is_tree(self) -> bool:
        return self.path.is_dir()

    def find(self, sample: Sample) -> Path | np.ndarray | None:
        """Where the map of ``sample`` is (a PNG of the tree, read by :func:`load`), the
        map itself (an npz), or None if absent."""
        if self.is_tree:
            return annotated_depth_path(self.path, sample)
        return self._by_name.get(sample.line())

    def get(self, sample: Sample) -> np.ndarray | None:
        """The (H, W) float32 map of ``sample`` (metres, 0 = none), or None if absent."""
        found = self.find(sample)
        return None if found is None else load(found)

    def missing(self, sample: Sample) -> str:
        """Why ``sample`` has no map here (for messages)."""
        where = (expected_annotated_path(self.path, sample) if self.is_tree
                 else "its samples" if self.names is not None else "(no sample names)")
        return f"no ground truth for {sample.line()!r} in {self.path}: expected {where}"


def load(found: Path | np.ndarray) -> np.ndarray:
    """A map found by :meth:`GroundTruthSource.find`, read if it is a PNG."""
    return read_depth_png(found) if isinstance(found, Path) else found


def ground_truth_maps(ground_truth: Path, split_file: Path | None
                      ) -> tuple[list[str | None], list[Path | np.ndarray]]:
    """The split's lines (None where unnamed) and their ground-truth maps in order (a
    tree's as PNG paths, all checked to exist, read one at a time by :func:`load`).

    Raises:
        GeoprepError: a split line without ground truth (names the split file and line),
            no split for a tree, a bad npz.
    """
    source = GroundTruthSource(ground_truth)
    if split_file is None:
        if source.is_tree:
            raise GeoprepError("--split-file is needed with a ground-truth tree (which lines, "
                               "in which order)", ground_truth)
        return list(source.names) if source.names is not None else [None] * len(source.maps), \
            source.maps
    samples = read_split(split_file)
    if not source.is_tree and source.names is None:  # monodepth2's unnamed, ordered maps
        if len(source.maps) != len(samples):
            raise GeoprepError(f"{ground_truth} holds {len(source.maps)} maps, the split has "
                               f"{len(samples)} lines", split_file)
        return [s.line() for s in samples], source.maps
    maps = []
    for sample, line in zip(samples, _line_numbers(split_file)):
        found = source.find(sample)
        if found is None:
            raise GeoprepError(source.missing(sample), split_file, line)
        maps.append(found)
    return [s.line() for s in samples], maps


def batch_ground_truth(source: GroundTruthSource, batch: dict) -> list[np.ndarray]:
    """The maps of a decoded shard batch's samples (its ``date``, ``drive``, ``frame``,
    ``side``) from ``source``.

    Raises:
        GeoprepError: a sample without ground truth.
    """
    maps = []
    for date, drive, frame, side in zip(batch["date"], batch["drive"], batch["frame"].tolist(),
                                        batch["side"]):
        sample = Sample(date=date, drive=drive, frame=int(frame), side=side)
        depth = source.get(sample)
        if depth is None:
            raise GeoprepError(source.missing(sample) + " (a sample of the shards' split)")
        maps.append(depth)
    return maps


def run_evaluate_predictions(predictions: Path, ground_truth: Path, out: Path,
                             split_file: Path | None = None, kind: str = "disparity",
                             pred_scale: float | None = None, median_scaling: bool | None = None,
                             caps: tuple[float, ...] = (80.0,), crop: str = "garg",
                             progress: bool = True) -> PredictionsSummary:
    """Score ``predictions`` against ``ground_truth`` (module docstring).

    median_scaling None means: on unless ``pred_scale`` is given (monodepth2's mono and
    stereo evaluations). Per image: the prediction resized to the ground truth, depth =
    1 / disparity (``kind``), times ``pred_scale``, then the protocol (crop, caps, median
    scaling, clip to [1e-3, cap]).

    Raises:
        GeoprepError: a bad file, a count that does not match the split, a non-finite or
            non-positive prediction, a split line without ground truth.
    """
    preds = load_predictions(predictions)
    lines = len(read_split(split_file)) if split_file is not None else None
    if lines is not None and preds.shape[0] != lines:
        raise GeoprepError(f"holds {preds.shape[0]} predictions, the split has {lines} lines "
                           f"({split_file})", predictions)
    names, gts = ground_truth_maps(ground_truth, split_file)
    if preds.shape[0] != len(gts):
        raise GeoprepError(f"holds {preds.shape[0]} predictions, the split has {len(gts)} lines "
                           f"({split_file or ground_truth})", predictions)
    scaling = pred_scale is None if median_scaling is None else median_scaling
    scale = 1.0 if pred_scale is None else float(pred_scale)
    options = {cap: EvalOptions(cap=cap, crop=crop, median_scaling=scaling) for cap in caps}
    per_cap: dict[float, list] = {cap: [] for cap in caps}
    for i, (found, name) in enumerate(tqdm(list(zip(gts, names)), desc="evaluate", disable=not progress)):
        gt = load(found)
        pred = np.asarray(preds[i], dtype=np.float64)
        problem = prediction_problem(pred)
        if problem:
            raise GeoprepError(f"prediction {i} ({name or f'map {i}'}) has {problem}", predictions)
        depth = prediction_depth(pred, kind, scale, *gt.shape)
        for cap in caps:
            per_cap[cap].append(evaluate_image(1.0 / depth, gt, options[cap]))
    try:
        results = {cap: aggregate(rows) for cap, rows in per_cap.items()}
    except ValueError as exc:
        raise GeoprepError(str(exc), ground_truth) from exc
    scales = [r.scale for r in per_cap[caps[0]] if r is not None] if scaling else []
    method = predictions.stem
    table = "\n\n".join(format_table([(method, "/", r.metrics)], cap) for cap, r in results.items())
    report = {"predictions": str(predictions), "ground_truth": str(ground_truth),
              "split_file": str(split_file) if split_file else None, "pred_kind": kind,
              "pred_scale": scale, "crop": crop, "median_scaling": scaling,
              "caps": {f"{cap:g}": {**asdict(r), "categories": {}, "category_images": {}}
                       for cap, r in results.items()}}
    atomic_write_text(out, json.dumps(report, indent=2, sort_keys=True) + "\n")
    return PredictionsSummary(results=results, table=table, eval_json=out, scales=scales)
