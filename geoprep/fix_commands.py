"""The command lines that write a missing stage output, quoted in error messages so a user
can paste them (``run `geoprep segment --camera 3 --model demo```)."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

from geoprep.models import DEMO, DEMO_SEGMENTER
from geoprep.workdir import MASK_DIR, report_path, workdir_path


def command(stage: str, workdir: Path, *args: str | Path) -> str:
    """``geoprep STAGE ARGS``, plus ``-w WORKDIR`` unless ``workdir`` is the one the command
    would pick by default here (``$GEOPREP_WORKDIR`` or ``./geoprep-work``)."""
    words = ["geoprep", stage, *(str(a) for a in args)]
    if Path(workdir).resolve() != workdir_path(None):
        words += ["-w", str(workdir)]
    return " ".join(shlex.quote(w) for w in words)


def segment_model(workdir: Path) -> str:
    """The ``--model`` value of the workdir's last ``geoprep segment`` run (``demo`` for the
    bundled segmenter), else a placeholder ``pspnet.onnx``."""
    try:
        used = json.loads(report_path(workdir, MASK_DIR).read_text(encoding="utf-8"))["model"]
    except (OSError, ValueError, KeyError, TypeError):
        return "pspnet.onnx"
    return DEMO if Path(used) == DEMO_SEGMENTER else str(used)


def segment_command(workdir: Path, camera: int | None = None) -> str:
    """The ``geoprep segment`` line writing the masks of ``camera`` (None: both)."""
    cameras = () if camera is None else ("--camera", str(camera))
    return command("segment", workdir, *cameras, "--model", segment_model(workdir))
