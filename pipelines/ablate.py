"""Does SIGL help? The paper's Table 4 on synthetic drives, with seeds and intervals.

Variants, each trained with several seeds at one budget:
- ``none``: stereo view synthesis only (Godard-style baseline);
- ``category``: SIGL on flat + vehicle + construction, one variance per category region
  (the paper's Eqs. 3-4; ``--sigl-region category``);
- ``window``: the same categories in the authors' published window form
  (``--sigl-region window``);
- then, for the form with the lower mean AbsRel, each single category of ``--singles``
  (Table 4's rows), one category's seeds after the other.

Data: ``--drives`` synthetic KITTI drives, each its own street (synth seed 100 + n); the
last ``--test-drives`` are held out. Masks come from the truth labels (no segmentation
error). Stereo shards (both sides of every training frame) resized to ``--resize``.
Evaluation: every left frame of the held-out drives against the synthetic DENSE depth
truth (``raw/truth/<drive>/depth_02``), Garg crop, cap 80 m, no median scaling (stereo is
metric). Reference: a constant depth per image equal to the median of its truth (an
oracle scale); the network must beat it before a prior can matter.

Statistics per variant: mean and sample std over seeds; for every SIGL variant the
paired difference to ``none`` (same seed: same initialisation and data order) with a
95% t interval over seeds. Trained runs are reused when the script is run again, and
runs stopped part-way resume (runs are independent jobs; ``--jobs`` runs them in parallel processes). Writes
``OUT/ablation.md`` and ``OUT/ablation.json``.

``--curve VARIANT`` instead trains one run of VARIANT (seed: the first of ``--seeds``),
keeping every epoch checkpoint, in ``OUT/curves/``, and scores each on the held-out
drives: the learning curve of ablation_results.md ("Why the baseline stalled", item 1),
written to ``OUT/curve-<variant>-<steps>steps.md``.

Usage (the defaults are the budget of pipelines/ablation_results.md):
  python pipelines/ablate.py OUT [--drives 24] [--test-drives 4] [--frames 10]
      [--size 416x128] [--resize 256x64] [--steps 800] [--lr 1e-3] [--lr-schedule step]
      [--flip/--no-flip] [--seeds 0,1,2] [--singles vehicle,construction,flat,nature,object,sky]
      [--jobs 2] [--no-train] [--curve none]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch
from scipy import stats

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from geoprep.evaluate.protocol import EvalOptions, EvalResult, aggregate, evaluate_image  # noqa: E402
from geoprep.io.atomic import atomic_write_text  # noqa: E402
from geoprep.stages.evaluate import checkpoint_of, load_model  # noqa: E402
from geoprep.stages.gravity import run_gravity  # noqa: E402
from geoprep.stages.oracle import write_truth_masks  # noqa: E402
from geoprep.stages.shards import ShardOptions, run_build_shards  # noqa: E402
from geoprep.stages.synth import run_synth  # noqa: E402
from geoprep.stages.train import run_train  # noqa: E402
from geoprep.train.checkpoint import load_checkpoint  # noqa: E402
from geoprep.train.inference import predict_depth  # noqa: E402
from geoprep.train.shard_batches import ShardBatches, training_batch  # noqa: E402
from geoprep.train.trainer import LR_SCHEDULES, TrainConfig  # noqa: E402

VFC = ("flat", "vehicle", "construction")
METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1")


def variant_config(name: str, args: argparse.Namespace, seed: int) -> TrainConfig:
    """``none``, ``category``, ``window`` or ``<form>:<category>`` -> the run's config."""
    form, _, single = name.partition(":")
    cats = () if form == "none" else ((single,) if single else VFC)
    width, height = (int(v) for v in args.resize.split("x"))
    return TrainConfig(mode="stereo", sigl=bool(cats), sigl_region=form if cats else "window",
                       horizontal=tuple(c for c in cats if c == "flat"),
                       vertical=tuple(c for c in cats if c != "flat"), sigl_weight=args.sigl_weight,
                       min_region_pixels=64, epochs=10**6, max_steps=args.steps, batch_size=args.batch_size,
                       height=height, width=width, lr=args.lr, lr_schedule=args.lr_schedule, seed=seed,
                       photometric_at_scale=args.photometric_at_scale, flip=args.flip)


