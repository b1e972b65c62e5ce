"""Training placement: DistributedDataParallel over 2 CPU processes (gloo) follows the loss
trajectory of one process on the same global batch; bf16/fp16 autocast train and
checkpoint; CUDA is refused clearly where there is none."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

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
    assert len(one) == len(two) == STEPS and len(set(one)) == STEPS  # the weights move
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


def test_torchrun_trains_through_the_cli_with_the_data_split_by_rank(tmp_path):
    from geoprep.stages.oracle import synth_workdir
    from geoprep.stages.shards import ShardOptions, run_build_shards

    raw, work = synth_workdir(tmp_path / "data", frames=4, size=(160, 64))
    run_build_shards(raw, work, ShardOptions(resize=(128, 64), val_fraction=0.0, workers=1), progress=False)
    torchrun = Path(sys.executable).with_name("torchrun")
    geoprep = Path(sys.executable).with_name("geoprep")
    run = tmp_path / "run"
    done = subprocess.run([str(torchrun), "--nproc_per_node", "2", "--no-python", str(geoprep), "train",
                           str(work / "shards"), "--height", "64", "--width", "128", "--batch-size", "2",
                           "--out", str(run), "--quiet"],
                          capture_output=True, text=True, timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr[-2000:]
    samples = json.loads((work / "shards" / "manifest.json").read_text())["splits"]["train"]["samples"]
    assert samples >= 4
    epochs = [json.loads(line) for line in (run / "epochs.jsonl").read_text().splitlines()]
    assert epochs[0]["steps"] == samples // (2 * 2)  # each of the 2 ranks reads half the samples
    assert load_checkpoint(run / "checkpoints" / "last.pt")["step"] == samples // 4
