"""The stage runner: one policy, resume by completion records, reports merged across
resumed runs, temp files of killed runs removed, pool workers dying with their parent,
and the same bytes inline, in a process pool and on Dask."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from dataclasses import replace
from pathlib import Path

import pytest

from geoprep.errors import GeoprepError, Policy
from geoprep.runner import Backend, Task, TaskRecords, run_tasks
from geoprep.runner.temp import remove_temp_files
from geoprep.stages.depth import DepthOptions, run_depth
from geoprep.stages.gravity import GravityOptions, run_gravity
from geoprep.stages.oracle import synth_workdir
from geoprep.stages.segment import SegmentOptions, run_segment
from geoprep.stages.shards import ShardOptions, run_build_shards
from geoprep.workdir import depth_png_path, gravity_path, mask_path

REPO = Path(__file__).resolve().parents[1]
MODEL = REPO / "geoprep" / "models" / "demo_segmenter.onnx"
FRAMES = 6


def digests(folder: Path, pattern: str) -> dict[str, str]:
    """relative path -> sha256 of every file matching ``pattern`` under ``folder``."""
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.glob(pattern)) if p.is_file()}


def outputs(work: Path) -> dict[str, str]:
    """Digests of every depth map, mask and shard, and the gravity table."""
    return {**digests(work, "depth/*/proj_depth/**/*.png"), **digests(work, "masks/*/*/*.png"),
            **digests(work, "shards/*/*-*.*"), **digests(work, "gravity.parquet")}


def run_chain(raw: Path, work: Path, backend: Backend) -> dict[str, str]:
    """gravity, depth, segment, build-shards on ``backend`` (chunks of 2 frames, so that
    every stage has several tasks); the digests of what they wrote."""
    common = {"workers": backend.workers, "scheduler": backend.scheduler}
    run_gravity(raw, work, GravityOptions(**common), progress=False)
    run_depth(raw, work, DepthOptions(cameras=(2, 3), chunk=2, **common), progress=False)
    run_segment(raw, work, SegmentOptions(model=MODEL, cameras=(2, 3), chunk=2, threads=1,
                                          force=True, **common), progress=False)
    run_build_shards(raw, work, ShardOptions(samples_per_shard=2, val_fraction=0.3, **common),
                     progress=False, command="test")
    return outputs(work)


@pytest.fixture(scope="module")
def drives(tmp_path_factory) -> tuple[Path, Path]:
    """Two synthetic drives, their gravity and oracle masks: (raw root, workdir)."""
    return synth_workdir(tmp_path_factory.mktemp("runner"), frames=FRAMES, drives=(1, 2))


@pytest.fixture(scope="module")
def inline(drives, tmp_path_factory) -> dict[str, str]:
    raw, _ = drives
    return run_chain(raw, tmp_path_factory.mktemp("inline") / "work", Backend(workers=1))


def test_pool_writes_the_same_bytes_as_inline(drives, inline, tmp_path):
    raw, _ = drives
    assert len([k for k in inline if k.startswith("shards/")]) > 2
    assert run_chain(raw, tmp_path / "work", Backend(workers=2)) == inline


def test_dask_local_cluster_writes_the_same_bytes_as_inline(drives, inline, tmp_path):
    distributed = pytest.importorskip("distributed", reason="pip install 'geoprep[dask]'")
    raw, _ = drives
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        got = run_chain(raw, tmp_path / "work", Backend(scheduler=cluster.scheduler_address))
    assert got == inline


def _spawn(*args: str, log: Path) -> subprocess.Popen:
    """A ``dask`` CLI process bound to loopback, its output in ``log``."""
    dask = Path(sys.executable).parent / "dask"
    return subprocess.Popen([str(dask), *args], stdout=log.open("wb"), stderr=subprocess.STDOUT)


def test_real_dask_scheduler_and_worker_processes_write_the_same_bytes(drives, inline,
                                                                        tmp_path):
    """``dask scheduler`` + ``dask worker`` (2 processes) on 127.0.0.1: each task runs in
    another process than the client; all of them stop by themselves (idle / death
    timeouts) should this test die before its own clean-up."""
    pytest.importorskip("distributed", reason="pip install 'geoprep[dask]'")
    raw, _ = drives
    address = tmp_path / "scheduler.json"
    scheduler = _spawn("scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                       "--scheduler-file", str(address), "--idle-timeout", "120",
                       log=tmp_path / "scheduler.log")
    worker = None
    try:
        deadline = time.monotonic() + 60
        while not address.exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert address.exists(), (tmp_path / "scheduler.log").read_text()
        worker = _spawn("worker", "--scheduler-file", str(address), "--nworkers", "2",
                        "--nthreads", "1", "--host", "127.0.0.1", "--no-dashboard",
                        "--death-timeout", "30", log=tmp_path / "worker.log")
        from distributed import Client
        with Client(scheduler_file=str(address), timeout=60) as client:
            client.wait_for_workers(2, timeout=60)
            tcp = client.scheduler.address
            pids = set(client.run(os.getpid).values())
        assert tcp.startswith("tcp://127.0.0.1:") and os.getpid() not in pids
        assert run_chain(raw, tmp_path / "work", Backend(scheduler=tcp)) == inline
    finally:
        for process in (worker, scheduler):
            if process is not None:
                process.terminate()
        for process in (worker, scheduler):
            if process is not None:
                try:
                    process.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    process.kill()


def _fails_on(payload: int, policy: Policy) -> dict:
    if payload == 2:
        policy.reject(GeoprepError("bad input", "/data/x.bin", 3))
    return {"value": payload}


def _breaks(payload: int, policy: Policy) -> dict:
    if payload == 1:
        raise GeoprepError("model output holds NaN or inf", "/m.onnx")
    return {}


def test_one_policy_for_every_backend(tmp_path):
    tasks = [Task(key=f"t{i}", units=1, payload=i, fingerprint="f") for i in range(4)]
    for backend in (Backend(workers=1), Backend(workers=2)):
        with pytest.raises(GeoprepError) as failed:
            run_tasks(_fails_on, tasks, "fail", backend, progress=False)
        assert str(failed.value).startswith("/data/x.bin:3: bad input")
        results = run_tasks(_fails_on, tasks, "skip", backend, progress=False)
        assert [r.value for r in results] == [{"value": i} for i in range(4)]
        assert [s.to_json() for r in results for s in r.skipped] == [
            {"path": "/data/x.bin", "line": 3, "reason": "bad input"}]
        with pytest.raises(GeoprepError, match="NaN"):  # no policy skips a broken task
            run_tasks(_breaks, tasks, "skip", backend, progress=False)


def _count_runs(payload: str, policy: Policy) -> dict:
    with open(payload, "a") as f:
        f.write("x")
    return {"ran": True}


def test_finished_tasks_are_resumed_from_their_records(tmp_path):
    log = tmp_path / "runs.txt"
    records = TaskRecords(tmp_path / "records")
    tasks = [Task(key=f"t{i}", units=1, payload=str(log), fingerprint="a") for i in range(3)]
    run_tasks(_count_runs, tasks, "fail", Backend(workers=1), records=records, progress=False)
    again = run_tasks(_count_runs, tasks, "fail", Backend(workers=1), records=records,
                      progress=False)
    assert log.read_text() == "xxx" and all(r.reused and r.value == {"ran": True} for r in again)
    changed = [replace(tasks[0], fingerprint="b"), *tasks[1:]]
    run_tasks(_count_runs, changed, "fail", Backend(workers=1), records=records, progress=False)
    assert log.read_text() == "xxxx"
    (tmp_path / "records" / "t1.json").write_text("{trunc")  # a damaged record: redone
    run_tasks(_count_runs, changed, "fail", Backend(workers=1), records=records, progress=False)
    assert log.read_text() == "xxxxx"


def test_depth_report_merges_across_a_resumed_run(drives, tmp_path):
    """Issue 14 item 17: after an interrupted run and its resume, depth/report.json covers
    every frame, not only those the last run wrote."""
    raw, _ = drives
    work = tmp_path / "work"
    options = DepthOptions(cameras=(2, 3), chunk=2, workers=1)
    clean = json.loads(run_depth(raw, work, options, progress=False).report.read_text())
    # an interrupted run: the last chunk's maps and its completion record never written
    drive = sorted(clean["drives"])[-1]
    for camera in (2, 3):
        for frame in (FRAMES - 2, FRAMES - 1):
            depth_png_path(work, drive, camera, frame).unlink()
    (work / "depth" / ".tasks" / "velodyne_raw" / f"{drive}-{(FRAMES - 2) // 2:06d}.json").unlink()
    resumed = run_depth(raw, work, options, progress=False)
    report = json.loads(resumed.report.read_text())
    assert resumed.written == 2 and resumed.existing == 2 * FRAMES - 2
    assert report["valid_pixels"] == clean["valid_pixels"]
    assert report["valid_pixels"]["image_02"]["frames"] == 2 * FRAMES


def test_segment_report_merges_across_a_resumed_run(drives, tmp_path):
    raw, _ = drives
    work = tmp_path / "work"
    options = SegmentOptions(model=MODEL, chunk=2, threads=1)
    clean = json.loads(run_segment(raw, work, options, progress=False).report.read_text())
    drive = sorted(clean["category_fractions"])[0]
    mask_path(work, drive, 2, 0).unlink()
    (work / "masks" / ".tasks" / f"{drive}-image_02-{0:06d}.json").unlink()
    resumed = run_segment(raw, work, options, progress=False)
    assert resumed.written == 1
    assert json.loads(resumed.report.read_text())["category_fractions"] == \
        clean["category_fractions"]


def test_temp_files_of_a_killed_run_are_removed_by_the_next(drives, tmp_path):
    """Issue 14 item 18: ``.*.tmp`` files a killed run left (atomic writes cut short) are
    removed when each stage runs next."""
    raw, base = drives
    work = tmp_path / "work"
    import shutil
    shutil.copytree(base, work)
    drive = sorted(p.name for p in (work / "masks").iterdir() if p.is_dir())[0]
    left = [work / f".{gravity_path(work).name}.k1ll3d.tmp",
            depth_png_path(work, drive, 2, 0).parent / ".0000000000.png.k1ll3d.tmp",
            mask_path(work, drive, 2, 0).parent / ".0000000000.png.k1ll3d.tmp",
            work / "shards" / "train" / ".train-00000.parquet.k1ll3d.tmp"]
    keep = work / "masks" / drive / "notes.tmp"  # not a temp name: kept
    for path in [*left, keep]:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"partial")
    run_gravity(raw, work, GravityOptions(workers=1), progress=False)
    run_depth(raw, work, DepthOptions(workers=1), progress=False)
    run_build_shards(raw, work, ShardOptions(workers=1), progress=False, command="test")
    run_segment(raw, work, SegmentOptions(model=MODEL, threads=1), progress=False)
    assert not any(p.exists() for p in left) and keep.exists()
    assert remove_temp_files(work) == []


WORKER_SCRIPT = textwrap.dedent("""
    import os, sys, time
    from geoprep.runner import Backend, Task, run_tasks

    def linger(payload, policy):
        with open(os.path.join(sys.argv[1], str(os.getpid())), "w"):
            pass
        time.sleep(120)
        return {}

    tasks = [Task(key=str(i), units=1, payload=i) for i in range(2)]
    run_tasks(linger, tasks, "fail", Backend(workers=2), progress=False)
