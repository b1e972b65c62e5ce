"""Mixed rigs: KITTI's five recording days, each with its own image size and calibration,
in synthesis, split files, shards, training and evaluation."""

from __future__ import annotations

import itertools
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from geoprep.errors import GeoprepError
from geoprep.evaluate.crops import crop_box
from geoprep.evaluate.native import evaluate_batch, native_ground_truth
from geoprep.evaluate.protocol import EvalOptions, evaluate_image
from geoprep.kitti.calib import load_calibration
from geoprep.shards.dataset import ShardDataset
from geoprep.shards.decode import pad_stack
from geoprep.shards.plan import read_split_args
from geoprep.splits import SPLITS_DIR, shipped_names
from geoprep.stages.evaluate import run_evaluate
from geoprep.stages.gravity import run_gravity
from geoprep.stages.oracle import write_truth_masks
from geoprep.stages.shards import ShardOptions, run_build_shards
from geoprep.stages.synth import run_synth
from geoprep.train.checkpoint import load_checkpoint
from geoprep.train.shard_batches import ShardBatches
from geoprep.train.trainer import TrainConfig, train
from geoprep.synth.calib import make_calib
from geoprep.synth.drive import SynthConfig
from geoprep.synth.rigs import KITTI_RIGS, rig_for

from tests.train_batches import one_thread  # noqa: F401  (autouse fixture)

KITTI_SIZES = {"2011_09_26": (1242, 375), "2011_09_28": (1224, 370), "2011_09_29": (1238, 374),
               "2011_09_30": (1226, 370), "2011_10_03": (1241, 376)}


def test_each_kitti_date_gets_its_own_size_and_calibration():
    assert {d: SynthConfig(date=d).size for d in KITTI_SIZES} == KITTI_SIZES
    assert SynthConfig(date="2011_01_01").size == (1242, 375)
    assert SynthConfig(date="2011_09_28", size=(612, 185)).size == (612, 185)
    Ks = {d: make_calib(size, d).K for d, size in KITTI_SIZES.items()}
    for a in Ks:
        for b in Ks:
            assert a == b or not np.allclose(Ks[a], Ks[b], atol=0.5), (a, b)
    # in each day's style: the principal point and focal length of its real calibration
    assert Ks["2011_09_30"][0, 0] == pytest.approx(707.0912)
    assert Ks["2011_10_03"][1, 2] == pytest.approx(185.2157)
    half = make_calib((621, 188), "2011_09_26").K
    assert half[0, 0] == pytest.approx(721.5377 / 2, rel=1e-6)


