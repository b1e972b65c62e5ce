"""Stage ``demo``: the whole chain on the embedded default, checked against known truth.

Synthesises KITTI raw drives (rolling LiDAR) into ``<workdir>/synthetic``: drives
1..N for training (each its own street; the last frame of each for validation), drive
N + 1 held out as the test drive. Then
gravity, depth, segment (with the committed demo segmenter), build-shards (stereo,
resized), a short stereo + SIGL training run and the Eigen-protocol evaluation on the
test drive. Gravity, depth and masks are compared with the synthetic truth and bounded;
the depth metrics depend on the training budget, so they are printed, not bounded.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geoprep.io.atomic import atomic_write_text
from geoprep.models import DEMO_SEGMENTER
from geoprep.stages import depth, evaluate, gravity, segment, shards, synth, train
from geoprep.stages.demo_options import DemoOptions
from geoprep.stages.truth_checks import depth_check, gravity_errors_deg, mask_counts
from geoprep.train.trainer import TrainConfig

SYNTH_DIR = "synthetic"
SPLITS_DIR = "splits/demo"
RUN_DIR = "runs/demo"
TEST_SEED_OFFSET = 100
"""The test drive's synth seed is the demo seed plus this (never a segmenter training
seed, 1-16, for the default seed 0); training drive n (1..drives) has seed + n - 1."""
GRAVITY_TOLERANCE_DEG = 1e-6
DEPTH_AGREEMENT = 0.97
MASK_AGREEMENT = 0.95
SEGMENTER_SIZE = (1242, 375)
"""The frame size the demo segmenter was trained at; the mask bound applies at it only."""


@dataclass(frozen=True)
class DemoSummary:
    """The stages' summaries and the truth checks."""

    drives: tuple[synth.SynthSummary, ...]
    gravity: gravity.GravitySummary
    depth: depth.DepthSummary
    segment: segment.SegmentSummary
    shards: shards.BuildSummary
    train: train.TrainSummary
    evaluate: evaluate.EvaluateSummary
    max_error_deg: dict[str, float]
    depth_agreement: float
    depth_median_error_m: float
    mask_agreement: float

    @property
    def mask_bounded(self) -> bool:
        """Whether the mask bound applies: frames of the segmenter's training size."""
        return self.drives[0].size == SEGMENTER_SIZE

    @property
    def passed(self) -> bool:
        return (max(self.max_error_deg.values()) <= GRAVITY_TOLERANCE_DEG
                and self.depth_agreement >= DEPTH_AGREEMENT
                and (not self.mask_bounded or self.mask_agreement >= MASK_AGREEMENT))


def write_splits(folder: Path, train_drives: tuple[synth.SynthSummary, ...],
                 test_drive: synth.SynthSummary) -> tuple[str, ...]:
    """Split files of the demo: both sides of the training drives' frames in train (the
    last frame of each in val, from 5 frames on), the left side of the test drive in test."""
    def lines(drive: synth.SynthSummary, frames: range, sides: str) -> str:
        name = f"{drive.drive_dir.parent.name}/{drive.drive_dir.name}"
        return "".join(f"{name} {f:010d} {s}\n" for f in frames for s in sides)

    val = 1 if train_drives[0].frames >= 5 else 0
    files = {"train": "".join(lines(d, range(d.frames - val), "lr") for d in train_drives),
             "test": lines(test_drive, range(test_drive.frames), "l")}
    if val:
        files["val"] = "".join(lines(d, range(d.frames - val, d.frames), "lr") for d in train_drives)
    for name, text in files.items():
        atomic_write_text(folder / f"{name}_files.txt", text)
    return tuple(str(folder / f"{name}_files.txt") for name in sorted(files))


