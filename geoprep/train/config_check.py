"""Check a run's config as read back from a checkpoint (``TrainConfig.from_json``): a
value of the wrong type or outside its range is refused before it can build a network
of another shape or scale, so that a damaged checkpoint never evaluates silently."""

from __future__ import annotations

import math
from typing import Any

from geoprep.errors import GeoprepError

_NUMBER = "a finite number"
_CHECKS: dict[str, tuple[str, Any]] = {
    # annotation of the field -> (what it must be, test of a JSON value)
    "str": ("a string", lambda v: isinstance(v, str)),
    "bool": ("true or false", lambda v: isinstance(v, bool)),
    "int": ("an integer", lambda v: isinstance(v, int) and not isinstance(v, bool)),
    "float": (_NUMBER, lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)
              and math.isfinite(v)),
    "int | None": ("an integer or null", lambda v: v is None or (
        isinstance(v, int) and not isinstance(v, bool))),
    "tuple[str, ...] | None": ("a list of names or null", lambda v: v is None or (
        isinstance(v, (list, tuple)) and all(isinstance(x, str) for x in v))),
    "dict[str, float] | None": ("an object of name: weight or null", lambda v: v is None or (
        isinstance(v, dict) and all(isinstance(w, (int, float)) and not isinstance(w, bool)
                                    and math.isfinite(w) for w in v.values()))),
}
_POSITIVE = ("sigl_window", "sigl_stride", "epochs", "batch_size", "height", "width",
             "checkpoint_every", "max_steps", "min_disp", "max_disp", "init_disp",
             "sigl_max_depth")
_NON_NEGATIVE = ("min_region_pixels", "seed", "keep_checkpoints", "sigl_weight", "lr_weight",
                 "smoothness_weight", "lr")
ESSENTIAL = ("mode", "min_disp", "max_disp", "height", "width")
"""Fields the network and its input depend on: a config must hold them (any other field
it lacks takes its default, as in checkpoints of earlier versions)."""
_CHOICES = {"mode": ("stereo", "mono"),
            "precision": ("fp32", "bf16", "fp16")}


def check_config_values(data: dict[str, Any], annotations: dict[str, str]) -> None:
    """Refuse a config whose values do not fit its fields.

    Args:
        data: the parsed JSON object. annotations: field name -> its annotation string
            (``TrainConfig.__annotations__``); fields of other annotations are not checked.

    Raises:
        GeoprepError: an ESSENTIAL field missing, or the first field of the wrong type
            or range (no path: the caller names the checkpoint).
    """
    missing = [name for name in ESSENTIAL if name not in data]
    if missing:
        raise GeoprepError(f"config lacks {', '.join(missing)} (the network's shape and input)")
    for name, value in data.items():
        what, ok = _CHECKS.get(str(annotations.get(name)), (None, lambda v: True))
        if not ok(value):
            raise GeoprepError(f"config field {name!r} must be {what}, got {value!r:.40}")
        if name in _CHOICES and value not in _CHOICES[name]:
            raise GeoprepError(f"config field {name!r} must be one of "
                               f"{', '.join(_CHOICES[name])}, got {value!r:.40}")
        if value is not None and ((name in _POSITIVE and not value > 0)
                                  or (name in _NON_NEGATIVE and not value >= 0)):
            raise GeoprepError(f"config field {name!r} must be "
                               f"{'positive' if name in _POSITIVE else '>= 0'}, got {value!r}")
    low, high = data.get("min_disp"), data.get("max_disp")
    if isinstance(low, float) and isinstance(high, float) and not low < high <= 1:
        raise GeoprepError(f"config needs min_disp < max_disp <= 1 (fractions of the width), "
                           f"got {low!r} and {high!r}")
