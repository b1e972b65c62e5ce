"""The paper's Table 4 on synthetic drives: training without SIGL, with SIGL on one
category at a time, and on flat + vehicle + construction, at equal budgets and seeds,
each evaluated on a held-out synthetic drive.

Chain: ``geoprep synth`` drives (planes dominate: road, buildings, walls, car boxes) ->
gravity -> masks from the synthetic truth labels (so segmentation errors do not enter)
-> ``build-shards`` (stereo, resized) with drives 1..N-1 as train and drive N as test
-> ``train`` per variant -> evaluation on the test drive's left frames against the
synthetic DENSE depth truth (``raw/truth/<drive>/depth_02``; Garg crop, cap 80 m, the
protocol of :mod:`geoprep.evaluate.protocol`); the shards' LiDAR-based evaluation
(``geoprep evaluate``) is kept in ``ablation.json`` as ``lidar``. Trained runs are reused
when the script is run again. Writes ``OUT/ablation.md`` and ``OUT/ablation.json``.
Usage:
  python pipelines/ablate.py OUT [--drives 3] [--frames 20] [--steps 60] [--size 416x128]
      [--resize 256x64] [--variants none,flat,vehicle,construction,V+C+F]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from geoprep.evaluate.protocol import EvalOptions, EvalResult, aggregate, evaluate_image  # noqa: E402
from geoprep.evaluate.table import format_table  # noqa: E402
from geoprep.io.atomic import atomic_write_text  # noqa: E402
from geoprep.stages.evaluate import checkpoint_of, load_model, run_evaluate  # noqa: E402
from geoprep.stages.gravity import run_gravity  # noqa: E402
from geoprep.stages.shards import ShardOptions, run_build_shards  # noqa: E402
from geoprep.stages.synth import run_synth  # noqa: E402
from geoprep.stages.train import run_train  # noqa: E402
from geoprep.train.inference import predict_depth  # noqa: E402
from geoprep.train.shard_batches import ShardBatches, training_batch  # noqa: E402
from geoprep.train.trainer import TrainConfig  # noqa: E402
from geoprep.stages.oracle import write_truth_masks  # noqa: E402

VFC = ("flat", "vehicle", "construction")


def variant_categories(name: str) -> tuple[str, ...]:
    """``none`` -> (), ``V+C+F`` -> flat, vehicle, construction, else the one category."""
    return {"none": (), "V+C+F": VFC}.get(name, (name,))


def build(out: Path, drives: int, frames: int, size: tuple[int, int], resize: tuple[int, int]) -> Path:
    """Synthetic drives, gravity, truth masks and stereo shards; returns the shards root."""
    raw, work = out / "raw", out / "work"
    names = []
    for number in range(1, drives + 1):
        summary = run_synth(raw, frames=frames, size=size, seed=100 + number, drive=number, progress=False)
        write_truth_masks(raw, work, summary.drive_dir.name, frames)
        names.append(f"{summary.drive_dir.parent.name}/{summary.drive_dir.name}")
    run_gravity(raw, work, progress=False)
    lines = {split: [f"{d} {f:010d} {s}" for d in chosen for f in range(frames) for s in "lr"]
             for split, chosen in (("train", names[:-1]), ("test", names[-1:]))}
    for split, rows in lines.items():
        atomic_write_text(out / f"{split}_files.txt", "\n".join(rows) + "\n")
    run_build_shards(raw, work, ShardOptions(splits=(str(out / "train_files.txt"), str(out / "test_files.txt")),
                                             mode="stereo", resize=resize, workers=1), progress=False)
    return work / "shards"


def dense_truth_result(run: Path | None, shards: Path, truth: Path, split: str = "test") -> EvalResult:
    """The run's checkpoint on ``split`` against the synthetic dense depth truth
    (``truth/<drive>/depth_0X/<frame>.npy``, camera z in m at native size, 0 = sky), Garg
    crop, cap 80 m, no median scaling (stereo is metric). ``run`` None: the reference of a
    constant depth per image, the median of its valid truth (an oracle scale)."""
    model = None if run is None else load_model(checkpoint_of(run), torch.device("cpu"))[0]
    options = EvalOptions(cap=80.0, crop="garg")
    rows = []
    for raw in ShardBatches(shards, split, 4, shuffle=False, drop_last=False).dataset.batches(0):
        batch = training_batch(raw)
        depth = (predict_depth(model, batch["image"], batch["K"], batch["baseline_m"])[:, 0].numpy()
                 if model is not None else [None] * len(raw["frame"]))
        for pred, drive, frame, side in zip(depth, raw["drive"], raw["frame"], raw["side"]):
            gt = np.load(truth / drive / f"depth_0{2 if side == 'l' else 3}" / f"{int(frame):010d}.npy")
            if pred is None:
                pred = np.full((1, 1), np.median(gt[(gt > options.min_depth) & (gt < options.cap)]))
            rows.append(evaluate_image(1.0 / pred, gt, options))
    return aggregate(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--drives", type=int, default=3)
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--size", default="416x128")
    parser.add_argument("--resize", default="256x64")
    parser.add_argument("--sigl-weight", type=float, default=0.01)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--variants", default="none,flat,vehicle,construction,V+C+F")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    size = tuple(int(v) for v in args.size.split("x"))
    width, height = (int(v) for v in args.resize.split("x"))
    started = time.perf_counter()
    shards = args.out / "work" / "shards"
    if not (shards / "manifest.json").is_file():
        shards = build(args.out, args.drives, args.frames, size, (width, height))
    rows, report = [], {}
    for variant in args.variants.split(","):
        cats = variant_categories(variant)
        config = TrainConfig(mode="stereo", sigl=bool(cats), horizontal=tuple(c for c in cats if c == "flat"),
                             vertical=tuple(c for c in cats if c != "flat"), sigl_weight=args.sigl_weight,
                             min_region_pixels=64, epochs=10**6, max_steps=args.steps,
                             batch_size=args.batch_size, height=height, width=width, lr=args.lr, seed=args.seed)
        run = args.out / "runs" / variant.replace("+", "")
        tic = time.perf_counter()
        if not (run / "checkpoints" / "last.pt").is_file():
            run_train(shards, config, run, progress=False)
        trained = time.perf_counter() - tic
        lidar = run_evaluate(run, shards, split="test", caps=(80.0,), pictures=2, progress=False).results[80.0]
        result = dense_truth_result(run, shards, args.out / "raw" / "truth")
        rows.append(("Godard-style stereo" if not cats else "+SIGL", variant if cats else "/", result.metrics))
        report[variant] = {"metrics": result.metrics, "images": result.images, "lidar": lidar.metrics,
                           "train_s": trained}
        print(f"{variant}: abs_rel {result.metrics['abs_rel']:.4f} ({trained:.0f} s)", flush=True)
    constant = dense_truth_result(None, shards, args.out / "raw" / "truth")
    rows.append(("constant depth", "median Z*", constant.metrics))
    report["constant"] = {"metrics": constant.metrics, "images": constant.images}
    minutes = (time.perf_counter() - started) / 60
    table = format_table(rows, 80.0)
    note = (f"{args.drives - 1} training drives x {args.frames} frames x 2 sides, test drive {args.drives}; "
            f"{args.steps} steps of batch {args.batch_size} at {width}x{height}, seed {args.seed}, "
            f"SIGL weight {args.sigl_weight}; dense synthetic depth truth, Garg crop, cap 80 m; "
            f"{minutes:.1f} CPU-wall minutes this call, {args.threads} thread(s)")
    atomic_write_text(args.out / "ablation.md", f"{table}\n\n{note}\n")
    atomic_write_text(args.out / "ablation.json", json.dumps({"note": note, "variants": report}, indent=2) + "\n")
    print(table)
    print(note)


if __name__ == "__main__":
    main()