def build(out: Path, drives: int, test_drives: int, frames: int, size: tuple[int, int],
          resize: tuple[int, int]) -> Path:
    """Synthetic drives, gravity, truth masks and stereo shards; returns the shards root."""
    raw, work = out / "raw", out / "work"
    names = []
    for number in range(1, drives + 1):
        summary = run_synth(raw, frames=frames, size=size, seed=100 + number, drive=number, progress=False)
        write_truth_masks(raw, work, summary.drive_dir.name, frames)
        names.append(f"{summary.drive_dir.parent.name}/{summary.drive_dir.name}")
    run_gravity(raw, work, progress=False)
    chosen = {"train": (names[:-test_drives], "lr"), "test": (names[-test_drives:], "l")}
    for split, (drive_names, sides) in chosen.items():
        rows = [f"{d} {f:010d} {s}" for d in drive_names for f in range(frames) for s in sides]
        atomic_write_text(out / f"{split}_files.txt", "\n".join(rows) + "\n")
    run_build_shards(raw, work, ShardOptions(splits=(str(out / "train_files.txt"), str(out / "test_files.txt")),
                                             mode="stereo", resize=resize, workers=1), progress=False)
    return work / "shards"


def dense_truth_result(run: Path | None, shards: Path, truth: Path, split: str = "test") -> EvalResult:
    """The run's checkpoint on ``split`` against the synthetic dense depth truth
    (``truth/<drive>/depth_0X/<frame>.npy``, camera z in m at native size, 0 = sky), Garg
    crop, cap 80 m, no median scaling. ``run`` None: a constant depth per image, the median
    of its valid truth (an oracle scale)."""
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


def recorded(out: Path) -> dict[tuple[str, int], dict]:
    """Scored runs of an earlier call (``OUT/runs.jsonl``), by (variant, seed)."""
    path = out / "runs.jsonl"
    rows = [json.loads(line) for line in path.read_text().splitlines()] if path.is_file() else []
    return {(r["variant"], r["seed"]): r for r in rows}


def run_one(job: tuple[str, int, argparse.Namespace]) -> dict | None:
    """Train (or reuse) one variant x seed and score it; runs in a worker process. None:
    not trained to the budget and ``--no-train``."""
    name, seed, args = job
    torch.set_num_threads(args.threads)
    shards = args.out / "work" / "shards"
    run = args.out / "runs" / f"{name.replace(':', '-')}-seed{seed}"
    tic, cpu = time.perf_counter(), time.process_time()
    last = run / "checkpoints" / "last.pt"
    done = load_checkpoint(last)["step"] if last.is_file() else None
    if done == args.steps and (name, seed) in args.recorded:
        return args.recorded[(name, seed)]
    if done is None or done < args.steps:  # new, or stopped part-way: resume it
        if not args.train:
            return None
        run_train(shards, variant_config(name, args, seed), run, resume=done is not None, progress=False)
    result = dense_truth_result(run, shards, args.out / "raw" / "truth")
    record = {"variant": name, "seed": seed, "metrics": result.metrics, "images": result.images,
              "wall_s": time.perf_counter() - tic, "cpu_s": time.process_time() - cpu}
    print(f"{name} seed {seed}: abs_rel {result.metrics['abs_rel']:.4f} ({record['wall_s']:.0f} s)", flush=True)
    return record


def summarise(records: list[dict], variants: list[str]) -> dict:
    """Per variant: mean/std over seeds per metric; paired AbsRel difference to none (95% t)."""
    by = {v: {r["seed"]: r["metrics"] for r in records if r["variant"] == v} for v in variants}
    out = {}
    for v in variants:
        seeds = sorted(by[v])
        if not seeds:
            continue
        entry = {"seeds": seeds}
        for m in METRICS:
            values = np.array([by[v][s][m] for s in seeds])
            entry[m] = {"mean": float(values.mean()), "std": float(values.std(ddof=1)) if len(values) > 1 else 0.0}
        paired = [s for s in seeds if s in by.get("none", {})]
        if v != "none" and len(paired) > 1:
            diff = np.array([by[v][s]["abs_rel"] - by["none"][s]["abs_rel"] for s in paired])
            half = stats.t.ppf(0.975, len(diff) - 1) * diff.std(ddof=1) / np.sqrt(len(diff))
            entry["abs_rel_minus_none"] = {"mean": float(diff.mean()), "ci95": [float(diff.mean() - half),
                                                                                float(diff.mean() + half)],
                                           "per_seed": [float(d) for d in diff]}
        out[v] = entry
    return out


