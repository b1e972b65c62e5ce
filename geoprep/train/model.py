"""A small encoder-decoder with skip connections that predicts disparity at 4 scales.

monodepth2's layout at a fraction of its width: five stride-2 encoder stages (1/2 to
1/32 of the input), a decoder that upsamples (nearest) and concatenates the encoder
feature of the same size, and a sigmoid disparity head at 1/1, 1/2, 1/4 and 1/8. torch
only. Outputs are disparity as a fraction of the image width (see
:mod:`geoprep.train.camera`), ``min_disp + (max_disp - min_disp) * sigmoid``; in stereo
mode channel 0 is the left (input) view's map and channel 1 the right view's.

The heads' biases start at the logit of ``init_disp``, so the untrained network predicts a
small disparity (default 0.01 of the width: about 30 m on KITTI) rather than the middle of
the range (0.15: 2 m, a 48-pixel shift at width 320). View synthesis only has a useful
gradient within a pixel or two of the true disparity; from mid-range the photometric
error of textured images is flat, and the disparity drifts to ``min_disp``, where the
sigmoid saturates and the network stops learning (the demo's collapse to 300 m).

The convolutions below the heads are He-initialised (``kaiming_normal_``, fan-in, zero
bias); the heads' weights start small (:data:`HEAD_INIT_STD`). torch's default init
(uniform, a = sqrt(5): variance gain 1/3) shrank the signal about 15x through the five
encoder stages of this normalisation-free network: the untrained output barely depended
on the image, and even a supervised loss could not fit one batch for 100 steps (see
pipelines/ablation_results.md, "The trainer fix").
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from geoprep.train.checks import check_map

SCALES = 4
"""Output scales: 1/1, 1/2, 1/4, 1/8 of the input."""
DIVISOR = 32
"""Input height and width must be multiples of this (five stride-2 stages)."""
ENCODER_WIDTHS = (16, 32, 64, 96, 128)
DECODER_WIDTHS = (16, 24, 32, 64, 96)
HEAD_INIT_STD = 1e-3
"""Std of the heads' initial weights: small, so the untrained disparity is nearly ``init_disp``
everywhere, while the layers below (He-initialised) carry the image to the heads."""
_MEAN, _STD = 0.45, 0.225  # monodepth2's input normalisation


def _conv(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    """3x3 reflection-padded convolution + ELU."""
    return nn.Sequential(nn.ReflectionPad2d(1), nn.Conv2d(c_in, c_out, 3, stride), nn.ELU(inplace=True))


class DepthNet(nn.Module):
    """Disparity network.

    Args:
        outputs: 2 for stereo (left and right maps), 1 for mono.
        min_disp, max_disp: the output range, fractions of the image width (default
            0.001 to 0.3: about 300 m to 1 m on KITTI, f_x b / w = 0.31 m).
        init_disp: the disparity the untrained heads predict (their bias), inside the range.
    """

    def __init__(self, outputs: int = 2, min_disp: float = 0.001, max_disp: float = 0.3,
                 init_disp: float = 0.01):
        super().__init__()
        if outputs not in (1, 2):
            raise ValueError(f"outputs must be 1 (mono) or 2 (stereo), got {outputs}")
        if not 0 < min_disp < max_disp:
            raise ValueError(f"need 0 < min_disp < max_disp, got {min_disp}, {max_disp}")
        if not min_disp < init_disp < max_disp:
            raise ValueError(f"init_disp must lie in ({min_disp}, {max_disp}), got {init_disp}")
        self.outputs, self.min_disp, self.max_disp = outputs, min_disp, max_disp
        widths_in = (3,) + ENCODER_WIDTHS[:-1]
        self.encoder = nn.ModuleList(nn.Sequential(_conv(c_in, c, 2), _conv(c, c))
                                     for c_in, c in zip(widths_in, ENCODER_WIDTHS))
        self.reduce = nn.ModuleList()
        self.fuse = nn.ModuleList()
        below = ENCODER_WIDTHS[-1]
        for i in reversed(range(5)):
            skip = ENCODER_WIDTHS[i - 1] if i > 0 else 0
            self.reduce.append(_conv(below, DECODER_WIDTHS[i]))
            self.fuse.append(_conv(DECODER_WIDTHS[i] + skip, DECODER_WIDTHS[i]))
            below = DECODER_WIDTHS[i]
        self.heads = nn.ModuleList(nn.Sequential(nn.ReflectionPad2d(1), nn.Conv2d(DECODER_WIDTHS[s], outputs, 3))
                                   for s in range(SCALES))
        for module in (self.encoder, self.reduce, self.fuse):
            for conv in module.modules():
                if isinstance(conv, nn.Conv2d):
                    nn.init.kaiming_normal_(conv.weight, nonlinearity="relu")
                    nn.init.zeros_(conv.bias)
        share = (init_disp - min_disp) / (max_disp - min_disp)
        for head in self.heads:
            nn.init.normal_(head[1].weight, std=HEAD_INIT_STD)
            nn.init.constant_(head[1].bias, math.log(share / (1 - share)))

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        """Disparity maps, finest first.

        Shape:
            image: (B, 3, H, W) RGB in [0, 1], H and W multiples of 32, >= 64 -> SCALES tensors,
            scale s (B, outputs, H / 2^s, W / 2^s) in [min_disp, max_disp].
        """
        check_map(image, "image", channels=3)
        h, w = image.shape[2:]
        if h % DIVISOR or w % DIVISOR or min(h, w) < 2 * DIVISOR:
            raise ValueError(f"image height and width must be multiples of {DIVISOR}, at least "
                             f"{2 * DIVISOR}, got {(h, w)}")
        x = (image - _MEAN) / _STD
        features = []
        for stage in self.encoder:
            x = stage(x)
            features.append(x)
        outputs: list[torch.Tensor] = [None] * SCALES  # type: ignore[list-item]
        for step, i in enumerate(reversed(range(5))):
            x = F.interpolate(self.reduce[step](x), scale_factor=2.0, mode="nearest")
            if i > 0:
                x = torch.cat([x, features[i - 1]], 1)
            x = self.fuse[step](x)
            if i < SCALES:
                outputs[i] = self.min_disp + (self.max_disp - self.min_disp) * torch.sigmoid(self.heads[i](x))
        return outputs