def test_synth_writes_the_dates_size_into_its_calibration(tmp_path):
    """A synthesised day reads back (the loader geoprep uses on real KITTI) with that day's
    S_rect and intrinsics; two dates in one root keep two calibrations."""
    for date in ("2011_09_28", "2011_10_03"):
        width, height = KITTI_SIZES[date]
        config = SynthConfig(date=date)
        summary = run_synth(tmp_path, frames=1, size=(width // 8, height // 8), seed=1, date=date,
                            lidar="instant", progress=False)
        calib = load_calibration(summary.date_dir).camera(2)
        assert calib.S_rect == (width // 8, height // 8)
        rig = rig_for(date)
        assert calib.K[0, 0] == pytest.approx(rig.fx * (width // 8) / width, rel=1e-6)
        assert config.size == rig.size
    assert len({load_calibration(tmp_path / d).camera(2).K[1, 2] for d in ("2011_09_28", "2011_10_03")}) == 2


def test_standard_splits_ship_with_the_package_and_go_by_name(shared_splits):
    assert shipped_names() == ["eigen", "eigen_benchmark", "eigen_full", "eigen_zhou"]
    by_name = read_split_args(["eigen_zhou", "eigen/test_files.txt"])
    assert [(s.name, len(s.samples)) for s in by_name] == [("test", 697), ("train", 39810),
                                                           ("val", 4424)]
    assert all(s.path.is_relative_to(SPLITS_DIR) for s in by_name)
    assert [s.name for s in read_split_args(["eigen_benchmark"])] == ["test"]
    shipped = sorted(p.relative_to(SPLITS_DIR) for p in SPLITS_DIR.glob("*/*_files.txt"))
    assert shipped == sorted(p.relative_to(shared_splits) for p in shared_splits.glob("*/*_files.txt"))
    for path in shipped:  # the shipped copies are the field's files, byte for byte
        assert (SPLITS_DIR / path).read_bytes() == (shared_splits / path).read_bytes()
    with pytest.raises(GeoprepError, match="split file missing.*eigen_zhou"):
        read_split_args(["eigen_zhuo"])


# -- shards, training and evaluation on two recording days of two sizes ------------------

SMALL = {"2011_09_26": (310, 94), "2011_09_28": (306, 92)}
"""The two dates of the issue at a quarter of their KITTI sizes (fast; still two sizes)."""
INPUT = (128, 64)
"""The model's input (W, H) in these tests."""


def mixed_workdir(root: Path, frames: int = 4) -> tuple[Path, Path]:
    """(raw, workdir): one drive per date of :data:`SMALL`, gravity and oracle masks."""
    raw, work = root / "raw", root / "work"
    for seed, (date, size) in enumerate(SMALL.items(), 1):
        summary = run_synth(raw, frames=frames, size=size, seed=seed, date=date, progress=False)
        write_truth_masks(raw, work, summary.drive_dir.name, frames)
    run_gravity(raw, work, progress=False)
    return raw, work


@pytest.fixture(scope="module")
def mixed(tmp_path_factory) -> tuple[Path, Path]:
    """Native shards and shards pre-resized to :data:`INPUT` of the same mixed workdir."""
    root = tmp_path_factory.mktemp("mixed")
    raw, work = mixed_workdir(root)
    resized = root / "resized"
    shutil.copytree(work, resized)
    for folder, resize in ((work, None), (resized, INPUT)):
        run_build_shards(raw, folder, ShardOptions(resize=resize, val_fraction=0.0, workers=1,
                                                   samples_per_shard=4), progress=False)
    return work / "shards", resized / "shards"


def _first(root: Path, batch_size: int = 4, size: tuple[int, int] | None = INPUT) -> dict:
    return next(iter(ShardBatches(root, "train", batch_size, shuffle=False, size=size).batches(0)))


def test_native_batches_are_the_pre_resized_ones(mixed):
    """Resizing native records in the reader gives the records build-shards --resize
    stores: images and masks bit for bit, K to float precision; depth stays native."""
    native, resized = mixed
    a, b = _first(native), _first(resized)
    assert sorted(a) == sorted(b)
    assert a["image"].shape == (4, 3, INPUT[1], INPUT[0])
    for key in ("image", "image_stereo", "image_prev", "image_next", "mask", "depth", "depth_size"):
        assert torch.equal(a[key], b[key]), key
    torch.testing.assert_close(a["K"], b["K"], rtol=1e-6, atol=1e-4)
    # the batch mixes both dates, so native depth comes in two sizes, padded
    assert {tuple(s) for s in a["depth_size"].tolist()} == set(SMALL.values())
    assert a["depth"].shape[1:] == (94, 310)


def test_training_on_native_shards_equals_training_on_pre_resized_ones(mixed, tmp_path):
    native, resized = mixed
    config = TrainConfig(batch_size=4, height=INPUT[1], width=INPUT[0], max_steps=1,
                         min_region_pixels=32)
    states = []
    for name, root in (("native", native), ("resized", resized)):
        source = ShardBatches(root, "train", 4, shuffle=False, size=INPUT)
        result = train(config, source, tmp_path / name, progress=False)
        states.append(load_checkpoint(result.checkpoint)["model"])
    losses = [json.loads((tmp_path / n / "steps.jsonl").read_text().splitlines()[0])["total"]
              for n in ("native", "resized")]
    assert losses[0] == pytest.approx(losses[1], rel=1e-5)
    for key in states[0]:
        torch.testing.assert_close(states[0][key], states[1][key], rtol=1e-5, atol=1e-6)


def test_native_mixed_sizes_batch_padded_with_each_sample_intact(mixed):
    """Without resizing, a batch of two sizes pads every per-pixel field; each sample's own
    extent holds exactly what it holds alone."""
    native, _ = mixed
    batch = next(ShardDataset(native, "train", batch_size=4, shuffle=False).batches(0))
    dataset = ShardDataset(native, "train", batch_size=1, shuffle=False)
    alone = list(itertools.islice(dataset.batches(0), 4))
    assert {tuple(one["image_size"][0].tolist()) for one in alone} == set(SMALL.values())
    assert batch["image"].shape[-2:] == (94, 310)
    for i, one in enumerate(alone):
        w, h = one["image_size"][0].tolist()
        assert torch.equal(batch["image"][i, :, :h, :w], one["image"][0])
        assert torch.equal(batch["mask"][i, :h, :w], one["mask"][0])
        assert (batch["mask"][i, h:] == 255).all() and (batch["image"][i, :, :, w:] == 0).all()
        dw, dh = one["depth_size"][0].tolist()
        assert torch.equal(batch["depth"][i, :dh, :dw], one["depth"][0])
        assert (batch["depth"][i, dh:] == 0).all() and (batch["depth"][i, :, dw:] == 0).all()


def test_each_image_is_cropped_at_its_own_size():
    """Garg's crop from each ground truth's own height and width (monodepth2's
    evaluate_depth.py), also when a padded batch carries it."""
    rng = np.random.default_rng(0)
    gts = [rng.uniform(1, 90, (h, w)) * (rng.random((h, w)) < 0.3) for w, h in KITTI_SIZES.values()]
    assert crop_box("garg", 375, 1242) == (153, 371, 44, 1197)
    assert crop_box("garg", 370, 1224) == (151, 366, 43, 1180)  # 151.0000007, 366.9999993, ...
    padded = pad_stack(gts)
    sizes = np.array([g.shape[::-1] for g in gts])
    inv = rng.uniform(0.02, 0.5, (len(gts), 24, 80))
    options = EvalOptions(crop="garg")
    together = evaluate_batch(inv, native_ground_truth(padded, sizes), options)
    for i, gt in enumerate(gts):
        assert together[i] == evaluate_image(inv[i], gt, options)
    # what a crop of the padded map would give instead differs
    assert evaluate_image(inv[1], padded[1], options) != together[1]


def test_evaluating_a_mixed_batch_equals_evaluating_each_image_alone(mixed, tmp_path):
    native, _ = mixed
    config = TrainConfig(batch_size=4, height=INPUT[1], width=INPUT[0], max_steps=1,
                         min_region_pixels=32)
    run = tmp_path / "run"
    train(config, ShardBatches(native, "train", 4, size=INPUT), run, progress=False)
    reports = []
    for batch_size in (4, 1):
        out = tmp_path / f"eval-{batch_size}.json"
        run_evaluate(run, native, split="train", batch_size=batch_size, out=out, pictures=0,
                     progress=False)
        reports.append(json.loads(out.read_text())["caps"]["80"])
    assert reports[0]["images"] == 8
    assert reports[0]["category_images"] == reports[1]["category_images"]
    flat = [_flatten(r["metrics"]) | _flatten(r["categories"]) for r in reports]
    assert flat[0].keys() == flat[1].keys()
    assert flat[0] == pytest.approx(flat[1], rel=1e-6)  # the network's batched float sums


def _flatten(tree: dict, prefix: str = "") -> dict[str, float]:
    out: dict[str, float] = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out |= _flatten(value, f"{prefix}{key}/")
        else:
            out[prefix + key] = value
    return out


@pytest.mark.parametrize("resize", [None, "128x64"])
def test_two_dates_of_two_sizes_train_and_evaluate_from_the_command_line(tmp_path, resize):
    """The issue's reproduction (at a quarter of the two days' sizes): synth two dates,
    gravity, segment, build-shards with and without --resize, train, evaluate."""
    from typer.testing import CliRunner

    from geoprep.cli import app
    from geoprep.models import DEMO_SEGMENTER

    def run(*args: object) -> str:
        result = CliRunner().invoke(app, [str(a) for a in args])
        assert result.exit_code == 0, result.output
        return result.output

    raw, work = tmp_path / "raw", tmp_path / "work"
    for seed, (date, (w, h)) in enumerate(SMALL.items(), 1):
        run("synth", raw, "--frames", 4, "--seed", seed, "--date", date, "--size", f"{w}x{h}", "-q")
    run("gravity", raw, "-w", work, "-q")
    run("segment", "--model", DEMO_SEGMENTER, "--camera", "both", "-w", work, "-q")
    run("build-shards", "-w", work, "--val-fraction", 0, "-q", *(("--resize", resize) if resize else ()))
    batch = _first(work / "shards")
    assert {tuple(s) for s in batch["depth_size"].tolist()} == set(SMALL.values())
    out = run("train", "-w", work, "--max-steps", 2, "--height", INPUT[1], "--width", INPUT[0],
              "--min-region-pixels", 32, "--out", tmp_path / "run", "-q")
    assert "trained 2 steps" in out
    out = run("evaluate", tmp_path / "run", "-w", work, "--split", "train", "--pictures", 0, "-q")
    assert "AbsRel" in out
    report = json.loads((tmp_path / "run" / "eval.json").read_text())["caps"]["80"]
    assert report["images"] == 8 and np.isfinite(report["metrics"]["abs_rel"])


def test_only_the_views_a_mode_trains_on_are_decoded(mixed, tmp_path):
    native, _ = mixed
    stereo = next(ShardDataset(native, "train", batch_size=2, views="stereo", shuffle=False).batches(0))
    mono = next(ShardDataset(native, "train", batch_size=2, views="mono", shuffle=False).batches(0))
    assert "image_stereo" in stereo and "image_prev" not in stereo and "T_prev_cur" not in stereo
    assert "image_prev" in mono and "T_next_cur" in mono and "image_stereo" not in mono
    raw, work = mixed_workdir(tmp_path, frames=3)
    run_build_shards(raw, work, ShardOptions(mode="stereo", val_fraction=0.0, workers=1),
                     progress=False)
    with pytest.raises(GeoprepError, match="built with --mode stereo.*--mode mono or both"):
        ShardDataset(work / "shards", "train", batch_size=2, views="mono")


def test_all_five_recording_days_in_one_tree(tmp_path):
    """A drive of each KITTI day (its size less 1000 x 300 px: the days' differences kept,
    five sizes, five calibrations)
    through depth, native build, a batch holding all five, training and evaluation; each
    day's depth maps keep their day's size."""
    from geoprep.stages.depth import DepthOptions, run_depth
    from geoprep.workdir import depth_png_path

    raw, work = tmp_path / "raw", tmp_path / "work"
    sizes = {date: (w - 1000, h - 300) for date, (w, h) in KITTI_SIZES.items()}
    assert len(set(sizes.values())) == 5
    drives = {}
    for seed, (date, size) in enumerate(sizes.items(), 1):
        summary = run_synth(raw, frames=3, size=size, seed=seed, date=date, lidar="instant",
                            progress=False)
        write_truth_masks(raw, work, summary.drive_dir.name, 3)
        drives[summary.drive_dir.name] = size
    run_gravity(raw, work, progress=False)
    run_depth(raw, work, DepthOptions(cameras=(2,), workers=1), progress=False)
    for drive, size in drives.items():
        png = depth_png_path(work, drive, 2, 1)
        assert cv2.imread(str(png), cv2.IMREAD_UNCHANGED).shape == size[::-1]
    run_build_shards(raw, work, ShardOptions(mode="stereo", val_fraction=0.0, workers=1),
                     progress=False)
    batch = _first(work / "shards", batch_size=10)
    assert {tuple(s) for s in batch["depth_size"].tolist()} == set(sizes.values())
    config = TrainConfig(batch_size=10, height=INPUT[1], width=INPUT[0], max_steps=1,
                         min_region_pixels=16)
    run = tmp_path / "run"
    train(config, ShardBatches(work / "shards", "train", 10, views="stereo", size=INPUT), run,
          progress=False)
    summary = run_evaluate(run, work / "shards", split="train", batch_size=10, pictures=0,
                           progress=False)
    assert summary.results[80.0].images == 30  # 5 drives x 3 frames x 2 sides
