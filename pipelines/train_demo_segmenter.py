#!/usr/bin/env python3
"""Train geoprep's demo segmenter on synthetic drives and export it to ONNX.

The demo chain (``geoprep segment --model geoprep/models/demo_segmenter.onnx``) needs a
segmentation model that runs with no download. This script makes it: it renders
training drives with ``run_synth`` (seeds that the demo, seed 0, and the tests never
use), trains a small fully-convolutional encoder-decoder on random full-resolution
crops of their camera-2 labels (Cityscapes train ids), exports it with its
preprocessing in the ONNX metadata, and measures its pixel accuracy on held-out drives
at the full 1242x375. Deterministic for the seed. About 15 minutes on 2 idle CPU cores
(the committed model took 34 minutes on cores shared with other jobs).

    .venv/bin/python pipelines/train_demo_segmenter.py      # rewrites the committed model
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
CATEGORY_MAP = "cityscapes19"
STRIDE = 16
"""The network's coarsest stride: input H and W must be multiples (``pad_multiple``)."""
LOGIT_STRIDE = 4
"""The classifier runs at 1/4 resolution; ``forward`` upsamples its logits bilinearly."""
SCALE = 1.0 / 255.0
DILATIONS = (2, 4, 8, 16)
"""Dilations of the stride-16 context blocks: a receptive field of ~1000 px, so that a
car filling a third of the frame is seen with the road around it."""


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line (see ``--help``)."""
    parser = argparse.ArgumentParser(
        prog="train_demo_segmenter.py",
        description="Train the demo segmenter (geoprep/models/demo_segmenter.onnx) on "
        "synthetic drives and export it. Renders training and held-out drives with "
        "geoprep's synthesiser, trains on random full-resolution crops (cross-entropy "
        "against the labels' area fractions at the classifier's 1/4 resolution, Adam, "
        "one-cycle learning rate), folds BatchNorm, exports ONNX with dynamic height and "
        "width and the preprocessing metadata, and prints the held-out pixel accuracy "
        "(19 train ids and the 7 cityscapes19 categories), the training time and the "
        "file size. Same options, same model.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--out", type=Path, default=REPO / "geoprep/models/demo_segmenter.onnx",
                        help="the ONNX file to write")
    parser.add_argument("--data", type=Path, default=None,
                        help="folder to render the drives into (kept); default: a temporary "
                             "folder")
    parser.add_argument("--train-seeds", type=int, nargs="+", default=list(range(1, 17)),
                        metavar="SEED", help="synth seeds of the training drives")
    parser.add_argument("--frames", type=int, default=6, help="frames per training drive")
    parser.add_argument("--heldout-seeds", type=int, nargs="+", default=[1000, 1001, 1002, 1003, 1004, 1005],
                        metavar="SEED", help="synth seeds of the held-out drives (none may be "
                                             "a training seed)")
    parser.add_argument("--heldout-frames", type=int, default=6, help="frames per held-out drive")
    parser.add_argument("--size", type=int, nargs=2, default=(1242, 375), metavar=("W", "H"),
                        help="rendered frame size; the model is evaluated at this size")
    parser.add_argument("--crop", type=int, nargs=2, default=(368, 368), metavar=("W", "H"),
                        help=f"training crop size (multiples of {STRIDE}, at most --size)")
    parser.add_argument("--batch", type=int, default=4, help="crops per step")
    parser.add_argument("--steps", type=int, default=2400, help="optimiser steps")
    parser.add_argument("--lr", type=float, default=3e-3, help="peak learning rate")
    parser.add_argument("--widths", type=int, nargs=4, default=(16, 32, 64, 64),
                        metavar=("C2", "C4", "C8", "C16"), help="channels at strides 2, 4, 8, 16")
    parser.add_argument("--seed", type=int, default=0, help="torch and crop sampling seed")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    args = parser.parse_args(argv)
    if set(args.heldout_seeds) & set(args.train_seeds):
        parser.error("a held-out seed is also a training seed")
    if any(c % STRIDE for c in args.crop) or any(c > s for c, s in zip(args.crop, args.size)):
        parser.error(f"--crop must be multiples of {STRIDE} and fit in --size")
    return args


def conv_bn_relu(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    """3x3 convolution (no bias), BatchNorm, ReLU: (N, cin, H, W) -> (N, cout, H/s, W/s)."""
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, dilation, dilation, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


def upsample(x: torch.Tensor, factor: int) -> torch.Tensor:
    """(N, C, h, w) -> (N, C, factor*h, factor*w), bilinear (half-pixel centres)."""
    return F.interpolate(x, scale_factor=float(factor), mode="bilinear", align_corners=False)


class DemoSegmenter(nn.Module):
    """A small U-Net. Encoder: two 3x3 conv blocks at each of strides 2, 4, 8 and 16
    (the first strided), four more at 16 dilated by :data:`DILATIONS`;
    decoder: upsample x2, concatenate the skip, one conv block, at strides 8 and 4; a 1x1
    classifier at stride 4, its logits upsampled x4.

    Maps (N, 3, H, W) normalised images, H and W multiples of :data:`STRIDE`, to
    (N, 19, H, W) logits (:meth:`coarse_logits`: (N, 19, H/4, W/4)).
    """

    def __init__(self, widths: tuple[int, int, int, int] = (16, 32, 64, 64)):
        super().__init__()
        c2, c4, c8, c16 = widths
        self.enc2 = nn.Sequential(conv_bn_relu(3, c2, 2), conv_bn_relu(c2, c2))
        self.enc4 = nn.Sequential(conv_bn_relu(c2, c4, 2), conv_bn_relu(c4, c4))
        self.enc8 = nn.Sequential(conv_bn_relu(c4, c8, 2), conv_bn_relu(c8, c8))
        self.enc16 = nn.Sequential(conv_bn_relu(c8, c16, 2), conv_bn_relu(c16, c16),
                                   *(conv_bn_relu(c16, c16, dilation=d) for d in DILATIONS))
        self.dec8 = conv_bn_relu(c16 + c8, c8)
        self.dec4 = conv_bn_relu(c8 + c4, c4)
        self.head = nn.Conv2d(c4, NUM_CLASSES, 1)

    def coarse_logits(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) -> (N, 19, H/4, W/4) logits."""
        x4 = self.enc4(self.enc2(x))
        x8 = self.enc8(x4)
        y = self.dec8(torch.cat([upsample(self.enc16(x8), 2), x8], 1))
        y = self.dec4(torch.cat([upsample(y, 2), x4], 1))
        return self.head(y)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) -> (N, 19, H, W) logits."""
        return upsample(self.coarse_logits(x), LOGIT_STRIDE)


def fold_batchnorm(model: nn.Module) -> nn.Module:
    """``model`` in eval mode with each conv block's BatchNorm folded into its conv."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    model.eval()
    for block in model.modules():
        if isinstance(block, nn.Sequential) and len(block) == 3 \
                and isinstance(block[1], nn.BatchNorm2d):
            block[0] = fuse_conv_bn_eval(block[0], block[1])
            block[1] = nn.Identity()
    return model