def table(summary: dict, constant: EvalResult) -> str:
    head = ("| variant | AbsRel mean ± std | SqRel | RMSE | RMSE log | δ<1.25 | AbsRel − none (95% CI) |\n"
            "| --- | --- | --- | --- | --- | --- | --- |")
    rows = [head]
    for v, e in summary.items():
        d = e.get("abs_rel_minus_none")
        diff = f"{d['mean']:+.3f} [{d['ci95'][0]:+.3f}, {d['ci95'][1]:+.3f}]" if d else "-"
        rows.append(f"| {v} (n={len(e['seeds'])}) | {e['abs_rel']['mean']:.3f} ± {e['abs_rel']['std']:.3f} | "
                    f"{e['sq_rel']['mean']:.3f} | {e['rmse']['mean']:.3f} | {e['rmse_log']['mean']:.3f} | "
                    f"{e['a1']['mean']:.3f} | {diff} |")
    m = constant.metrics
    rows.append(f"| constant depth (oracle median) | {m['abs_rel']:.3f} | {m['sq_rel']:.3f} | {m['rmse']:.3f} | "
                f"{m['rmse_log']:.3f} | {m['a1']:.3f} | - |")
    return "\n".join(rows)


def run_jobs(jobs: list[tuple[str, int, argparse.Namespace]], workers: int, done: list[dict]) -> list[dict]:
    """Run ``jobs`` (in order, ``workers`` at a time), appending each record to ``done`` and
    writing ``OUT/runs.jsonl`` as each finishes (a partial ablation survives a stop)."""
    out = []

    def keep(record: dict | None) -> None:
        if record is None:
            return
        out.append(record)
        done.append(record)
        atomic_write_text(jobs[0][2].out / "runs.jsonl", "".join(json.dumps(r) + "\n" for r in done))

    if workers == 1:
        for job in jobs:
            keep(run_one(job))
        return out
    with ProcessPoolExecutor(workers) as pool:
        for record in pool.map(run_one, jobs):
            keep(record)
    return out


