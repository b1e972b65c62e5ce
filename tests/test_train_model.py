"""The disparity network: output scales, range, modes, determinism and input checks."""

from __future__ import annotations

import pytest
import torch

from geoprep.train.model import SCALES, DepthNet


@pytest.mark.parametrize("outputs", [1, 2])
def test_four_scales_in_the_disparity_range(outputs):
    torch.manual_seed(0)
    net = DepthNet(outputs=outputs, min_disp=0.01, max_disp=0.2, init_disp=0.05)
    disps = net(torch.rand(2, 3, 64, 96))
    assert len(disps) == SCALES
    for s, d in enumerate(disps):
        assert d.shape == (2, outputs, 64 >> s, 96 >> s)
        assert d.min() >= 0.01 and d.max() <= 0.2
    sum(d.mean() for d in disps).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in net.parameters())


def test_same_seed_same_network():
    torch.manual_seed(4)
    a = DepthNet()
    torch.manual_seed(4)
    b = DepthNet()
    x = torch.rand(1, 3, 64, 128)
    assert torch.equal(a(x)[0], b(x)[0])


def test_bad_inputs():
    net = DepthNet()
    with pytest.raises(ValueError, match="multiples of 32"):
        net(torch.rand(1, 3, 40, 64))
    with pytest.raises(ValueError, match="at least 64"):
        net(torch.rand(1, 3, 32, 64))
    with pytest.raises(ValueError, match="3 channel"):
        net(torch.rand(1, 1, 64, 64))
    with pytest.raises(ValueError, match="outputs"):
        DepthNet(outputs=3)
