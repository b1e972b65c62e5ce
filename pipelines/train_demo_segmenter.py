#!/usr/bin/env python3
"""Train geoprep's demo segmenter on synthetic drives and export it to ONNX.

The demo chain (``geoprep demo`` -> ``geoprep segment --model
geoprep/models/demo_segmenter.onnx``) needs a segmentation model that runs with no
download. This script makes one: it renders training drives with ``run_synth`` (seeds
never used by the demo or the tests), trains a small fully-convolutional encoder-decoder
on full-resolution random crops of their ``labels_02`` (Cityscapes train ids), exports it
with its preprocessing as ONNX metadata and reports its pixel accuracy on a held-out
drive at the full 1242x375. Deterministic for the seed (fixed threads, deterministic
algorithms); about 7 minutes on 2 CPU cores.

    .venv/bin/python pipelines/train_demo_segmenter.py          # writes the committed model
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from geoprep.segment.categories import VOID, category_map  # noqa: E402
from geoprep.segment.onnx_export import export_onnx, max_abs_difference  # noqa: E402
from geoprep.stages.synth import run_synth  # noqa: E402

NUM_CLASSES = 19
STRIDE = 8
"""The network's output stride: inputs must be a multiple of it (``pad_multiple``)."""
SCALE = 1.0 / 255.0
CATEGORY_MAP = "cityscapes19"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line (see ``--help``)."""
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0] + " Renders training drives and a held-out "
        "drive with geoprep's synthesiser, trains on random full-resolution crops with "
        "cross-entropy and Adam, exports with dynamic height and width, and prints the "
        "held-out pixel accuracy (19 classes and the 7 categories of cityscapes19), "
        "the training time and the file size.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--out", type=Path, default=REPO / "geoprep/models/demo_segmenter.onnx",
                        help="the ONNX file to write")
    parser.add_argument("--data", type=Path, default=None,
                        help="folder for the synthetic drives (kept; re-used when re-run with "
                             "the same options); default: a temporary folder")
    parser.add_argument("--train-seeds", type=int, nargs="+", default=list(range(1, 7)),
                        help="synth seeds of the training drives (the demo uses seed 0)")
    parser.add_argument("--heldout-seed", type=int, default=1000,
                        help="synth seed of the held-out drive (not a training seed)")
    parser.add_argument("--frames", type=int, default=12, help="frames per training drive")
    parser.add_argument("--heldout-frames", type=int, default=6, help="frames of the held-out drive")
    parser.add_argument("--size", type=int, nargs=2, default=(1242, 375), metavar=("W", "H"),
                        help="rendered frame size (the model is evaluated at this size)")
    parser.add_argument("--crop", type=int, nargs=2, default=(256, 256), metavar=("W", "H"),
                        help="training crop size (multiples of the stride, 8)")
    parser.add_argument("--batch", type=int, default=8, help="crops per step")
    parser.add_argument("--steps", type=int, default=500, help="optimiser steps")
    parser.add_argument("--lr", type=float, default=3e-3, help="peak Adam learning rate "
                        "(one-cycle schedule)")
    parser.add_argument("--widths", type=int, nargs=4, default=(16, 24, 48, 64),
                        metavar=("C0", "C1", "C2", "C3"),
                        help="channels at strides 1, 2, 4 and 8")
    parser.add_argument("--seed", type=int, default=0, help="torch and crop sampling seed")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    args = parser.parse_args(argv)
    if args.heldout_seed in args.train_seeds:
        parser.error("--heldout-seed must not be one of --train-seeds")
    if any(c % STRIDE for c in args.crop):
        parser.error(f"--crop sizes must be multiples of {STRIDE}")
    return args


def conv_bn_relu(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    """3x3 convolution (no bias), BatchNorm, ReLU: (N, cin, H, W) -> (N, cout, H/s, W/s)."""
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, dilation, dilation, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class DemoSegmenter(nn.Module):
    """A small U-Net: encoder at strides 1, 2, 4, 8 (dilated 3x3 convolutions at stride 8
    for a ~300 px receptive field), bilinear upsampling with skip connections back to
    stride 1, a 1x1 classifier.

    Maps (N, 3, H, W) normalised images, H and W multiples of :data:`STRIDE`, to
    (N, 19, H, W) logits.
    """

    def __init__(self, widths: tuple[int, int, int, int] = (16, 24, 48, 64),
                 num_classes: int = NUM_CLASSES):
        super().__init__()
        c0, c1, c2, c3 = widths
        self.enc0 = conv_bn_relu(3, c0)
        self.enc1 = nn.Sequential(conv_bn_relu(c0, c1, 2), conv_bn_relu(c1, c1))
        self.enc2 = nn.Sequential(conv_bn_relu(c1, c2, 2), conv_bn_relu(c2, c2))
        self.enc3 = nn.Sequential(conv_bn_relu(c2, c3, 2), conv_bn_relu(c3, c3),
                                  *(conv_bn_relu(c3, c3, dilation=d) for d in (2, 4, 8)))
        self.dec2 = conv_bn_relu(c3 + c2, c2)
        self.dec1 = conv_bn_relu(c2 + c1, c1)
        self.dec0 = conv_bn_relu(c1 + c0, c0)
        self.head = nn.Conv2d(c0, num_classes, 1)

    @staticmethod
    def _up_cat(coarse: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        """(N, a, h, w), (N, b, 2h, 2w) -> (N, a + b, 2h, 2w)."""
        up = F.interpolate(coarse, scale_factor=2.0, mode="bilinear", align_corners=False)
        return torch.cat([up, skip], 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x0 = self.enc0(x)
        x1 = self.enc1(x0)
        x2 = self.enc2(x1)
        y = self.enc3(x2)
        y = self.dec2(self._up_cat(y, x2))
        y = self.dec1(self._up_cat(y, x1))
        y = self.dec0(self._up_cat(y, x0))
        return self.head(y)


def fold_batchnorm(model: nn.Module) -> nn.Module:
    """``model`` (eval mode) with every Conv2d+BatchNorm2d pair fused into one Conv2d."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    model.eval()
    for module in model.modules():
        if isinstance(module, nn.Sequential) and len(module) == 3 \
                and isinstance(module[1], nn.BatchNorm2d):
            module[0] = fuse_conv_bn_eval(module[0], module[1])
            module[1] = nn.Identity()
    return model


