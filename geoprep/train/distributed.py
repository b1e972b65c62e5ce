"""Where training runs: device, mixed precision and DistributedDataParallel under torchrun.

- ``--device cuda`` trains on ``cuda:<LOCAL_RANK>`` (``cuda:0`` alone); CPU otherwise.
- ``--precision bf16|fp16`` runs the network's forward pass under ``torch.autocast``; the
  losses (view synthesis, SIGL's variances) are computed in fp32 from the upcast
  disparities, where low precision would cancel. fp16 scales the loss with a
  ``GradScaler`` (its state is checkpointed); bf16 needs none.
- Under ``torchrun`` (``WORLD_SIZE`` > 1 in the environment) the process group is
  initialised from the environment (``nccl`` on CUDA, ``gloo`` on CPU), the model is
  wrapped in DDP, each rank reads its share of the data (``ShardDataset`` splits by rank)
  and only rank 0 writes the run folder. Logged losses are means over the ranks, i.e.
  over the global batch.
"""

from __future__ import annotations

import os
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass

import torch
import torch.distributed as dist

from geoprep.errors import GeoprepError

PRECISIONS = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}
"""``--precision`` -> autocast dtype (None: no autocast)."""


@dataclass(frozen=True)
class Placement:
    """rank, world: this process among the DDP ranks (0, 1 without torchrun); device: where
    it trains."""

    rank: int
    world: int
    device: torch.device

    @property
    def main(self) -> bool:
        """Whether this process writes the run folder (rank 0)."""
        return self.rank == 0


def placement(device: str) -> Placement:
    """This process's rank and device, initialising the process group under torchrun.

    Raises:
        GeoprepError: an unknown device, or ``cuda`` where CUDA is not available.
    """
    if device not in ("cpu", "cuda"):
        raise GeoprepError(f"device must be cpu or cuda, got {device!r}")
    if device == "cuda" and not torch.cuda.is_available():
        raise GeoprepError("--device cuda: CUDA is not available here (torch "
                           f"{torch.__version__}; install a CUDA build of torch)")
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device == "cuda" else "gloo")
    rank = dist.get_rank() if dist.is_initialized() else 0
    world = dist.get_world_size() if dist.is_initialized() else 1
    if device == "cuda":
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        return Placement(rank, world, torch.device("cuda", local))
    return Placement(rank, world, torch.device("cpu"))


def wrap(model: torch.nn.Module, where: Placement) -> torch.nn.Module:
    """The model DDP-wrapped where there are several ranks, else itself."""
    if where.world == 1:
        return model
    ids = [where.device.index] if where.device.type == "cuda" else None
    return torch.nn.parallel.DistributedDataParallel(model, device_ids=ids)


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    """The bare model under a DDP wrapper (its state dict has no ``module.`` prefix)."""
    return model.module if isinstance(model, torch.nn.parallel.DistributedDataParallel) else model


def autocast(where: Placement, precision: str) -> AbstractContextManager:
    """The forward pass's autocast context for ``precision`` (a no-op for fp32)."""
    if precision not in PRECISIONS:
        raise GeoprepError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    dtype = PRECISIONS[precision]
    return nullcontext() if dtype is None else torch.autocast(where.device.type, dtype=dtype)


def grad_scaler(where: Placement, precision: str) -> torch.amp.GradScaler:
    """A loss scaler, enabled for fp16 only."""
    return torch.amp.GradScaler(where.device.type, enabled=precision == "fp16")


def mean_over_ranks(values: dict[str, torch.Tensor], where: Placement) -> dict[str, torch.Tensor]:
    """Each scalar averaged over the ranks (itself with one rank); detached.

    Shape:
        values: {name: ()} -> {name: ()}.
    """
    detached = {k: v.detach().float() for k, v in values.items()}
    if where.world == 1:
        return detached
    keys = sorted(detached)
    stacked = torch.stack([detached[k] for k in keys])
    dist.all_reduce(stacked)
    return {k: v / where.world for k, v in zip(keys, stacked)}


def barrier(where: Placement) -> None:
    """Wait for every rank (no-op with one)."""
    if where.world > 1:
        dist.barrier()
