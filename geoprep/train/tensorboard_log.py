"""TensorBoard event files of a training run (``geoprep train --logger tensorboard``),
through ``torch.utils.tensorboard`` (the ``tensorboard`` package), beside the JSONL logs.

Tags, at the global step:
- ``loss/<term>`` for every loss term of a step (``loss/total``, ``loss/photometric``,
  ``loss/smoothness``, ``loss/lr_consistency``, ``loss/sigl`` ...), and the SIGL terms by
  category as they are logged, ``sigl/<category>`` (``sigl/flat``, ``sigl/vehicle``);
  other step figures under ``train/`` (``train/lr``, ``train/samples_per_s``,
  ``train/automask``);
- ``val/<metric>`` (Table 1 metrics of the validation batches) and ``epoch/<key>`` (the
  epoch's means of the step records: ``epoch/total``, ``epoch/sigl/flat``) at each
  epoch end;
- ``qualitative``: the Fig. 3-style panel of the epoch, an image;
- the run's config as hparams (HParams dashboard), with the ``val/`` metrics as its
  metrics.

Written to ``<run>/tensorboard/``. A resumed run purges the events after its checkpoint's
step, so the curves hold each step once.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from geoprep.errors import GeoprepError
from geoprep.evaluate.metrics import METRICS

TENSORBOARD_DIR = "tensorboard"
LOSS_TERMS = frozenset({"total", "photometric", "smoothness", "lr_consistency", "sigl"})
"""Step record keys logged under ``loss/``; keys holding a ``/`` keep their own name."""
NOT_LOGGED = frozenset({"step", "epoch", "batch", "steps"})


def step_tag(key: str) -> str:
    """The TensorBoard tag of a step or epoch record key (module docstring)."""
    if "/" in key:
        return key
    return f"loss/{key}" if key in LOSS_TERMS else f"train/{key}"


def hparam_value(value: Any) -> bool | int | float | str:
    """A config value as TensorBoard's hparams take it (tuples and dicts as text)."""
    if isinstance(value, (bool, int, float, str)):
        return value
    if value is None:
        return "none"
    if isinstance(value, (list, tuple)):
        return ",".join(map(str, value))
    return json.dumps(value, sort_keys=True)


class TensorBoardLog:
    """Event-file writer of one run folder.

    Args:
        run: the run folder (events go to ``run/tensorboard``).
        config: the run's config as a dict (written as hparams).
        resume_step: the step a resumed run starts after; later events of an earlier
            attempt are purged. None for a new run.

    Raises:
        GeoprepError: the ``tensorboard`` package is missing.
    """

    def __init__(self, run: Path, config: dict[str, Any], resume_step: int | None = None):
        try:
            from torch.utils.tensorboard import SummaryWriter
            from torch.utils.tensorboard.summary import hparams
        except ImportError:
            raise GeoprepError("--logger tensorboard needs the tensorboard package: "
                               "pip install tensorboard") from None
        self.writer = SummaryWriter(log_dir=str(Path(run) / TENSORBOARD_DIR),
                                    purge_step=None if resume_step is None else resume_step + 1)
        if resume_step is None:
            for summary in hparams({k: hparam_value(v) for k, v in config.items()},
                                   {f"val/{m}": 0.0 for m in METRICS}):
                self.writer.file_writer.add_summary(summary)

    def step(self, step: int, record: dict[str, float], lr: float) -> None:
        """One training step's record (losses, samples/s) and the learning rate."""
        for key, value in record.items():
            if key not in NOT_LOGGED:
                self.writer.add_scalar(step_tag(key), value, step)
        self.writer.add_scalar("train/lr", lr, step)

    def epoch(self, step: int, record: dict[str, float], panel: np.ndarray | None) -> None:
        """An epoch's record (mean losses, ``val/`` metrics) and its (H, W, 3) uint8 BGR panel."""
        for key, value in record.items():
            if key in NOT_LOGGED:
                continue
            self.writer.add_scalar(key if key.startswith("val/") else f"epoch/{key}", value, step)
        if panel is not None:
            self.writer.add_image("qualitative", np.ascontiguousarray(panel[..., ::-1]), step,
                                  dataformats="HWC")

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()
