"""Input validation shared by the torch cores: clear ValueErrors naming the argument."""

from __future__ import annotations

import torch


def check_map(x: torch.Tensor, name: str, channels: int | None = None) -> None:
    """Require a floating (B, C, H, W) tensor, with C = ``channels`` if given."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.ndim != 4:
        raise ValueError(f"{name} must have shape (B, C, H, W), got {tuple(x.shape)}")
    if channels is not None and x.shape[1] != channels:
        raise ValueError(f"{name} must have {channels} channel(s), got shape {tuple(x.shape)}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be floating point, got {x.dtype}")


def check_same_shape(a: torch.Tensor, b: torch.Tensor, names: str) -> None:
    """Require two tensors of one shape; ``names`` like ``"pred and target"``."""
    if a.shape != b.shape:
        raise ValueError(f"{names} must have the same shape, got {tuple(a.shape)} and {tuple(b.shape)}")


def check_intrinsics(K: torch.Tensor, batch: int | None = None) -> None:
    """Require (B, 3, 3) floating intrinsics, with B = ``batch`` if given."""
    if not isinstance(K, torch.Tensor) or K.ndim != 3 or K.shape[1:] != (3, 3):
        raise ValueError(f"K must have shape (B, 3, 3), got {tuple(getattr(K, 'shape', ()))}")
    if batch is not None and K.shape[0] != batch:
        raise ValueError(f"K has batch {K.shape[0]}, expected {batch}")
    if not K.is_floating_point():
        raise ValueError(f"K must be floating point, got {K.dtype}")


def check_vectors(x: torch.Tensor, name: str, batch: int | None = None, length: int = 3) -> None:
    """Require a floating (B, length) tensor, with B = ``batch`` if given."""
    shape = tuple(getattr(x, "shape", ()))
    if not isinstance(x, torch.Tensor) or len(shape) != 2 or shape[1] != length or (
            batch is not None and shape[0] != batch):
        raise ValueError(f"{name} must have shape ({'B' if batch is None else batch}, {length}), got {shape}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be floating point, got {x.dtype}")
