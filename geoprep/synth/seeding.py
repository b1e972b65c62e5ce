"""Independent, reproducible random streams derived from the user's seed."""

from __future__ import annotations

import zlib

import numpy as np


def rng_for(seed: int, stream: str) -> np.random.Generator:
    """A generator for one concern (``"calib"``, ``"scene"``, ...) of drive ``seed``.

    Streams are independent: drawing more numbers in one never shifts another.
    """
    return np.random.default_rng([seed, zlib.crc32(stream.encode("ascii"))])