""")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return not (stat.exists() and stat.read_text().split(")")[-1].split()[0] == "Z")


def _kill_parent_then_count_workers(script: str, tmp_path: Path, start_s: float) -> list[int]:
    """Start ``script`` (it writes one file named by each worker's pid into its argv[1]),
    wait for 2 workers, ``kill -9`` it; the workers still alive 20 s later."""
    pids = tmp_path / "pids"
    pids.mkdir()
    parent = subprocess.Popen([sys.executable, "-c", script, str(pids)], cwd=REPO)
    try:
        deadline = time.monotonic() + start_s
        while len(list(pids.iterdir())) < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        workers = [int(p.name) for p in pids.iterdir()]
        assert len(workers) == 2 and all(map(_alive, workers))
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=10)
        deadline = time.monotonic() + 20
        while any(map(_alive, workers)) and time.monotonic() < deadline:
            time.sleep(0.1)
        return [pid for pid in workers if _alive(pid)]
    finally:
        parent.kill()
        for pid in [int(p.name) for p in pids.iterdir()]:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def test_pool_workers_die_with_their_parent(tmp_path):
    """Issue 14 item 16: ``kill -9`` of the stage's process ends its pool workers too
    (they would otherwise go on writing outputs, racing a re-run)."""
    assert _kill_parent_then_count_workers(WORKER_SCRIPT, tmp_path, 60) == []

DASK_SCRIPT = textwrap.dedent("""
    import os, sys, time
    from distributed import Client, LocalCluster

    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                           dashboard_address=None)
    with Client(cluster) as client:
        for pid in client.run(os.getpid).values():
            open(os.path.join(sys.argv[1], str(pid)), "w").close()
    time.sleep(120)
""")


def test_dask_local_workers_die_with_their_parent(tmp_path):
    """Issue 14 item 16 for Dask: the worker processes of a ``LocalCluster`` end with the
    process that started it (distributed's own parent watch, which geoprep relies on;
    ``dask worker`` processes on other machines stop with ``--death-timeout``)."""
    pytest.importorskip("distributed", reason="pip install 'geoprep[dask]'")
    assert _kill_parent_then_count_workers(DASK_SCRIPT, tmp_path, 90) == []