def render_drive(root: Path, seed: int, frames: int, size: tuple[int, int]
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Synthesise drive ``seed`` under ``root/seed_<seed>`` and load camera 2.

    Returns (F, H, W, 3) uint8 RGB images and (F, H, W) uint8 train-id labels.
    """
    summary = run_synth(root / f"seed_{seed}", frames=frames, size=size, seed=seed,
                        progress=False)
    images, labels = [], []
    for frame in range(frames):
        name = f"{frame:010d}.png"
        bgr = cv2.imread(str(summary.drive_dir / "image_02" / "data" / name), cv2.IMREAD_COLOR)
        images.append(bgr[..., ::-1])
        labels.append(cv2.imread(str(summary.truth_dir / "labels_02" / name),
                                 cv2.IMREAD_UNCHANGED))
    return np.stack(images), np.stack(labels)


def render_drives(root: Path, seeds: list[int], frames: int, size: tuple[int, int]
                  ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`render_drive` for each seed, concatenated: (S*F, H, W, 3), (S*F, H, W)."""
    drives = [render_drive(root, seed, frames, size) for seed in seeds]
    return np.concatenate([d[0] for d in drives]), np.concatenate([d[1] for d in drives])


def channel_stats(images: np.ndarray) -> tuple[list[float], list[float]]:
    """Per-channel mean and std of (N, H, W, 3) uint8 images after :data:`SCALE`, rounded."""
    pixels = images.reshape(-1, 3)[::97].astype(np.float64) * SCALE
    return ([round(float(v), 4) for v in pixels.mean(0)],
            [round(float(v), 4) for v in pixels.std(0)])


def to_input(images: np.ndarray, mean: list[float], std: list[float]) -> torch.Tensor:
    """(N, H, W, 3) uint8 RGB -> (N, 3, H, W) float32 ``(x * SCALE - mean) / std``."""
    x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() * SCALE
    return (x - torch.tensor(mean).view(1, 3, 1, 1)) / torch.tensor(std).view(1, 3, 1, 1)


def random_crops(images: np.ndarray, labels: np.ndarray, crop: tuple[int, int], count: int,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``count`` random (crop_h, crop_w) crops, each flipped left-right with p = 0.5.

    (N, H, W, 3), (N, H, W) -> (count, ch, cw, 3), (count, ch, cw).
    """
    cw, ch = crop
    n, h, w = labels.shape
    picks = rng.integers(0, n, count)
    tops, lefts = rng.integers(0, h - ch + 1, count), rng.integers(0, w - cw + 1, count)
    flips = rng.random(count) < 0.5
    out_img, out_lab = [], []
    for i, top, left, flip in zip(picks, tops, lefts, flips):
        step = -1 if flip else 1
        window = (slice(top, top + ch), slice(left, left + cw))
        out_img.append(images[i][window][:, ::step])
        out_lab.append(labels[i][window][:, ::step])
    return np.stack(out_img), np.stack(out_lab)


def train(model: DemoSegmenter, images: np.ndarray, labels: np.ndarray,
          mean: list[float], std: list[float], args: argparse.Namespace) -> float:
    """Train ``model`` in place (Adam, one-cycle learning rate, cross-entropy ignoring
    void); returns the seconds taken. images (N, H, W, 3) RGB, labels (N, H, W)."""
    rng = np.random.default_rng(args.seed)
    optimiser = torch.optim.Adam(model.parameters(), lr=args.lr)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, max_lr=args.lr,
                                                   total_steps=args.steps, pct_start=0.15)
    model.train()
    start = time.perf_counter()
    for step in range(args.steps):
        crop_img, crop_lab = random_crops(images, labels, tuple(args.crop), args.batch, rng)
        logits = model(to_input(crop_img, mean, std))
        loss = F.cross_entropy(logits, torch.from_numpy(crop_lab).long(), ignore_index=VOID)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
        if step % 50 == 0 or step == args.steps - 1:
            print(f"  step {step:4d}  loss {loss.item():.4f}  "
                  f"{time.perf_counter() - start:6.1f} s", flush=True)
    return time.perf_counter() - start


def pad_to_multiple(x: torch.Tensor, multiple: int = STRIDE) -> torch.Tensor:
    """(N, C, H, W) -> (N, C, H', W'), H' and W' rounded up to ``multiple`` by repeating
    the last row and column (as the raw image's edge pixels)."""
    h, w = x.shape[-2:]
    return F.pad(x, (0, -w % multiple, 0, -h % multiple), mode="replicate")


def predict(model: nn.Module, images: np.ndarray, mean: list[float], std: list[float]
            ) -> np.ndarray:
    """(N, H, W, 3) uint8 RGB -> (N, H, W) uint8 train ids, frame by frame at full size."""
    model.eval()
    out = []
    with torch.no_grad():
        for image in images:
            x = to_input(image[None], mean, std)
            logits = model(pad_to_multiple(x))
            out.append(logits[0, :, :image.shape[0], :image.shape[1]].argmax(0).byte().numpy())
    return np.stack(out)


def pixel_accuracy(pred: np.ndarray, truth: np.ndarray) -> float:
    """Share of non-void pixels where ``pred`` equals ``truth`` (same-shape uint8 arrays)."""
    valid = truth != VOID
    return float(np.mean(pred[valid] == truth[valid]))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    torch.use_deterministic_algorithms(True)
    size = tuple(args.size)
    with tempfile.TemporaryDirectory() as tmp:
        root = args.data or Path(tmp)
        start = time.perf_counter()
        images, labels = render_drives(root, args.train_seeds, args.frames, size)
        held_images, held_labels = render_drive(root, args.heldout_seed, args.heldout_frames,
                                                size)
        print(f"rendered {len(images)} training + {len(held_images)} held-out frames "
              f"{size[0]}x{size[1]} in {time.perf_counter() - start:.1f} s")
    mean, std = channel_stats(images)
    model = DemoSegmenter(tuple(args.widths))
    print(f"model: {sum(p.numel() for p in model.parameters())} parameters; "
          f"mean {mean}, std {std}")
    seconds = train(model, images, labels, mean, std, args)
    model = fold_batchnorm(model)
    pred = predict(model, held_images, mean, std)
    categories = category_map(CATEGORY_MAP)
    example = pad_to_multiple(to_input(held_images[:1], mean, std))
    export_onnx(model, example, args.out, {
        "color_order": "RGB", "scale": SCALE, "mean": mean, "std": std,
        "category_map": CATEGORY_MAP, "pad_multiple": STRIDE, "output": "logits"})
    print(f"training: {args.steps} steps in {seconds:.1f} s ({seconds / 60:.1f} min)")
    print(f"held-out (seed {args.heldout_seed}, {len(held_images)} frames {size[0]}x{size[1]}): "
          f"pixel accuracy {100 * pixel_accuracy(pred, held_labels):.2f}% (19 classes), "
          f"{100 * pixel_accuracy(categories.to_categories(pred), categories.to_categories(held_labels)):.2f}% "
          f"(7 categories)")
    print(f"ONNX: {args.out} ({args.out.stat().st_size / 1024:.0f} KiB), max |ORT - torch| "
          f"logit {max_abs_difference(args.out, model, example):.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
