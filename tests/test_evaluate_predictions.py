"""``geoprep evaluate --predictions``: fixed arrays scored against a plain reimplementation of
the protocol (monodepth2's ``evaluate_depth.py`` steps, written here from their
description), and the errors of bad inputs."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from geoprep.cli import app
from geoprep.io.eval_npz import write_eval_npz
from geoprep.stages.evaluate_predictions import run_evaluate_predictions

LINES = ["2011_09_26/2011_09_26_drive_0002_sync 0000000069 l",
         "2011_09_28/2011_09_28_drive_0002_sync 0000000010 r",
         "2011_09_26/2011_09_26_drive_0002_sync 0000000070 l"]
SIZES = [(375, 1242), (370, 1224), (375, 1242)]  # two rigs: per-size crops
CROP_FRACTIONS = {"garg": (0.40810811, 0.99189189, 0.03594771, 0.96405229),
                  "eigen": (0.3324324, 0.91351351, 0.0359477, 0.96405229)}


def _tree(root):
    """An annotated-depth tree of three sparse maps; returns (root, split file, maps)."""
    rng = np.random.default_rng(7)
    maps = []
    for line, (h, w) in zip(LINES, SIZES):
        depth = np.where(rng.random((h, w)) < 0.3, rng.uniform(0.5, 100.0, (h, w)), 0.0)
        units = np.round(depth * 256).astype(np.uint16)
        drive, frame, side = line.split()[0].split("/")[1], line.split()[1], line.split()[2]
        folder = root / "val" / drive / "proj_depth" / "groundtruth" / f"image_0{2 if side == 'l' else 3}"
        folder.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(folder / f"{frame}.png"), units)
        maps.append(units.astype(np.float64) / 256)
    split = root / "split.txt"
    split.write_text("\n".join(LINES) + "\n")
    return root, split, maps


def _predictions(kind):
    rng = np.random.default_rng(3)
    disp = rng.uniform(0.01, 0.5, (3, 96, 320)).astype(np.float32)
    return disp if kind == "disparity" else (1.0 / disp).astype(np.float32)


def reference_metrics(preds, gts, kind, scale, median, cap, crop):
    """Per image: resize to the ground truth (bilinear), depth = 1 / disparity, times
    scale; valid = 1e-3 < gt < cap inside int(fraction * size) crop bounds; times
    median(gt) / median(pred) if median; clip to [1e-3, cap]; the metrics; mean over
    images."""
    rows = []
    for pred, gt in zip(preds, gts):
        h, w = gt.shape
        resized = cv2.resize(pred.astype(np.float64), (w, h), interpolation=cv2.INTER_LINEAR)
        depth = (1.0 / resized if kind == "disparity" else resized) * scale
        top, bottom, left, right = CROP_FRACTIONS[crop]
        inside = np.zeros_like(gt, dtype=bool)
        inside[int(top * h):int(bottom * h), int(left * w):int(right * w)] = True
        valid = (gt > 1e-3) & (gt < cap) & inside
        g, p = gt[valid], depth[valid]
        if median:
            p = p * np.median(g) / np.median(p)
        p = np.clip(p, 1e-3, cap)
        ratio = np.maximum(g / p, p / g)
        rows.append({"abs_rel": np.mean(np.abs(g - p) / g), "sq_rel": np.mean((g - p) ** 2 / g),
                     "rmse": np.sqrt(np.mean((g - p) ** 2)),
                     "rmse_log": np.sqrt(np.mean((np.log(g) - np.log(p)) ** 2)),
                     "log10": np.mean(np.abs(np.log10(g) - np.log10(p))),
                     "a1": np.mean(ratio < 1.25), "a2": np.mean(ratio < 1.25 ** 2),
                     "a3": np.mean(ratio < 1.25 ** 3)})
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    return _tree(tmp_path_factory.mktemp("annotated"))


@pytest.mark.parametrize("kind", ["disparity", "depth"])
@pytest.mark.parametrize("scaling", ["median", "fixed"])
@pytest.mark.parametrize("crop", ["garg", "eigen"])
def test_metrics_equal_the_plain_protocol(tree, tmp_path, kind, scaling, crop):
    root, split, gts = tree
    preds = _predictions(kind)
    path = tmp_path / "disps.npy"
    np.save(path, preds)
    scale = None if scaling == "median" else 5.4
    summary = run_evaluate_predictions(path, root, tmp_path / "eval.json", split, kind, scale,
                                       None, (80.0, 50.0), crop, progress=False)
    for cap in (80.0, 50.0):
        expected = reference_metrics(preds, gts, kind, scale or 1.0, scaling == "median", cap, crop)
        assert summary.results[cap].images == 3
        assert summary.results[cap].metrics == pytest.approx(expected, abs=1e-6, rel=1e-6)
    report = json.loads((tmp_path / "eval.json").read_text())
    assert report["median_scaling"] is (scaling == "median") and set(report["caps"]) == {"80", "50"}
    assert report["caps"]["50"]["metrics"]["rmse"] == pytest.approx(summary.results[50.0].metrics["rmse"])


def test_npz_ground_truth_gives_the_same_numbers_and_its_own_order(tree, tmp_path):
    root, split, gts = tree
    np.save(tmp_path / "p.npy", _predictions("disparity"))
    npz = tmp_path / "gt.npz"
    write_eval_npz(npz, LINES, [g.astype(np.float32) for g in gts])
    by_tree = run_evaluate_predictions(tmp_path / "p.npy", root, tmp_path / "a.json", split,
                                       progress=False)
    by_npz = run_evaluate_predictions(tmp_path / "p.npy", npz, tmp_path / "b.json", progress=False)
    assert by_npz.results[80.0].metrics == pytest.approx(by_tree.results[80.0].metrics, abs=1e-9)
    reordered = tmp_path / "reordered.txt"
    reordered.write_text("\n".join(LINES[::-1]) + "\n")
    np.save(tmp_path / "q.npy", _predictions("disparity")[::-1])
    again = run_evaluate_predictions(tmp_path / "q.npy", npz, tmp_path / "c.json", reordered,
                                     progress=False)
    assert again.results[80.0].metrics == pytest.approx(by_tree.results[80.0].metrics, abs=1e-9)


def _evaluate(*args):
    return CliRunner().invoke(app, ["evaluate", *map(str, args), "-q"])


def test_cli_prints_the_table_and_writes_eval_json(tree, tmp_path):
    root, split, gts = tree
    np.save(tmp_path / "disps.npy", _predictions("disparity"))
    result = _evaluate("--predictions", tmp_path / "disps.npy", "--ground-truth", root,
                       "--split-file", split, "--cap", "80", "-w", tmp_path / "work")
    assert result.exit_code == 0, result.output
    assert "disps" in result.output and "AbsRel" in result.output and "scaling ratios" in result.output
    report = json.loads((tmp_path / "work/evaluate/disps/eval.json").read_text())
    expected = reference_metrics(_predictions("disparity"), gts, "disparity", 1.0, True, 80.0, "garg")
    assert report["caps"]["80"]["metrics"] == pytest.approx(expected, abs=1e-6, rel=1e-6)


@pytest.mark.parametrize("case, message", [
    ("count", "holds 2 predictions, the split has 3 lines"),
    ("nan", "prediction 1 (2011_09_28/2011_09_28_drive_0002_sync 0000000010 r) has 5 non-finite"),
    ("zero", "prediction 2 (2011_09_26/2011_09_26_drive_0002_sync 0000000070 l) has 1 non-positive"),
    ("shape", "expected an (N, h, w) array"),
    ("missing_gt", "split.txt:4: no ground truth for '2011_09_26/2011_09_26_drive_0002_sync "
                   "0000000071 l'"),
    ("pickled_gt", "monodepth2 gt_depths.npz (a pickled object array)"),
    ("no_gt", "--predictions needs --ground-truth"),
])
def test_bad_inputs_give_one_line_errors(tree, tmp_path, case, message):
    root, split, gts = tree
    preds = _predictions("disparity")
    ground_truth = root
    if case == "count":
        preds = preds[:2]
    elif case == "nan":
        preds[1, 0, :5] = np.nan
    elif case == "zero":
        preds[2, 3, 4] = 0.0
    elif case == "shape":
        preds = preds[0]
    elif case == "missing_gt":
        split = tmp_path / "split.txt"
        split.write_text("\n".join(LINES + ["2011_09_26/2011_09_26_drive_0002_sync 0000000071 l"]))
        preds = np.concatenate([preds, preds[:1]])
    elif case == "pickled_gt":
        ground_truth = tmp_path / "gt_depths.npz"
        write_eval_npz(ground_truth, LINES, [g.astype(np.float32) for g in gts], "monodepth2")
    np.save(tmp_path / "p.npy", preds)
    args = ["--predictions", tmp_path / "p.npy", "--split-file", split, "-w", tmp_path / "w"]
    if case != "no_gt":
        args += ["--ground-truth", ground_truth]
    result = _evaluate(*args)
    assert result.exit_code in (1, 2)
    assert message in " ".join(result.output.split()), result.output
    assert "Traceback" not in result.output
    assert not (tmp_path / "w" / "evaluate").exists()


def test_split_file_may_name_a_shipped_split(tree, tmp_path):
    root, _, _ = tree
    np.save(tmp_path / "p.npy", _predictions("disparity"))
    result = _evaluate("--predictions", tmp_path / "p.npy", "--ground-truth", root,
                       "--split-file", "eigen_benchmark", "-w", tmp_path / "w")
    assert result.exit_code == 1
    assert "holds 3 predictions, the split has 652 lines" in " ".join(result.output.split())


def test_prediction_options_without_predictions_are_refused(tmp_path):
    result = _evaluate(tmp_path, "--split-file", "eigen_benchmark", "-w", tmp_path / "w")
    assert result.exit_code == 2 and "goes with --predictions" in result.output
    result = _evaluate("-w", tmp_path / "w")  # no RUN and no run in the workdir to default to
    assert result.exit_code == 1 and "give a run folder or checkpoint" in " ".join(result.output.split())
