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
from geoprep.kitti.splits import read_split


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
    except OSError as exc:
        raise GeoprepError(f"not an .npy array ({exc})", path) from None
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


def ground_truth_maps(ground_truth: Path, split_file: Path | None
                      ) -> tuple[list[str | None], list[np.ndarray]]:
    """The split's lines (None where unnamed) and their ground-truth maps, in order.

    Raises:
        GeoprepError: a split line without ground truth (names the split file and line),
            no split for a tree, a bad npz.
    """
    samples = read_split(split_file) if split_file is not None else None
    if ground_truth.is_dir():
        if samples is None:
            raise GeoprepError("--split-file is needed with a ground-truth tree (which lines, "
                               "in which order)", ground_truth)
        maps = []
        for sample, line in zip(samples, _line_numbers(split_file)):
            path = annotated_depth_path(ground_truth, sample)
            if path is None:
                raise GeoprepError(f"no ground truth for {sample.line()!r}: expected "
                                   f"{expected_annotated_path(ground_truth, sample)}",
                                   split_file, line)
            maps.append(read_depth_png(path))
        return [s.line() for s in samples], maps
    names, maps = read_eval_npz(ground_truth)
    if samples is None:
        return list(names) if names is not None else [None] * len(maps), maps
    if names is None:
        if len(maps) != len(samples):
            raise GeoprepError(f"{ground_truth} holds {len(maps)} maps, the split has "
                               f"{len(samples)} lines", split_file)
        return [s.line() for s in samples], maps
    by_name = dict(zip(names, maps))
    out = []
    for sample, line in zip(samples, _line_numbers(split_file)):
        if sample.line() not in by_name:
            raise GeoprepError(f"no ground truth for {sample.line()!r} in {ground_truth}",
                               split_file, line)
        out.append(by_name[sample.line()])
    return [s.line() for s in samples], out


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
    names, gts = ground_truth_maps(ground_truth, split_file)
    if preds.shape[0] != len(gts):
        raise GeoprepError(f"holds {preds.shape[0]} predictions, the split has {len(gts)} lines "
                           f"({split_file or ground_truth})", predictions)
    scaling = pred_scale is None if median_scaling is None else median_scaling
    scale = 1.0 if pred_scale is None else float(pred_scale)
    options = {cap: EvalOptions(cap=cap, crop=crop, median_scaling=scaling) for cap in caps}
    per_cap: dict[float, list] = {cap: [] for cap in caps}
    for i, (gt, name) in enumerate(tqdm(list(zip(gts, names)), desc="evaluate", disable=not progress)):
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
