"""PSPNet (Zhao et al., CVPR 2017) in the module layout of the authors' PyTorch release.

The release is hszhao/semseg (``model/pspnet.py``, ``model/resnet.py``); this is an
independent implementation that matches its parameter names and shapes, so its trained
checkpoints (``train_epoch_200.pth`` and the like) load with ``strict=True``:

- ``layer0``: the deep stem, three 3x3 conv + BN + ReLU (3->64 stride 2, 64->64, 64->128)
  and a 3x3 stride-2 max pool, as one ``nn.Sequential`` (parameters at indices 0/1, 3/4,
  6/7);
- ``layer1`` .. ``layer4``: ResNet-50/101 bottlenecks (stride on the 3x3 conv), dilated for
  output stride 8: ``layer3`` dilation 2, ``layer4`` dilation 4, neither strided;
- ``ppm.features.{0..3}``: pyramid pooling over bins (1, 2, 3, 6), each average pool +
  1x1 conv 2048->512 (no bias) + BN + ReLU (parameters at indices 1/2), concatenated with
  the input features after bilinear upsampling (``align_corners=True``);
- ``cls``: 3x3 conv 4096->512 + BN + ReLU + dropout + 1x1 conv 512->classes (index 4);
- ``aux``: the training-only auxiliary head on ``layer3`` (1024->256->classes), kept so
  that checkpoints load strictly, never run by :meth:`PSPNet.forward`.

The logits are upsampled bilinearly (``align_corners=True``) to the input size, as the
release does at test time. The release takes 8k+1-pixel inputs only; other sizes are
zero-padded to 8k+1 (see :meth:`PSPNet.forward`).
"""

from __future__ import annotations

import pickle
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from geoprep.errors import GeoprepError

BINS = (1, 2, 3, 6)
STRIDE = 8
"""Output stride of the dilated backbone."""
BLOCKS = {50: (3, 4, 6, 3), 101: (3, 4, 23, 3)}
"""Bottlenecks per stage for each supported depth."""
PREFIX = "module."
"""What DataParallel / DistributedDataParallel put before every key of the release."""


def conv_bn_relu(cin: int, cout: int, kernel: int = 3, stride: int = 1) -> list[nn.Module]:
    """Bias-free conv (same padding), BN and ReLU, as a list to splice into a Sequential."""
    return [nn.Conv2d(cin, cout, kernel, stride=stride, padding=kernel // 2, bias=False),
            nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]


class Bottleneck(nn.Module):
    """ResNet bottleneck: 1x1 -> 3x3 (stride, dilation) -> 1x1 (x4 channels), plus shortcut.

    (N, inplanes, H, W) -> (N, 4 * planes, H / stride, W / stride).
    """

    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1, dilation: int = 1):
        super().__init__()
        out = planes * self.expansion
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=stride, padding=dilation,
                               dilation=dilation, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, out, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or inplanes != out:
            self.downsample = nn.Sequential(nn.Conv2d(inplanes, out, 1, stride=stride, bias=False),
                                            nn.BatchNorm2d(out))

    def forward(self, x: Tensor) -> Tensor:
        shortcut = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        return self.relu(self.bn3(self.conv3(y)) + shortcut)


def stage(inplanes: int, planes: int, blocks: int, stride: int, dilation: int) -> nn.Sequential:
    """``blocks`` bottlenecks; the first changes width (and strides), all share ``dilation``."""
    first = Bottleneck(inplanes, planes, stride, dilation)
    rest = [Bottleneck(planes * Bottleneck.expansion, planes, 1, dilation)
            for _ in range(blocks - 1)]
    return nn.Sequential(first, *rest)


def pooling_matrix(length: int, bins: int, like: Tensor) -> Tensor:
    """(bins, length) matrix whose rows average adaptive-pooling cells along one axis.

    Cell ``i`` spans ``[floor(i * length / bins), ceil((i + 1) * length / bins))``, the cells
    of ``torch.nn.AdaptiveAvgPool2d``. Built from tensor ops so that ``length`` may be a
    symbolic size in an exported graph.
    """
    cell = torch.arange(bins, device=like.device)
    start = cell * length // bins
    end = ((cell + 1) * length + bins - 1) // bins
    position = torch.arange(length, device=like.device)
    inside = (position >= start[:, None]) & (position < end[:, None])
    return inside.to(like.dtype) / (end - start)[:, None].to(like.dtype)


class AdaptiveAvgPool(nn.Module):
    """``nn.AdaptiveAvgPool2d(bins)`` as two matrix products: (N, C, H, W) -> (N, C, bins, bins).

    The exporter's decomposition of adaptive pooling bakes the example's cell indices into
    the graph (wrong, or an index error, at any other size); this stays exact at every size.
    """

    def __init__(self, bins: int):
        super().__init__()
        self.bins = bins

    def forward(self, x: Tensor) -> Tensor:
        rows = pooling_matrix(x.shape[-2], self.bins, x)
        cols = pooling_matrix(x.shape[-1], self.bins, x)
        return rows @ x @ cols.transpose(0, 1)


def padding_to_8k1(length: int) -> int:
    """Pixels that make ``length`` a multiple of ``STRIDE`` plus one (0 if it is one).

    Written so that torch.export can reason about a symbolic ``length`` (``(1 - n) % 8``
    defeats its solver).
    """
    return (STRIDE - (length - 1) % STRIDE) % STRIDE


def upsample(x: Tensor, size: Sequence[int]) -> Tensor:
    """Bilinear resize of (N, C, h, w) to (N, C, *size) with ``align_corners=True``."""
    return F.interpolate(x, size=size, mode="bilinear", align_corners=True)