def render_drives(root: Path, seeds: list[int], frames: int, size: tuple[int, int]
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Synthesise one drive per seed under ``root/seed_<seed>`` and load camera 2.

    Returns (S*F, H, W, 3) uint8 RGB images and (S*F, H, W) uint8 train-id labels.
    """
    images, labels = [], []
    for seed in seeds:
        drive = run_synth(root / f"seed_{seed}", frames=frames, size=size, seed=seed,
                          progress=False)
        for frame in range(frames):
            name = f"{frame:010d}.png"
            bgr = cv2.imread(str(drive.drive_dir / "image_02" / "data" / name), cv2.IMREAD_COLOR)
            images.append(bgr[..., ::-1])
            labels.append(cv2.imread(str(drive.truth_dir / "labels_02" / name),
                                     cv2.IMREAD_UNCHANGED))
    return np.stack(images), np.stack(labels)


def channel_stats(images: np.ndarray) -> tuple[list[float], list[float]]:
    """Per-channel mean and std (4 decimals) of (N, H, W, 3) uint8 images times SCALE."""
    pixels = images.reshape(-1, 3)[::101].astype(np.float64) * SCALE
    return ([round(float(v), 4) for v in pixels.mean(0)],
            [round(float(v), 4) for v in pixels.std(0)])


def to_input(images: np.ndarray, mean: list[float], std: list[float]) -> torch.Tensor:
    """(N, H, W, 3) uint8 RGB -> contiguous (N, 3, H, W) float32 (x * SCALE - mean) / std."""
    x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() * SCALE
    x = (x - torch.tensor(mean).view(1, 3, 1, 1)) / torch.tensor(std).view(1, 3, 1, 1)
    return x.contiguous()


def area_targets(labels: np.ndarray) -> torch.Tensor:
    """(N, H, W) uint8 train ids -> (N, 19, H/4, W/4) float32: each class's share of every
    4x4 cell (void counts for no class), the targets of :meth:`coarse_logits`."""
    ids = torch.from_numpy(labels).long()
    one_hot = (ids[:, None] == torch.arange(NUM_CLASSES).view(1, -1, 1, 1)).float()
    return F.avg_pool2d(one_hot, LOGIT_STRIDE)


def random_crops(images: np.ndarray, labels: np.ndarray, crop: tuple[int, int], count: int,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``count`` random crops of size ``crop`` (W, H), each mirrored left-right with p 0.5.

    (N, H, W, 3), (N, H, W) -> (count, crop_h, crop_w, 3), (count, crop_h, crop_w).
    """
    width, height = crop
    n, h, w = labels.shape
    picks, flips = rng.integers(0, n, count), rng.random(count) < 0.5
    tops, lefts = rng.integers(0, h - height + 1, count), rng.integers(0, w - width + 1, count)
    crops_img, crops_lab = [], []
    for i, top, left, flip in zip(picks, tops, lefts, flips):
        rows, cols = slice(top, top + height), slice(left, left + width)
        step = -1 if flip else 1
        crops_img.append(images[i, rows, cols][:, ::step])
        crops_lab.append(labels[i, rows, cols][:, ::step])
    return np.stack(crops_img), np.stack(crops_lab)


def train(model: DemoSegmenter, images: np.ndarray, labels: np.ndarray, mean: list[float],
          std: list[float], args: argparse.Namespace) -> float:
    """Train ``model`` in place on (N, H, W, 3) RGB images and (N, H, W) labels; returns
    the seconds taken."""
    rng = np.random.default_rng(args.seed)
    optimiser = torch.optim.Adam(model.parameters(), lr=args.lr)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, max_lr=args.lr,
                                                   total_steps=args.steps, pct_start=0.15)
    model.train()
    start = time.perf_counter()
    for step in range(args.steps):
        crop_img, crop_lab = random_crops(images, labels, tuple(args.crop), args.batch, rng)
        logits = model.coarse_logits(to_input(crop_img, mean, std))
        loss = F.cross_entropy(logits, area_targets(crop_lab))
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
        if step % 200 == 0 or step == args.steps - 1:
            print(f"  step {step:4d}/{args.steps}  loss {loss.item():.4f}  "
                  f"{time.perf_counter() - start:5.0f} s", flush=True)
    return time.perf_counter() - start


