"""Training placement: DistributedDataParallel over 2 CPU processes (gloo) follows the loss
trajectory of one process on the same global batch; bf16/fp16 autocast train and
checkpoint; CUDA is refused clearly where there is none."""

from __future__ import annotations

import json
import socket

import pytest
import torch
import torch.multiprocessing as mp

from geoprep.errors import GeoprepError
from geoprep.train.checkpoint import load_checkpoint
from geoprep.train.sources import MemoryBatches
from geoprep.train.trainer import TrainConfig, train
from tests.train_batches import one_thread, samples  # noqa: F401  (one_thread: autouse fixture)

H, W = 64, 128
STEPS = 4


def config(**kw) -> TrainConfig:
    base = dict(height=H, width=W, batch_size=2, lr=1e-3, min_region_pixels=64, checkpoint_every=1000,
                epochs=2, max_steps=STEPS, sigl_region="category")
    return TrainConfig(**{**base, **kw})


def _rank(rank: int, world: int, port: int, data: dict, out: str) -> None:
    import os

    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    try:
        train(config(), MemoryBatches(data, 2, seed=5, rank=rank, world_size=world), out, progress=False)
    finally:
        torch.distributed.destroy_process_group()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def losses(run) -> list[float]:
    return [json.loads(line)["total"] for line in (run / "steps.jsonl").read_text().splitlines()]


def test_two_gloo_ranks_follow_one_process_on_the_same_global_batch(tmp_path):
    data = samples(8, H, W, seed=2)
    single = train(config(batch_size=4), MemoryBatches(data, 4, seed=5), tmp_path / "one", progress=False)
    mp.spawn(_rank, args=(2, free_port(), data, str(tmp_path / "ddp")), nprocs=2, join=True)
    one, two = losses(tmp_path / "one"), losses(tmp_path / "ddp")
    assert len(one) == len(two) == STEPS and one[-1] < one[0]
    assert two == pytest.approx(one, rel=1e-4)
    a = load_checkpoint(single.checkpoint)["model"]
    b = load_checkpoint(tmp_path / "ddp" / "checkpoints" / "last.pt")["model"]
    assert a.keys() == b.keys()  # no DDP "module." prefix in the checkpoint
    for key in a:
        torch.testing.assert_close(b[key], a[key], rtol=1e-3, atol=1e-5)


@pytest.mark.parametrize("precision", ["bf16", "fp16"])
def test_mixed_precision_trains_and_resumes(tmp_path, precision):
    data = samples(4, H, W, seed=3)
    source = MemoryBatches(data, 2, seed=0)
    part = train(config(precision=precision, max_steps=2), source, tmp_path / "run", progress=False)
    state = load_checkpoint(part.checkpoint)
    assert ("scaler" in state) is (precision == "fp16")
    done = train(config(precision=precision), source, tmp_path / "run", resume=True, progress=False)
    assert done.steps == STEPS
    recorded = losses(tmp_path / "run")
    assert len(recorded) == STEPS and all(torch.isfinite(torch.tensor(recorded)))
    assert json.loads((tmp_path / "run" / "config.json").read_text())["precision"] == precision


def test_cuda_or_a_bad_precision_is_refused_clearly(tmp_path):
    data = samples(4, H, W, seed=3)
    if not torch.cuda.is_available():
        with pytest.raises(GeoprepError, match="CUDA is not available"):
            train(config(device="cuda"), MemoryBatches(data, 2), tmp_path / "cuda", progress=False)
    with pytest.raises(GeoprepError, match="precision"):
        train(config(precision="fp8"), MemoryBatches(data, 2), tmp_path / "fp8", progress=False)