def run_demo(workdir: Path, options: DemoOptions = DemoOptions(), progress: bool = True
             ) -> DemoSummary:
    """Run the whole chain in ``workdir`` and compare its outputs with the truth."""
    root = workdir / SYNTH_DIR
    plan = [(n + 1, n) for n in range(options.drives)] + [(options.drives + 1, TEST_SEED_OFFSET)]
    drives = tuple(synth.run_synth(root, frames=options.frames, size=options.size,
                                   seed=options.seed + offset, drive=number, progress=progress)
                   for number, offset in plan)
    grav = gravity.run_gravity(root, workdir, gravity.GravityOptions(preview=2),
                               progress=progress)
    dep = depth.run_depth(root, workdir, depth.DepthOptions(preview=2, force=True),
                          progress=progress)
    seg = segment.run_segment(root, workdir, segment.SegmentOptions(
        model=DEMO_SEGMENTER, cameras=(2, 3), preview=2, force=True), progress=progress)
    built = shards.run_build_shards(root, workdir, shards.ShardOptions(
        splits=write_splits(workdir / SPLITS_DIR, drives[:-1], drives[-1]), mode="stereo",
        resize=options.resize, workers=1), progress=progress, command="geoprep demo")
    width, height = options.resize
    config = TrainConfig(mode="stereo", sigl=True, epochs=10 ** 6, max_steps=options.steps,
                         batch_size=options.batch_size, height=height, width=width,
                         lr=options.lr, seed=options.seed)
    run = workdir / RUN_DIR
    trained = train.run_train(built.folder, config, run,
                              resume=evaluate.checkpoint_of(run).is_file(), progress=progress)
    evaluated = evaluate.run_evaluate(run, built.folder, split="test", caps=(80.0,),
                                      pictures=2, progress=progress)

    errors: dict[str, float] = {}
    within, depth_errors, right, labelled = [], [], 0, 0
    for drive in drives:
        name = drive.drive_dir.name
        for method, error in gravity_errors_deg(grav.output, name, drive.truth_dir).items():
            errors[method] = max(errors.get(method, 0.0), error)
        ok, err = depth_check(workdir, name, drive.truth_dir, drive.frames)
        within.append(ok)
        depth_errors.append(err)
        counts = mask_counts(workdir, name, drive.truth_dir, drive.frames)
        right, labelled = right + counts[0], labelled + counts[1]
    return DemoSummary(drives=drives, gravity=grav, depth=dep, segment=seg, shards=built,
                       train=trained, evaluate=evaluated, max_error_deg=errors,
                       depth_agreement=float(np.concatenate(within).mean()),
                       depth_median_error_m=float(np.median(np.concatenate(depth_errors))),
                       mask_agreement=right / labelled)


def format_summary(summary: DemoSummary) -> str:
    """The stage summaries, the truth checks, the metrics table and the pictures."""
    errors = ", ".join(f"{m} {e:.2e} deg" for m, e in summary.max_error_deg.items())
    if summary.mask_bounded:
        mask_bound = f"(bound {100 * MASK_AGREEMENT:.0f}%)"
    else:
        mask_bound = (f"(not bounded: the demo segmenter was trained at "
                      f"{SEGMENTER_SIZE[0]}x{SEGMENTER_SIZE[1]})")
    return "\n".join([
        *(synth.format_summary(d) for d in summary.drives),
        gravity.format_summary(summary.gravity), depth.format_summary(summary.depth),
        segment.format_summary(summary.segment), shards.format_summary(summary.shards),
        *summary.train.lines(),
        "evaluation on the held-out test drive (LiDAR ground truth; not bounded: the "
        "metrics depend on the training budget):", *summary.evaluate.lines(),
        "truth check:",
        f"  gravity: largest error vs the synthetic truth: {errors} "
        f"(bound {GRAVITY_TOLERANCE_DEG:g} deg)",
        f"  depth: {100 * summary.depth_agreement:.2f}% of LiDAR pixels within the analytic "
        f"depth's 3x3 range (bound {100 * DEPTH_AGREEMENT:.0f}%; the rest are points the "
        f"camera cannot see), median error {1000 * summary.depth_median_error_m:.1f} mm",
        f"  masks: {100 * summary.mask_agreement:.2f}% of labelled image_02 pixels in the "
        f"true category {mask_bound}",
        f"  {'PASS' if summary.passed else 'FAIL'}"])