def pad_to_multiple(x: torch.Tensor, multiple: int = STRIDE) -> torch.Tensor:
    """(N, C, H, W) -> (N, C, H', W') with H', W' rounded up to ``multiple``, the last row
    and column repeated (the same as padding the raw image by its edge pixels)."""
    h, w = x.shape[-2:]
    return F.pad(x, (0, -w % multiple, 0, -h % multiple), mode="replicate")


def predict(model: nn.Module, images: np.ndarray, mean: list[float], std: list[float]
            ) -> np.ndarray:
    """(N, H, W, 3) uint8 RGB -> (N, H, W) uint8 train ids, one full frame at a time."""
    model.eval()
    h, w = images.shape[1:3]
    with torch.no_grad():
        return np.stack([model(pad_to_multiple(to_input(image[None], mean, std)))
                         [0, :, :h, :w].argmax(0).byte().numpy() for image in images])


def pixel_accuracy(pred: np.ndarray, truth: np.ndarray) -> float:
    """Share of the non-void ``truth`` pixels that ``pred`` (same shape) gets right."""
    valid = truth != VOID
    return float(np.mean(pred[valid] == truth[valid]))


def report_accuracy(pred: np.ndarray, truth: np.ndarray, seeds: list[int]) -> None:
    """Print the accuracy of (S*F, H, W) ``pred`` against ``truth``: 19 classes and 7
    categories over all frames, and per drive (``seeds``, F frames each)."""
    categories = category_map(CATEGORY_MAP)
    total = pixel_accuracy(pred, truth)
    grouped = pixel_accuracy(categories.to_categories(pred), categories.to_categories(truth))
    per_drive = ", ".join(f"{seed}: {100 * pixel_accuracy(p, t):.2f}%" for seed, p, t in
                          zip(seeds, np.split(pred, len(seeds)), np.split(truth, len(seeds))))
    h, w = truth.shape[1:]
    print(f"held-out pixel accuracy ({len(truth)} frames {w}x{h}, void excluded): "
          f"{100 * total:.2f}% (19 classes), {100 * grouped:.2f}% (7 categories)\n"
          f"  per drive (19 classes): {per_drive}")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    torch.use_deterministic_algorithms(True)
    size = tuple(args.size)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        root = args.data or Path(tmp)
        images, labels = render_drives(root, args.train_seeds, args.frames, size)
        held_images, held_labels = render_drives(root, args.heldout_seeds,
                                                 args.heldout_frames, size)
    print(f"rendered {len(images)} training and {len(held_images)} held-out frames "
          f"{size[0]}x{size[1]} in {time.perf_counter() - start:.0f} s")
    mean, std = channel_stats(images)
    model = DemoSegmenter(tuple(args.widths))
    print(f"DemoSegmenter{tuple(args.widths)}: {sum(p.numel() for p in model.parameters())} "
          f"parameters; input mean {mean}, std {std}")
    seconds = train(model, images, labels, mean, std, args)
    print(f"training: {args.steps} steps x {args.batch} crops {args.crop[0]}x{args.crop[1]} "
          f"in {seconds:.0f} s")
    model = fold_batchnorm(model)
    report_accuracy(predict(model, held_images, mean, std), held_labels, args.heldout_seeds)
    example = pad_to_multiple(to_input(held_images[:1], mean, std))
    export_onnx(model, example, args.out, {
        "color_order": "RGB", "scale": SCALE, "mean": mean, "std": std,
        "category_map": CATEGORY_MAP, "pad_multiple": STRIDE, "output": "logits"})
    print(f"wrote {args.out} ({args.out.stat().st_size / 1024:.0f} KiB); max |onnxruntime - "
          f"torch| logit {max_abs_difference(args.out, model, example):.1e}; "
          f"total {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
