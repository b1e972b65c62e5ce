"""The options of ``geoprep demo`` (a light module: the CLI reads its defaults without
importing torch)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class DemoOptions:
    """drives: training drives (one more is the test drive); frames: per drive; size: (W, H) of the synthetic frames; resize: (W, H) of the
    training images (multiples of 32); steps, batch_size, lr: the training budget. The
    defaults come from a small sweep of test-drive AbsRel against CPU time (docs/sigl.md).
    """

    drives: int = 5
    frames: int = 8
    size: tuple[int, int] = (1242, 375)
    seed: int = 0
    resize: tuple[int, int] = (320, 96)
    steps: int = 200
    batch_size: int = 4
    lr: float = 1e-3
