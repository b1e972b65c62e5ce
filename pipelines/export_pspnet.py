#!/usr/bin/env python
"""Export PSPNet (the authors' PyTorch release, hszhao/semseg) to one ONNX file for
``geoprep segment``, with its preprocessing in the model's metadata, then check the ONNX
file against torch in onnxruntime.

    python pipelines/export_pspnet.py pspnet50.onnx --checkpoint train_epoch_200.pth

Needs geoprep installed with the ``export`` extra (``pip install -c constraints.txt -e '.[export]'``). See
pipelines/README.md for where the trained Cityscapes checkpoints come from.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import torch
from onnxruntime.capi.onnxruntime_pybind11_state import Fail, InvalidArgument, RuntimeException
from torch import Tensor, nn

from geoprep.errors import GeoprepError
from geoprep.schemas import load_schema
from geoprep.segment.onnx_export import export_onnx, max_abs_difference
from pspnet import BLOCKS, PSPNet, load_checkpoint

TOLERANCE = 1e-3
"""Largest |onnxruntime - torch| logit difference the export may show."""
MIN_SIZE = 16
"""Smallest example side: torch.export specializes sizes 0 and 1, and at 16 pixels every
feature map still has 3 cells."""


def size(text: str) -> int:
    """argparse type: an image side of at least ``MIN_SIZE`` pixels."""
    value = int(text)
    if value < MIN_SIZE:
        raise argparse.ArgumentTypeError(f"must be at least {MIN_SIZE} pixels, not {value}")
    return value


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The command line (see ``--help``)."""
    parser = argparse.ArgumentParser(
        prog="export_pspnet.py",
        description="Build PSPNet as in the authors' PyTorch release (hszhao/semseg: dilated "
                    "ResNet-50/101 with the deep stem, output stride 8, pyramid pooling over "
                    "bins 1/2/3/6), load a trained checkpoint, export it to a single ONNX file "
                    "(input 'image' (N, 3, H, W) normalized RGB, output 'logits' (N, C, H, W)) "
                    "whose metadata carries PSPNet's preprocessing (RGB, x/255, ImageNet "
                    "mean/std, pad to a multiple of 8) and its category map, then run it in "
                    "onnxruntime and torch on a random input (of another size than the "
                    "example, for a dynamic export) and fail (exit 1) if the logits differ by "
                    "more than %g. Exit codes: 0 ok, 1 failed, 2 bad usage."
                    % TOLERANCE,
        epilog="The training-only auxiliary head is read from the checkpoint but not exported. "
               "Without --checkpoint the weights are random (an UNTRAINED model, for testing "
               "the pipeline only).")
    parser.add_argument("output", type=Path, metavar="OUT.onnx",
                        help="the ONNX file to write (replaced only once it has passed the "
                             "check; no .onnx.data sidecar)")
    parser.add_argument("--checkpoint", type=Path, metavar="PTH",
                        help="a checkpoint of the release, e.g. its Cityscapes "
                             "train_epoch_200.pth ({'state_dict': ...} with or without "
                             "'module.' prefixes, or a bare state dict); read with "
                             "torch.load(weights_only=True) and loaded strictly. Default: "
                             "random weights")
    parser.add_argument("--layers", type=int, choices=sorted(BLOCKS), default=50,
                        help="ResNet depth of the backbone; must match the checkpoint "
                             "(default: %(default)s)")
    parser.add_argument("--classes", type=int, default=19,
                        help="output classes; must match the checkpoint and pick the category "
                             "map written to the metadata, the schemas/category_maps.json map "
                             "with that many classes (19: cityscapes19; default: %(default)s)")
    parser.add_argument("--height", type=size, default=713,
                        help="height of the example input the model is traced with, at "
                             "least %d; a dynamic export takes any size (default: "
                             "%%(default)s, the release's Cityscapes crop)" % MIN_SIZE)
    parser.add_argument("--width", type=size, default=713,
                        help="width of the example input (default: %(default)s)")
    parser.add_argument("--fixed-size", action="store_true",
                        help="bake batch 1 and the example's height and width into the graph "
                             "(default: batch, height and width stay symbolic)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed for the random weights and the random check input "
                             "(default: %(default)s)")
    return parser.parse_args(argv)


def category_map_for(classes: int) -> str:
    """The name of the one category map with ``classes`` classes.

    Raises:
        GeoprepError: none has that many (or several do).
    """
    maps = load_schema("category_maps")["maps"]
    names = [name for name, entry in maps.items() if len(entry["classes"]) == classes]
    if len(names) != 1:
        sizes = ", ".join(f"{name} ({len(entry['classes'])})"
                          for name, entry in sorted(maps.items()))
        raise GeoprepError(f"no single category map has {classes} classes; maps: {sizes}")
    return names[0]