def curve(args: argparse.Namespace, name: str, seed: int) -> str:
    """Held-out AbsRel (dense truth, as the ablation scores) at every epoch end of one run
    of ``name``, trained as the ablation trains it but keeping every epoch checkpoint, in
    ``OUT/curves/`` (resumed where stopped); returns the markdown table."""
    shards = args.out / "work" / "shards"
    run = args.out / "curves" / f"{name.replace(':', '-')}-seed{seed}-{args.steps}steps"
    last = run / "checkpoints" / "last.pt"
    done = load_checkpoint(last)["step"] if last.is_file() else None
    if done is None or done < args.steps:
        config = dataclasses.replace(variant_config(name, args, seed), keep_checkpoints=10**6)
        run_train(shards, config, run, resume=done is not None, progress=False)
    points: dict[int, float] = {}
    for path in sorted((run / "checkpoints").glob("epoch_*.pt")) + [last]:
        step = int(load_checkpoint(path)["step"])
        if step not in points:
            points[step] = dense_truth_result(path, shards, args.out / "raw" / "truth").metrics["abs_rel"]
            print(f"{name} seed {seed}, step {step}: abs_rel {points[step]:.4f}", flush=True)
    steps = sorted(points)
    return "\n".join([f"| step | {' | '.join(str(s) for s in steps)} |",
                      f"| --- | {' | '.join('---' for _ in steps)} |",
                      f"| held-out AbsRel | {' | '.join(f'{points[s]:.3f}' for s in steps)} |"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--drives", type=int, default=24)
    parser.add_argument("--test-drives", type=int, default=4)
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument("--size", default="416x128", help="synthetic frame size WxH")
    parser.add_argument("--resize", default="256x64", help="training size WxH (multiples of 32)")
    parser.add_argument("--steps", type=int, default=800)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--lr-schedule", default="step", choices=LR_SCHEDULES)
    parser.add_argument("--sigl-weight", type=float, default=0.01)
    parser.add_argument("--photometric-at-scale", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--flip", action=argparse.BooleanOptionalAction, default=True,
                        help="mirror half the training samples (geoprep train --flip)")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--singles", default="vehicle,construction,flat,nature,object,sky",
                        help="single-category variants of the better form, in this order "
                             "('': none): the paper's Table 4 rows. Its `human` row is left "
                             "out: the synthetic streets have no people, so that run is "
                             "`none`'s, weight for weight")
    parser.add_argument("--jobs", type=int, default=1, help="runs in parallel processes")
    parser.add_argument("--train", action=argparse.BooleanOptionalAction, default=True,
                        help="--no-train: summarise the runs already trained to --steps only")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run")
    parser.add_argument("--curve", default=None, metavar="VARIANT",
                        help="instead of the ablation: the held-out AbsRel at each epoch end of "
                             "one run of VARIANT (e.g. none; seed: the first of --seeds)")
    args = parser.parse_args()
    args.out = args.out.resolve()
    args.recorded = recorded(args.out)
    started = time.perf_counter()
    shards = args.out / "work" / "shards"
    if not (shards / "manifest.json").is_file():
        size = tuple(int(v) for v in args.size.split("x"))
        resize = tuple(int(v) for v in args.resize.split("x"))
        build(args.out, args.drives, args.test_drives, args.frames, size, resize)
    seeds = [int(s) for s in args.seeds.split(",")]
    if args.curve:
        torch.set_num_threads(args.threads)
        text = curve(args, args.curve, seeds[0])
        atomic_write_text(args.out / f"curve-{args.curve.replace(':', '-')}-{args.steps}steps.md",
                          text + "\n")
        print(text)
        return
    variants = ["none", "category", "window"]
    records: list[dict] = []
    run_jobs([(v, s, args) for s in seeds for v in variants], args.jobs, records)
    first = summarise(records, variants)
    better = min((v for v in ("category", "window") if v in first), key=lambda v: first[v]["abs_rel"]["mean"])
    if args.singles:  # one category at a time, all its seeds: a stopped call leaves whole variants
        singles = [f"{better}:{c}" for c in args.singles.split(",")]
        run_jobs([(v, s, args) for v in singles for s in seeds], args.jobs, records)
        variants += singles
    summary = summarise(records, variants)
    constant = dense_truth_result(None, shards, args.out / "raw" / "truth")
    wall = (time.perf_counter() - started) / 60
    cpu = sum(r["cpu_s"] for r in records) / 60  # training + scoring, summed over the runs
    train_drives = args.drives - args.test_drives
    note = (f"{train_drives} training drives x {args.frames} frames x 2 sides, {args.test_drives} held-out "
            f"test drives (left frames: {constant.images} images); {args.steps} steps of batch "
            f"{args.batch_size} at {args.resize}, lr {args.lr} ({args.lr_schedule}), SIGL weight {args.sigl_weight}, "
            f"photometric at each scale: {args.photometric_at_scale}, flips: {args.flip}; seeds {args.seeds}; better form: {better}; "
            f"dense synthetic depth truth, Garg crop, cap 80 m; {cpu:.1f} CPU minutes in the runs (training + "
            f"scoring), {wall:.1f} wall minutes this call ({args.jobs} job(s) x {args.threads} thread(s), "
            f"load {os.getloadavg()[0]:.1f} at the end)")
    text = table(summary, constant)
    atomic_write_text(args.out / "ablation.md", f"{text}\n\n{note}\n")
    atomic_write_text(args.out / "ablation.json", json.dumps(
        {"note": note, "better_form": better, "summary": summary, "runs": records,
         "constant": {"metrics": constant.metrics, "images": constant.images}}, indent=2) + "\n")
    print(text)
    print(note)


if __name__ == "__main__":
    main()