class PPM(nn.Module):
    """Pyramid pooling: (N, C, h, w) -> (N, 2C, h, w), the input and a C/len(bins) branch a bin."""

    def __init__(self, channels: int, bins: Sequence[int] = BINS):
        super().__init__()
        reduced = channels // len(bins)
        self.features = nn.ModuleList(
            nn.Sequential(AdaptiveAvgPool(b), *conv_bn_relu(channels, reduced, kernel=1))
            for b in bins)

    def forward(self, x: Tensor) -> Tensor:
        size = x.shape[-2:]
        return torch.cat([x, *(upsample(branch(x), size) for branch in self.features)], 1)


def head(cin: int, mid: int, classes: int, dropout: float = 0.1) -> nn.Sequential:
    """3x3 conv + BN + ReLU + dropout + 1x1 conv: (N, cin, h, w) -> (N, classes, h, w)."""
    return nn.Sequential(*conv_bn_relu(cin, mid), nn.Dropout2d(dropout),
                         nn.Conv2d(mid, classes, 1))


class PSPNet(nn.Module):
    """PSPNet on a dilated ResNet-50/101 with the deep stem (output stride 8).

    Maps (N, 3, H, W) normalized RGB (ImageNet mean/std on [0, 1] pixels) to
    (N, classes, H, W) logits. The ``aux`` head exists for checkpoint compatibility only.
    """

    def __init__(self, layers: int = 50, classes: int = 19):
        super().__init__()
        if layers not in BLOCKS:
            raise GeoprepError(f"PSPNet depth must be one of {sorted(BLOCKS)}, not {layers}")
        self.layers, self.classes = layers, classes
        blocks = BLOCKS[layers]
        self.layer0 = nn.Sequential(*conv_bn_relu(3, 64, stride=2), *conv_bn_relu(64, 64),
                                    *conv_bn_relu(64, 128), nn.MaxPool2d(3, stride=2, padding=1))
        self.layer1 = stage(128, 64, blocks[0], stride=1, dilation=1)
        self.layer2 = stage(256, 128, blocks[1], stride=2, dilation=1)
        self.layer3 = stage(512, 256, blocks[2], stride=1, dilation=2)
        self.layer4 = stage(1024, 512, blocks[3], stride=1, dilation=4)
        self.ppm = PPM(2048)
        self.cls = head(4096, 512, classes)
        self.aux = head(1024, 256, classes)

    def forward(self, image: Tensor) -> Tensor:
        """(N, 3, H, W) -> (N, classes, H, W) logits.

        The image is zero-padded (the mean colour, as the release pads its test crops)
        bottom/right to 8k+1 pixels, the size the release requires, for which the
        ``align_corners`` upsampling lines up with the input grid; the logits are cropped
        back to H, W.
        """
        height, width = image.shape[-2:]
        padded = F.pad(image, (0, padding_to_8k1(width), 0, padding_to_8k1(height)))
        x = self.layer4(self.layer3(self.layer2(self.layer1(self.layer0(padded)))))
        logits = upsample(self.cls(self.ppm(x)), padded.shape[-2:])
        return logits[..., :height, :width]


def release_state_dict(checkpoint: object, path: str | Path | None = None) -> dict[str, Tensor]:
    """The model weights of a loaded release checkpoint, ``module.`` prefixes removed.

    The release saves ``{'epoch', 'state_dict', 'optimizer'}`` from a (Distributed)DataParallel
    model; a bare state dict (with or without the prefix) is accepted too.

    Raises:
        GeoprepError: neither of those (``path`` names the file in the message).
    """
    state = checkpoint.get("state_dict", checkpoint) if isinstance(checkpoint, Mapping) else None
    if not isinstance(state, Mapping) or not all(isinstance(k, str) for k in state):
        raise GeoprepError("not a PSPNet checkpoint: expected {'state_dict': {name: tensor}} "
                           "or {name: tensor}", path)
    return {key.removeprefix(PREFIX): value for key, value in state.items()}


def mismatch(model: nn.Module, state: Mapping[str, Tensor]) -> str:
    """Describe how ``state`` differs from ``model.state_dict()`` (empty if it fits)."""
    expected = {key: tuple(value.shape) for key, value in model.state_dict().items()}
    got = {key: tuple(getattr(value, "shape", ())) for key, value in state.items()}
    problems = []
    for label, keys in (("missing", sorted(expected.keys() - got.keys())),
                        ("unexpected", sorted(got.keys() - expected.keys()))):
        if keys:
            problems.append(f"{label} keys ({len(keys)}): {', '.join(keys[:4])}"
                            f"{', ...' if len(keys) > 4 else ''}")
    shapes = [f"{key} {got[key]} != {expected[key]}"
              for key in sorted(expected.keys() & got.keys()) if got[key] != expected[key]]
    if shapes:
        problems.append(f"shapes, checkpoint != model ({len(shapes)}): {', '.join(shapes[:3])}"
                        f"{', ...' if len(shapes) > 3 else ''}")
    return "; ".join(problems)


def load_checkpoint(model: PSPNet, path: str | Path) -> None:
    """Load a release checkpoint into ``model`` strictly (CPU, ``weights_only``).

    Raises:
        GeoprepError: unreadable file, or keys / shapes that do not fit ``model`` (the
        message names them; a wrong ``--layers`` or ``--classes`` is the usual cause).
    """
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, pickle.UnpicklingError) as error:
        raise GeoprepError(f"cannot read the checkpoint: {error}", path) from None
    state = release_state_dict(checkpoint, path)
    problem = mismatch(model, state)
    if problem:
        raise GeoprepError(f"checkpoint does not fit PSPNet-{model.layers} with {model.classes} "
                           f"classes (check --layers and --classes): {problem}", path)
    model.load_state_dict(state, strict=True)
