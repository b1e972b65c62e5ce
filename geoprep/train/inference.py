"""From a trained network to depth: the input view's finest disparity, in metres."""

from __future__ import annotations

import torch

from geoprep.train.camera import disparity_to_depth
from geoprep.train.model import DepthNet


@torch.no_grad()
def predict_depth(model: DepthNet, image: torch.Tensor, K: torch.Tensor, baseline_m: torch.Tensor) -> torch.Tensor:
    """Depth of the input view at the input size (the model's scale 0, channel 0).

    Metric for stereo-trained models (the baseline fixes the scale); for mono the scale
    comes from the OXTS poses' translation and is usually median-scaled at evaluation.

    Shape:
        image: (B, 3, H, W); K: (B, 3, 3) for (H, W); baseline_m: (B,) -> (B, 1, H, W) metres.
    """
    was_training = model.training
    model.eval()
    try:
        disparity = model(image)[0][:, :1]
    finally:
        model.train(was_training)
    return disparity_to_depth(disparity, K, baseline_m)