def preprocessing(classes: int) -> dict[str, object]:
    """PSPNet's preprocessing as ``geoprep.segment.onnx_export.metadata_props`` input."""
    return {"color_order": "RGB", "scale": 1 / 255, "mean": [0.485, 0.456, 0.406],
            "std": [0.229, 0.224, 0.225], "category_map": category_map_for(classes),
            "pad_multiple": 8, "output": "logits"}


def untrained_model(layers: int, classes: int, seed: int) -> PSPNet:
    """Random PSPNet: He-normal (fan-out) convs, as the release's ResNet initializes its
    own; BN parameters and statistics within 10% of identity; a small classifier (std 0.01).

    Non-identity BN values make the check see them. Near-identity BN keeps the network well
    conditioned (BN statistics calibrated on random images make a random net chaotic: its
    float32 rounding error is ~100x larger), and the small classifier keeps the logits at a
    trained model's scale (~10-100, not ~1e3), so that the absolute tolerance means what it
    means for one.
    """
    torch.manual_seed(seed)
    model = PSPNet(layers, classes)
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(module, nn.BatchNorm2d):
                for tensor, center in ((module.weight, 1.0), (module.bias, 0.0),
                                       (module.running_mean, 0.0), (module.running_var, 1.0)):
                    tensor.uniform_(center - 0.1, center + 0.1)
        nn.init.normal_(model.cls[-1].weight, std=0.01)
    return model.eval()


def check_input(args: argparse.Namespace) -> Tensor:
    """Random (N, 3, H, W) input for the check: the example size if fixed, else another."""
    generator = torch.Generator().manual_seed(args.seed)
    shape = (1, 3, args.height, args.width) if args.fixed_size else \
        (2, 3, args.height + 8, args.width + 3)
    return torch.randn(shape, generator=generator)


def export_checked(model: PSPNet, preprocess: dict[str, object],
                   args: argparse.Namespace) -> None:
    """Export with ``preprocess`` as metadata to a temporary sibling of ``args.output``,
    check it, move it into place.

    Prints the max abs logit difference. A failed check leaves ``args.output`` as it was.

    Raises:
        GeoprepError: onnxruntime cannot run the export, or the difference exceeds
        ``TOLERANCE``.
    """
    output = args.output
    staging = output.with_name(f".{output.name}.unchecked.onnx")
    example = torch.randn(1, 3, args.height, args.width)
    try:
        export_onnx(model, example, staging, preprocess, dynamic_hw=not args.fixed_size)
        inputs = check_input(args)
        shape = "x".join(map(str, inputs.shape))
        try:
            difference = max_abs_difference(staging, model, inputs)
        except (Fail, InvalidArgument, RuntimeException) as error:
            raise GeoprepError(f"ONNX check failed: onnxruntime cannot run the export on a "
                               f"{shape} input ({error}); nothing written", output) from None
        print(f"max |onnxruntime - torch| logit difference: {difference:.3g} on a {shape} "
              f"input (limit {TOLERANCE:g})")
        if not difference <= TOLERANCE:
            raise GeoprepError(f"ONNX check failed: logits differ by {difference:.3g} > "
                               f"{TOLERANCE:g}; nothing written", output)
        os.replace(staging, output)
    finally:
        staging.unlink(missing_ok=True)


def build_model(args: argparse.Namespace) -> PSPNet:
    """The model to export: the checkpoint's weights, else random ones (with a warning)."""
    if args.checkpoint is None:
        print(f"WARNING: no --checkpoint given: the weights are RANDOM (seed {args.seed}). "
              "This model is UNTRAINED and its masks are noise; use it only to test the "
              "pipeline.", file=sys.stderr)
        return untrained_model(args.layers, args.classes, args.seed)
    model = PSPNet(args.layers, args.classes)
    load_checkpoint(model, args.checkpoint)
    return model.eval()


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status (0 ok, 1 failed; 2 from argparse)."""
    args = parse_args(argv)
    started = time.perf_counter()
    try:
        preprocess = preprocessing(args.classes)
        model = build_model(args)
        shape = f"fixed 1x3x{args.height}x{args.width}" if args.fixed_size else \
            f"dynamic N, H, W (example {args.height}x{args.width})"
        print(f"PSPNet-{args.layers}, {args.classes} classes, "
              f"{args.checkpoint or 'random weights'}: exporting {shape}")
        export_checked(model, preprocess, args)
    except GeoprepError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    megabytes = args.output.stat().st_size / 2**20
    print(f"wrote {args.output} ({megabytes:.1f} MiB) in {time.perf_counter() - started:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
