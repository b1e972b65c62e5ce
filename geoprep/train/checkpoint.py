"""Checkpoints as plain state dicts: written atomically with torch.save, read back with
``torch.load(..., weights_only=True)`` (no pickled code), checked before use."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from geoprep.errors import GeoprepError
from geoprep.io.atomic import atomic_path

FORMAT = "geoprep.train.checkpoint/1"
REQUIRED = ("format", "model", "optimizer", "rng", "epoch", "batch", "step", "config")
"""Keys of a checkpoint: format tag; model and optimizer state dicts; torch CPU RNG state
(uint8 tensor); the data position (epoch, batch index within it, both 0-based: the next
batch to train on) and the global step; the run's config as a JSON string."""


CHECKPOINT_DIR = "checkpoints"


def last_checkpoint(run: Path) -> Path:
    """``<run>/checkpoints/last.pt``, the checkpoint a resume and an evaluation read."""
    return Path(run) / CHECKPOINT_DIR / "last.pt"


def prune_epoch_checkpoints(folder: Path, keep: int) -> list[Path]:
    """Delete all but the ``keep`` newest ``epoch_NNN.pt`` in ``folder`` (``last.pt`` is
    never touched); return the deleted paths."""
    epochs = sorted(Path(folder).glob("epoch_[0-9][0-9][0-9]*.pt"))
    doomed = epochs[:max(len(epochs) - keep, 0)]
    for path in doomed:
        path.unlink()
    return doomed


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """Write ``state`` (the REQUIRED keys, format set here) atomically."""
    state = {**state, "format": FORMAT}
    missing = [k for k in REQUIRED if k not in state]
    if missing:
        raise ValueError(f"checkpoint state lacks {missing}")
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def load_checkpoint(path: Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read and check a checkpoint.

    Raises:
        GeoprepError: missing, empty, not a torch file, not loadable as weights only
            (pickled objects), not a dict, lacking REQUIRED keys / the format tag, or
            with non-finite weights.
    """
    path = Path(path)
    if not path.is_file():
        raise GeoprepError("checkpoint not found", path)
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises pickle, zip and runtime errors alike
        first = (str(exc).splitlines() or ["empty or truncated file"])[0][:200]
        raise GeoprepError(f"not a loadable state-dict checkpoint ({type(exc).__name__}: "
                           f"{first})", path) from None
    if not isinstance(state, dict):
        raise GeoprepError(f"checkpoint holds a {type(state).__name__}, not a state dict", path)
    missing = [k for k in REQUIRED if k not in state]
    if missing or state.get("format") != FORMAT:
        raise GeoprepError(f"not a geoprep training checkpoint (format {state.get('format')!r}, "
                           f"missing {', '.join(missing) or 'nothing'})", path)
    if not isinstance(state["model"], dict) or not all(isinstance(v, torch.Tensor) for v in state["model"].values()):
        raise GeoprepError("checkpoint's model entry is not a state dict of tensors", path)
    bad = next((k for k, v in state["model"].items()
                if v.is_floating_point() and not bool(torch.isfinite(v).all())), None)
    if bad is not None:
        raise GeoprepError(f"checkpoint's weight {bad!r} holds NaN or inf (the run diverged: "
                           "resume from an earlier checkpoint or lower the learning rate)", path)
    return state
