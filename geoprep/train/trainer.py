"""The training loop: a DepthNet, the objective, Adam, over a deterministic batch source,
with a run folder that can be resumed exactly.

Run folder (``out``): ``config.json``; ``steps.jsonl`` (one record per step: losses,
samples/s) and ``epochs.jsonl`` (epoch means, validation metrics); ``checkpoints/last.pt``
(also ``epoch_NNN.pt`` at each epoch end, the newest ``keep_checkpoints`` kept); ``loss_curve.png``; ``qualitative/epoch_NNN.png``.
A checkpoint holds the model and optimiser state dicts, the torch RNG state and the data
position (epoch, next batch), so a resumed run takes exactly the steps the uninterrupted
one would have taken, with the same weights after each.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from geoprep.errors import GeoprepError
from geoprep.evaluate.native import evaluate_batch, native_ground_truth
from geoprep.evaluate.protocol import EvalOptions, aggregate
from geoprep.io.atomic import atomic_write_text
from geoprep.io.preview import write_png
from geoprep.segment.categories import category_map
from geoprep.train.augment import flip_batch, flip_draw
from geoprep.train.batch import check_batch, to_device
from geoprep.train.checkpoint import (last_checkpoint, load_checkpoint, load_weights,
                                      prune_epoch_checkpoints, save_checkpoint)
from geoprep.train.config_check import check_config_values
from geoprep.train.distributed import autocast, barrier, grad_scaler, mean_over_ranks, placement, wrap
from geoprep.train.figures import loss_curve, qualitative_panel, resample_sparse
from geoprep.train.inference import predict_depth
from geoprep.train.model import DepthNet
from geoprep.train.objective import LossWeights, objective
from geoprep.train.runlog import read_jsonl, write_jsonl
from geoprep.train.sigl import REGIONS, SiglSpec
from geoprep.train.sigl_window import STRIDE, WINDOW
from geoprep.train.sources import BatchSource
from geoprep.train.tensorboard_log import TensorBoardLog

LR_SCHEDULES = ("constant", "step", "cosine")
"""``step``: lr for the first 3/4 of the run's total steps, lr * 0.1 after (monodepth2's
decay at epoch 15 of 20); ``cosine``: lr * (1 + cos(pi * step / total)) / 2."""
STEP_DECAY_AT, STEP_DECAY = 0.75, 0.1
DEFAULT_REGION = "category"
"""``--sigl-region``'s default: the paper's Eqs. 3-4. The two forms tie in the ablations
(pipelines/ablation_results.md; neither is shown to beat no SIGL); category is the paper's
text and leans lower, on 6 of the three ablations' 9 paired seeds (see docs/sigl.md)."""
RESUMABLE_CHANGES = frozenset({"epochs", "max_steps", "device", "precision", "checkpoint_every",
                               "keep_checkpoints"})
