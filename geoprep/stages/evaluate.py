"""Stage ``geoprep evaluate``: a trained run against the shards' LiDAR ground truth, with
the protocol of :mod:`geoprep.evaluate.protocol`, overall and per semantic category.

Writes ``eval.json`` (beside the checkpoint's run folder unless told otherwise) and
pictures ``eval/<split>_NNN.png`` (input, predicted inverse depth, ground truth, AbsRel).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from geoprep.errors import GeoprepError
from geoprep.evaluate.native import evaluate_batch, native_ground_truth
from geoprep.evaluate.protocol import EvalOptions, EvalResult, aggregate
from geoprep.evaluate.table import format_table
from geoprep.io.atomic import atomic_write_text
from geoprep.io.preview import write_png
from geoprep.log import logger
from geoprep.segment.categories import category_map
from geoprep.shards.source import filesystem, read_manifest_at, shards_category_map
from geoprep.train.checkpoint import CHECKPOINT_DIR, last_checkpoint, load_checkpoint, load_weights
from geoprep.train.figures import qualitative_panel, resample_sparse
from geoprep.train.inference import predict_depth
from geoprep.train.model import DepthNet
from geoprep.stages.evaluate_predictions import GroundTruthSource, batch_ground_truth
from geoprep.train.shard_batches import ShardBatches, training_batch
from geoprep.train.trainer import TrainConfig


@dataclass(frozen=True)
class EvaluateSummary:
    """results: cap -> EvalResult; table: the printed tables; eval_json, pictures: paths."""

    results: dict[float, EvalResult]
    table: str
    eval_json: Path
    pictures: list[Path]

    def lines(self) -> list[str]:
        return [self.table, f"eval: {self.eval_json}", *(f"picture: {p}" for p in self.pictures)]


def checkpoint_of(target: Path) -> Path:
    """A run folder's ``checkpoints/last.pt``, or ``target`` itself if it is a file."""
    return last_checkpoint(target) if target.is_dir() else target


def load_model(checkpoint: Path, device: torch.device) -> tuple[DepthNet, TrainConfig]:
    """The trained network (eval mode) and its run's config."""
    state = load_checkpoint(checkpoint, map_location=device)
    config = TrainConfig.of_checkpoint(state, checkpoint)
    model = DepthNet(outputs=2 if config.mode == "stereo" else 1, min_disp=config.min_disp, max_disp=config.max_disp)
    load_weights(model, state["model"], checkpoint)
    return model.to(device).eval(), config


def default_split(shards: Path) -> str:
    """The split ``geoprep evaluate`` takes without ``--split``: test if the manifest has
    one, else val, else train with a warning that the scores are not held out (a drive
    too short for a validation block builds train alone).

    Raises:
        GeoprepError: none of the three (lists the manifest's splits).
    """
    fs, root, name = filesystem(shards)
    splits = read_manifest_at(fs, root, name)["splits"]
    for split in ("test", "val"):
        if split in splits:
            return split
    if "train" in splits:
        logger.warning("the shards have no test or val split: evaluating on train, so the "
                       "scores are not held out (for a val split, build with --splits or a "
                       "--val-fraction above 0 over two or more blocks of 10 frames; --split "
                       "NAME picks another)")
        return "train"
    raise GeoprepError(f"no test, val or train split to evaluate; the manifest has "
                       f"{', '.join(sorted(splits)) or 'none'}: pass --split NAME", shards)


def run_evaluate(target: Path, shards: Path, split: str | None = None, caps: tuple[float, ...] = (80.0,),
                 crop: str = "garg", median_scaling: bool | None = None, out: Path | None = None,
                 batch_size: int = 4, pictures: int = 4, device: str = "cpu", progress: bool = True,
                 ground_truth: Path | None = None) -> EvaluateSummary:
    """Evaluate the checkpoint of ``target`` (a run folder or a ``.pt``) on ``split``.

    split None means :func:`default_split`; median_scaling None means: on for mono-trained
    runs, off for stereo (metric) ones. ground_truth: score against this annotated tree or
    npz (each sample's map, found by date, drive, frame and side) instead of the shards'
    depth.

    Raises:
        GeoprepError: a bad checkpoint, shards of another schema version, an unknown or
            empty split, or ground truth with no valid pixel anywhere.
    """
    split = split or default_split(shards)
    checkpoint = checkpoint_of(Path(target))
    model, config = load_model(checkpoint, torch.device(device))
    scaling = config.mode == "mono" if median_scaling is None else median_scaling
    options = {cap: EvalOptions(cap=cap, crop=crop, median_scaling=scaling) for cap in caps}
    data = ShardBatches(shards, split, batch_size, shuffle=False, drop_last=False,
                        views=config.mode, size=(config.width, config.height))
    run_dir = checkpoint.parent.parent if checkpoint.parent.name == CHECKPOINT_DIR else checkpoint.parent
    out = out or run_dir / "eval.json"
    per_cap: dict[float, list] = {cap: [] for cap in caps}
    written: list[Path] = []
    source = GroundTruthSource(ground_truth) if ground_truth is not None else None
    for raw in tqdm(data.dataset.batches(0), total=len(data), desc=f"evaluate {split}", disable=not progress):
        batch = training_batch(raw)
        depth = predict_depth(model, batch["image"].to(device), batch["K"].to(device), batch["baseline_m"].to(device))
        depth = depth[:, 0].cpu().numpy()
        gts = (native_ground_truth(batch["depth"].numpy(), batch["depth_size"].numpy()) if source is None
               else batch_ground_truth(source, raw))
        for cap in caps:
            per_cap[cap] += evaluate_batch(1.0 / depth, gts, options[cap], batch["mask"].numpy())
        for i, (pred, gt) in enumerate(zip(depth, gts)):
            if len(written) < pictures:
                path = out.parent / "eval" / f"{split}_{len(written):03d}.png"
                image = batch["image"][i].permute(1, 2, 0).numpy()
                write_png(path, qualitative_panel(image, pred, resample_sparse(gt, pred.shape)))
                written.append(path)
    try:
        results = {cap: aggregate(rows) for cap, rows in per_cap.items()}
    except ValueError as exc:
        raise GeoprepError(f"split {split!r}: {exc}", shards) from exc
    map_name = shards_category_map(shards) or config.category_map
    names = category_map(map_name).categories
    strange = sorted(c for r in results.values() for c in r.categories if c >= len(names))
    if strange:
        raise GeoprepError(f"masks hold category ids {strange[:5]} beyond category map {map_name} "
                           f"({len(names)} categories)", shards)
    name = f"{config.mode}{'+SIGL' if config.sigl else ''}"
    tables = []
    for cap, result in results.items():
        rows = [(name, "/", result.metrics)] + [("", names[c], m) for c, m in result.categories.items()]
        tables.append(format_table(rows, cap))
    report = {"checkpoint": str(checkpoint), "split": split, "crop": crop, "median_scaling": scaling,
              "category_map": map_name,
              "ground_truth": str(ground_truth) if ground_truth is not None else "shards",
              "config": json.loads(config.to_json()),
              "caps": {f"{cap:g}": {**asdict(r), "categories": {names[c]: m for c, m in r.categories.items()},
                                    "category_images": {names[c]: n for c, n in r.category_images.items()}}
                       for cap, r in results.items()}}
    atomic_write_text(out, json.dumps(report, indent=2, sort_keys=True) + "\n")
    return EvaluateSummary(results=results, table="\n\n".join(tables), eval_json=out, pictures=written)
