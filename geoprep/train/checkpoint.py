"""Checkpoints as plain state dicts: written atomically with torch.save, read back with
``torch.load(..., weights_only=True)`` (no pickled code), checked before use."""

from __future__ import annotations

import zipfile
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


def check_archive(path: Path) -> None:
    """Check the CRC-32 of every member of a torch checkpoint (a zip archive): torch's
    own reader does not, so a flipped byte in a weight would load silently.

    Raises:
        GeoprepError: naming ``path``: not a zip archive, or a member that fails its CRC.
    """
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except Exception as exc:  # zipfile raises BadZipFile, OSError, EOFError, zlib errors...
        first = (str(exc).splitlines() or ["empty or truncated file"])[0][:200]
        raise GeoprepError(f"not a loadable state-dict checkpoint ({type(exc).__name__}: "
                           f"{first})", path) from None
    if bad is not None:
        raise GeoprepError(f"checkpoint corrupt: member {bad!r} fails its CRC", path)


def load_checkpoint(path: Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read and check a checkpoint.

    Raises:
        GeoprepError: missing, empty, not a torch zip file or one whose CRCs fail
            (:func:`check_archive`), not loadable as weights only (pickled objects), not
            a dict, lacking REQUIRED keys / the format tag, with non-finite weights, or
            entries of the wrong type.
    """
    path = Path(path)
    if not path.is_file():
        raise GeoprepError("checkpoint not found", path)
    check_archive(path)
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
    wrong = next((k for k in ("epoch", "batch", "step") if type(state[k]) is not int
                  or state[k] < 0), None)
    if wrong is not None:
        raise GeoprepError(f"checkpoint's {wrong!r} must be an integer >= 0, got "
                           f"{state[wrong]!r:.40}", path)
    if not isinstance(state["rng"], torch.Tensor) or state["rng"].dtype != torch.uint8 \
            or not isinstance(state["config"], str) or not isinstance(state["optimizer"], dict):
        raise GeoprepError("checkpoint's rng, config or optimizer entry is not what a geoprep "
                           "run writes (a uint8 tensor, a JSON string, a state dict)", path)
    return state


def load_weights(model: torch.nn.Module, weights: dict[str, torch.Tensor], path: Path) -> None:
    """Load a checkpoint's ``model`` state dict into ``model``, refusing any difference of
    names, shapes or dtypes (``load_state_dict`` would cast another dtype silently).

    Raises:
        GeoprepError: naming ``path`` and the first weight that does not fit.
    """
    expected = model.state_dict()
    cast = next((k for k, v in weights.items() if k in expected and v.dtype != expected[k].dtype),
                None)
    if cast is not None:
        raise GeoprepError(f"checkpoint's weight {cast!r} is {weights[cast].dtype}, the network's "
                           f"is {expected[cast].dtype}", path)
    try:
        model.load_state_dict(weights)
    except RuntimeError as exc:
        raise GeoprepError(f"checkpoint does not fit the network: "
                           f"{' '.join(str(exc).split())[:200]}", path) from None