"""Config fields a resumed run may change; any other difference is refused."""
LEGACY_DEFAULTS = {"flip": False, "sigl_region": "category"}
"""What a config written before a field existed meant by it (no flips; the category form,
the only one before ``sigl_region``), whatever the field's default is today: such a run
keeps training as it did (and resumes)."""


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a run (written to ``config.json``).

    mode: ``stereo`` or ``mono``. sigl: SIGL on/off. sigl_region: ``window`` (the
    authors' published std ratios in sigl_window x sigl_window windows at stride
    sigl_stride, :mod:`geoprep.train.sigl_window`) or ``category`` (one variance per
    category region, the paper's Eqs. 3-4, :mod:`geoprep.train.sigl`). horizontal /
    vertical: category names (of ``category_map``, the map the masks were made with: the
    shards' manifest records it) regularised by L_HP / L_VP; both None take the map's
    defaults (``schemas/category_maps.json``: cityscapes flat / vehicle, construction).
    category_weights: name -> weight (others 1); None takes the form's default (window:
    the map's published weights, e.g. flat 1, construction 0.5, vehicle 0.5; category: all
    1). Defaults are resolved when the config is made, so config.json holds them. min_disp, max_disp, init_disp: the network's disparity range and its
    untrained output (fractions of width, see :class:`DepthNet`). sigl_weight: SIGL's
    overall weight; sigl_max_depth: SIGL's depth clamp (m); sigl_scale_invariant: each
    region's term divided by its mean squared depth (False: the paper's m^2, see
    :mod:`geoprep.train.sigl`). min_region_pixels: smallest
    region at the input size (scaled by 1/4 per scale). lr_weight, smoothness_weight: the
    regularisers. photometric_at_scale: view synthesis at each output's own size (Godard
    et al. 2017; learns faster on CPU budgets, see pipelines/ablation_results.md) instead
    of upsampling every output to the input (monodepth2). device: ``cpu`` or ``cuda``; precision: ``fp32``, ``bf16`` or ``fp16``
    (autocast forward, see :mod:`geoprep.train.distributed`). height, width: the input size the source must deliver. max_steps: stop
    after this many steps in all (a budget; None = all epochs). lr: Adam's learning rate;
    lr_schedule: ``constant``, ``step`` (x0.1 for the last quarter of the run's steps) or
    ``cosine`` (to 0 over the run's steps), see :data:`LR_SCHEDULES`; both are planned over the
    call's total steps (``max_steps``, else all epochs), so a run resumed with another
    ``max_steps`` re-plans them. flip: mirror half the training samples left-right
    (:mod:`geoprep.train.augment`; monodepth2's augmentation). checkpoint_every: steps.
    keep_checkpoints: how many ``epoch_NNN.pt`` to keep (the newest; ``last.pt`` always).
    """

    mode: str = "stereo"
    sigl: bool = True
    sigl_region: str = DEFAULT_REGION
    sigl_window: int = WINDOW
    sigl_stride: int = STRIDE
    horizontal: tuple[str, ...] | None = None
    vertical: tuple[str, ...] | None = None
    category_weights: dict[str, float] | None = None
    category_map: str = "cityscapes19"
    sigl_weight: float = 0.01
    sigl_max_depth: float = 80.0
    sigl_scale_invariant: bool = True
    min_region_pixels: int = 256
    lr_weight: float = 1.0
    smoothness_weight: float = 1e-3
    photometric_at_scale: bool = True
    min_disp: float = 0.001
    max_disp: float = 0.3
    init_disp: float = 0.01
    epochs: int = 1
    batch_size: int = 4
    height: int = 192
    width: int = 640
    lr: float = 1e-4
    lr_schedule: str = "step"
    flip: bool = True
    seed: int = 0
    device: str = "cpu"
    precision: str = "fp32"
    max_steps: int | None = None
    checkpoint_every: int = 200
    keep_checkpoints: int = 2

    def __post_init__(self) -> None:
        if self.lr_schedule not in LR_SCHEDULES:
            raise GeoprepError(f"lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got {self.lr_schedule!r}")
        if self.sigl_region not in REGIONS:
            raise GeoprepError(f"sigl_region must be one of {', '.join(REGIONS)}, got {self.sigl_region!r}")
        names = category_map(self.category_map)
        if self.horizontal is None and self.vertical is None:
            object.__setattr__(self, "horizontal", names.horizontal)
            object.__setattr__(self, "vertical", names.vertical)
        for key in ("horizontal", "vertical"):
            object.__setattr__(self, key, tuple(getattr(self, key) or ()))
        if self.category_weights is None:
            defaults = dict(names.sigl_weights) if self.sigl_region == "window" else {}
            chosen = (*self.horizontal, *self.vertical)
            object.__setattr__(self, "category_weights", {n: w for n, w in defaults.items() if n in chosen})

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2, sort_keys=True) + "\n"

    @classmethod
    def from_json(cls, text: str) -> TrainConfig:
        """The config of ``text`` (a checkpoint's or config.json's); a field it lacks takes
        its default, or its :data:`LEGACY_DEFAULTS` value (runs of earlier versions).

        Raises:
            GeoprepError: not a JSON object, an unknown field, or a value of the wrong
                type or range (:func:`check_config_values`); no path (the caller's).
        """
        try:
            data = json.loads(text)
        except (TypeError, ValueError) as exc:
            raise GeoprepError(f"config is not JSON ({exc})") from None
        if not isinstance(data, dict):
            raise GeoprepError(f"config is a JSON {type(data).__name__}, not an object")
        check_config_values(data, {f.name: str(f.type) for f in fields(cls)})
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise GeoprepError(f"config has unknown fields {sorted(unknown)}")
        for key in ("horizontal", "vertical"):
            if key in data:
                data[key] = tuple(data[key])
        return cls(**{**LEGACY_DEFAULTS, **data})

    @classmethod
    def of_checkpoint(cls, state: dict[str, Any], path: Path) -> TrainConfig:
        """The config a checkpoint (read by ``load_checkpoint``) holds.

        Raises:
            GeoprepError: naming ``path``: the config is not one (see :meth:`from_json`).
        """
        try:
            return cls.from_json(state["config"])
        except GeoprepError as error:
            raise GeoprepError(f"checkpoint's {error.reason}", path) from None

    def sigl_spec(self) -> SiglSpec | None:
        """The SIGL categories as ids of the category map, or None when SIGL is off."""
        if not self.sigl:
            return None
        names = category_map(self.category_map).categories
        unknown = [n for n in (*self.horizontal, *self.vertical, *self.category_weights) if n not in names]
        if unknown:
            raise GeoprepError(f"category map {self.category_map} (the masks' map) has no category "
                               f"{', '.join(unknown)}; its categories: {', '.join(names)}")
        try:
            return SiglSpec(horizontal=tuple(names.index(n) for n in self.horizontal),
                            vertical=tuple(names.index(n) for n in self.vertical),
                            weights={names.index(n): float(w) for n, w in self.category_weights.items()},
                            min_pixels=self.min_region_pixels, scale_invariant=self.sigl_scale_invariant,
                            region=self.sigl_region, window=self.sigl_window, stride=self.sigl_stride)
        except ValueError as exc:
            raise GeoprepError(str(exc)) from exc

    def loss_weights(self) -> LossWeights:
        return LossWeights(lr=self.lr_weight, smoothness=self.smoothness_weight, sigl=self.sigl_weight,
                           sigl_max_depth=self.sigl_max_depth, photometric_at_scale=self.photometric_at_scale)


@dataclass(frozen=True)
class TrainResult:
    """steps: global steps done; last_loss: mean total loss of the last epoch (or steps run
    this call); checkpoint: path of ``last.pt``."""

    steps: int
    last_loss: float
    checkpoint: Path


def learning_rate(config: TrainConfig, step: int, total: int) -> float:
    """The learning rate of step ``step`` (0-based) of ``total`` under ``config.lr_schedule``."""
    if config.lr_schedule == "constant" or total <= 0:
        return config.lr
    if config.lr_schedule == "step":
        return config.lr * (STEP_DECAY if step >= STEP_DECAY_AT * total else 1.0)
    return config.lr * 0.5 * (1.0 + math.cos(math.pi * min(step, total) / total))


def build_model(config: TrainConfig) -> DepthNet:
    """The run's network, initialised from ``config.seed``."""
    torch.manual_seed(config.seed)
    return DepthNet(outputs=2 if config.mode == "stereo" else 1, min_disp=config.min_disp, max_disp=config.max_disp,
                    init_disp=config.init_disp)


def _check_resumable(saved: TrainConfig, config: TrainConfig, path: Path) -> None:
    a, b = asdict(saved), asdict(config)
    changed = sorted(k for k in a if a[k] != b[k] and k not in RESUMABLE_CHANGES)
    if changed:
        raise GeoprepError(f"cannot resume with a different {', '.join(changed)} (saved: "
                           + ", ".join(f"{k}={a[k]!r}" for k in changed) + ")", path)


def validation_metrics(model: DepthNet, batches: list[dict[str, torch.Tensor]], mono: bool,
                       device: torch.device) -> dict[str, float]:
    """Mean Table 1 metrics over batches holding ``depth`` (native-size ground truth; no
    crop, cap 80 m, median scaling for mono)."""
    options = EvalOptions(crop="none", median_scaling=mono)
    results = []
    for batch in batches:
        depth = predict_depth(model, batch["image"].to(device), batch["K"].to(device), batch["baseline_m"].to(device))
        results += evaluate_batch(1.0 / depth[:, 0].cpu().numpy(), _ground_truth(batch), options)
    return aggregate(results).metrics


def _ground_truth(batch: dict[str, torch.Tensor]) -> list[np.ndarray]:
    size = batch.get("depth_size")
    return native_ground_truth(batch["depth"].numpy(), None if size is None else size.numpy())


def write_qualitative(path: Path, model: DepthNet, batch: dict[str, torch.Tensor], device: torch.device,
                      count: int = 4) -> np.ndarray:
    """Fig. 3-style rows for the first ``count`` samples of ``batch``, written to ``path``;
    returns them, (H, W, 3) uint8 BGR."""
    depth = predict_depth(model, batch["image"][:count].to(device), batch["K"][:count].to(device),
                          batch["baseline_m"][:count].to(device))[:, 0].cpu().numpy()
    images = batch["image"][:count].permute(0, 2, 3, 1).numpy()
    size = images.shape[1:3]
    gts = ([resample_sparse(d, size) for d in _ground_truth(batch)[:count]] if "depth" in batch
           else [None] * len(images))
    panel = np.concatenate([qualitative_panel(im, d, gt) for im, d, gt in zip(images, depth, gts)], 0)
    write_png(path, panel)
    return panel


def term_name(key: str, categories: tuple[str, ...]) -> str:
    """A loss term's log name: ``sigl/<id>`` becomes ``sigl/<category name>``."""
    head, _, tail = key.partition("/")
    return f"sigl/{categories[int(tail)]}" if head == "sigl" and tail.isdigit() else key


def _plot(out: Path, steps: list[dict[str, Any]]) -> None:
    keys = [k for k in ("total", "photometric", "lr_consistency", "smoothness", "sigl") if any(k in r for r in steps)]
    img = loss_curve([r["step"] for r in steps], {k: [r.get(k, float("nan")) for r in steps] for k in keys})
    write_png(out / "loss_curve.png", img)


def train(config: TrainConfig, source: BatchSource, out: Path, resume: bool = False,
          val_batches: list[dict[str, torch.Tensor]] | None = None, progress: bool = True,
          logger: str = "jsonl") -> TrainResult:
    """Train (or resume) a run in folder ``out``.

    Args:
        source: the training batches (see :mod:`geoprep.train.sources`).
        val_batches: batches with ``depth`` for per-epoch metrics and the qualitative
            pictures (the first batch); None skips both.
        resume: continue from ``out/checkpoints/last.pt``; refused if the config differs
            beyond :data:`RESUMABLE_CHANGES`.
        logger: ``jsonl`` (the run folder's logs, always written) or ``tensorboard``
            (also event files, :mod:`geoprep.train.tensorboard_log`).

    Raises:
        GeoprepError: a bad config, batch or checkpoint; an existing run without
            ``resume``; a source with no batches.
    """
    out = Path(out)
    last = last_checkpoint(out)
    ckpt_dir = last.parent
    if len(source) == 0:
        raise GeoprepError("the training source has no batches (fewer samples than --batch-size?)")
    where = placement(config.device)
    device = where.device
    spec, weights = config.sigl_spec(), config.loss_weights()
    names = category_map(config.category_map).categories
    model = build_model(config).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    scaler = grad_scaler(where, config.precision)
    forward_context = autocast(where, config.precision)
    epoch0, batch0, step = 0, 0, 0
    steps_log: list[dict[str, Any]] = []
    epochs_log: list[dict[str, Any]] = []
    if resume:
        state = load_checkpoint(last, map_location=device)
        _check_resumable(TrainConfig.of_checkpoint(state, last), config, last)
        load_weights(model, state["model"], last)
        try:
            optimizer.load_state_dict(state["optimizer"])
            torch.set_rng_state(state["rng"].cpu())
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise GeoprepError(f"checkpoint's optimizer or rng state does not fit: "
                               f"{' '.join(str(exc).split())[:200]}", last) from None
        if "scaler" in state:
            scaler.load_state_dict(state["scaler"])
        epoch0, batch0, step = int(state["epoch"]), int(state["batch"]), int(state["step"])
        steps_log = [r for r in read_jsonl(out / "steps.jsonl") if r["step"] <= step]
        epochs_log = [r for r in read_jsonl(out / "epochs.jsonl") if r["epoch"] < epoch0]
    elif last.exists():
        raise GeoprepError("a run is already here; pass --resume to continue it or choose another --out", out)
    barrier(where)  # every rank has checked the folder before rank 0 writes to it
    if where.main:
        atomic_write_text(out / "config.json", config.to_json())
    net = wrap(model, where)
    board = (TensorBoardLog(out, asdict(config), step if resume else None)
             if logger == "tensorboard" and where.main else None)

    def checkpoint(epoch: int, batch: int, *extra: Path) -> None:
        if not where.main:
            return
        state = {"model": model.state_dict(), "optimizer": optimizer.state_dict(), "rng": torch.get_rng_state(),
                 "epoch": epoch, "batch": batch, "step": step, "config": config.to_json()}
        if scaler.is_enabled():
            state["scaler"] = scaler.state_dict()
        for path in (last, *extra):
            save_checkpoint(path, state)
        write_jsonl(out / "steps.jsonl", steps_log)
        write_jsonl(out / "epochs.jsonl", epochs_log)
        _plot(out, steps_log)
        if board is not None:
            board.flush()

    net.train()
    total_steps = config.epochs * len(source) if config.max_steps is None else min(
        config.max_steps, config.epochs * len(source))
    checked = False
    stopped = False
    epoch, position = epoch0, batch0
    for epoch in range(epoch0, config.epochs):
        start = batch0 if epoch == epoch0 else 0
        position = start
        bar = tqdm(total=len(source), initial=start, desc=f"epoch {epoch + 1}/{config.epochs}",
                   disable=not progress or not where.main, unit="batch", leave=False)
        for position, batch in enumerate(source.batches(epoch, start), start):
            if config.max_steps is not None and step >= config.max_steps:
                stopped = True
                break
            if not checked:
                check_batch(batch, config.mode, config.sigl)
                if tuple(batch["image"].shape[-2:]) != (config.height, config.width):
                    raise GeoprepError(f"batches are {tuple(batch['image'].shape[-2:])}, the config says "
                                       f"{(config.height, config.width)}")
                checked = True
            tic = time.perf_counter()
            for group in optimizer.param_groups:
                group["lr"] = learning_rate(config, step, total_steps)
            batch = to_device(batch, device)
            if config.flip:  # drawn for the global batch: each rank takes its rows
                b = batch["image"].shape[0]
                draw = flip_draw(config.seed, step, b * where.world)
                batch = flip_batch(batch, draw[where.rank * b:(where.rank + 1) * b])
            with forward_context:
                disparities = net(batch["image"])
            terms = objective([d.float() for d in disparities], batch, weights, spec)
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(terms["total"]).backward()
            scaler.step(optimizer)
            scaler.update()
            step += 1
            logged = mean_over_ranks(terms, where)
            rate = batch["image"].shape[0] * where.world / (time.perf_counter() - tic)
            steps_log.append({"step": step, "epoch": epoch, "batch": position,
                              **{term_name(k, names): v.item() for k, v in logged.items()},
                              "samples_per_s": rate})
            if board is not None:
                board.step(step, steps_log[-1], optimizer.param_groups[0]["lr"])
            bar.update(1)
            bar.set_postfix(loss=f"{steps_log[-1]['total']:.4f}", samples_s=f"{rate:.1f}")
            if step % config.checkpoint_every == 0:
                checkpoint(epoch, position + 1)
        else:
            position = len(source)
        bar.close()
        if stopped:
            break
        this_epoch = [r for r in steps_log if r["epoch"] == epoch]
        record: dict[str, Any] = {"epoch": epoch, "step": step, "steps": len(this_epoch)}
        for key in this_epoch[0] if this_epoch else ():
            if key not in ("step", "epoch", "batch"):
                record[key] = float(np.mean([r[key] for r in this_epoch]))
        panel = None
        if val_batches and where.main:
            record.update({f"val/{k}": v for k, v in
                           validation_metrics(model, val_batches, config.mode == "mono", device).items()})
            panel = write_qualitative(out / "qualitative" / f"epoch_{epoch + 1:03d}.png", model, val_batches[0],
                                      device)
        epochs_log.append(record)
        if board is not None:
            board.epoch(step, record, panel)
        checkpoint(epoch + 1, 0, ckpt_dir / f"epoch_{epoch + 1:03d}.pt")
        if where.main:
            prune_epoch_checkpoints(ckpt_dir, config.keep_checkpoints)
    if stopped or not epochs_log or epochs_log[-1]["step"] != step:
        checkpoint(epoch, position)
    if board is not None:
        board.close()
    barrier(where)
    recent = [r["total"] for r in steps_log[-max(len(source), 1):]]
    return TrainResult(steps=step, last_loss=float(np.mean(recent)) if recent else float("nan"), checkpoint=last)
