"""build-shards on a Dask LocalCluster gives the same bytes as the local process pool."""

from __future__ import annotations

from dataclasses import replace

import pytest

from geoprep.stages.shards import ShardOptions, run_build_shards
from geoprep.stages.oracle import synth_workdir

distributed = pytest.importorskip(
    "distributed", reason="Dask distributed not installed (pip install 'geoprep[dask]')")


def test_dask_local_cluster_build_equals_the_local_build(tmp_path):
    raw, work = synth_workdir(tmp_path, frames=4)
    options = ShardOptions(samples_per_shard=2, workers=1, val_fraction=0.3)
    run_build_shards(raw, work, options, progress=False, command="test")
    local = {p.name: p.read_bytes() for p in (work / "shards").glob("*/*.parquet")}
    other = tmp_path / "dask-work"
    import shutil
    shutil.copytree(work, other, ignore=shutil.ignore_patterns("shards"))
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        summary = run_build_shards(raw, other, replace(options, scheduler=cluster.scheduler_address),
                                   progress=False, command="test")
    assert summary.written == len(local) > 1
    assert {p.name: p.read_bytes() for p in (other / "shards").glob("*/*.parquet")} == local
