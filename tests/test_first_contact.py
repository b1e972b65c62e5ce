"""First contact: the documented commands compose with their defaults, errors name the
command that fixes them, and the CLI conventions (--version, -v, verify --json,
non-TTY progress, run folders in the workdir, checkpoint retention)."""

from __future__ import annotations

import json
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from geoprep import __version__
from geoprep.cli import app
from geoprep.models import DEMO_SEGMENTER
from geoprep.stages.oracle import synth_workdir
from geoprep.stages.shards import ShardOptions, run_build_shards

runner = CliRunner()
DRIVE = "2011_01_01_drive_0001_sync"


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def ok(*args) -> str:
    result = invoke(*args)
    assert result.exit_code == 0, result.output
    return result.output


def test_the_five_commands_compose_with_their_defaults(tmp_path, monkeypatch):
    """gravity RAW, segment --model, build-shards, train, evaluate RUN: no other option, on a
    drive at KITTI's native 1242x375 (train resizes the records to its 640x192 input)."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("GEOPREP_WORKDIR", raising=False)
    ok("synth", "raw", "--frames", 12, "--size", "1242x375", "-q")
    work = tmp_path / "geoprep-work"

    ok("gravity", "raw")
    assert pq.read_table(work / "gravity.parquet").num_rows == 12

    ok("segment", "--model", "demo")
    for camera in (2, 3):  # both cameras by default, as build-shards' --mode both needs
        assert len(list((work / "masks" / DRIVE / f"image_0{camera}").glob("*.png"))) == 12
    assert json.loads((work / "masks" / "report.json").read_text())["model"] == str(DEMO_SEGMENTER)

    ok("build-shards")
    manifest = json.loads((work / "shards" / "manifest.json").read_text())
    assert manifest["mode"] == "both" and set(manifest["splits"]) == {"train", "val"}

    output = ok("train")
    run = work / "runs" / "stereo-sigl-seed0"  # --out defaults inside the workdir
    assert f"run: {run}" in output and (run / "checkpoints" / "last.pt").is_file()

    output = ok("evaluate", "stereo-sigl-seed0")  # the run found by its name
    report = json.loads((run / "eval.json").read_text())
    assert report["split"] == "val"  # no test split here, so val
    assert report["caps"]["80"]["images"] == manifest["splits"]["val"]["samples"]
    assert 0 < report["caps"]["80"]["metrics"]["abs_rel"] and "AbsRel" in output


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> tuple[Path, Path]:
    """(raw, workdir) of a small synthetic drive with gravity, masks and shards (train, val)."""
    raw, work = synth_workdir(tmp_path_factory.mktemp("first-contact"), frames=12,
                              size=(160, 64))
    run_build_shards(raw, work, ShardOptions(resize=(128, 64), workers=1), progress=False)
    return raw, work


def test_a_missing_stage_output_names_the_command_that_writes_it(tmp_path):
    raw, work = synth_workdir(tmp_path, frames=3, size=(160, 64))
    (work / "gravity.parquet").unlink()
    result = invoke("build-shards", raw, "-w", work)
    fix = shlex.join(["geoprep", "gravity", str(raw), "-w", str(work)])
    assert result.exit_code == 1 and f"run `{fix}` first" in result.output
    ok(*shlex.split(fix)[1:], "-q")

    shutil.rmtree(work / "masks" / DRIVE / "image_03")
    result = invoke("build-shards", raw, "-w", work, "-q")  # the workdir names no model yet
    assert result.exit_code == 1 and "geoprep segment --camera 3 --model pspnet.onnx" in result.output
    ok("segment", raw, "-w", work, "--model", "demo", "--camera", "2", "--force", "-q")
    result = invoke("build-shards", raw, "-w", work, "-q")
    fix = shlex.join(["geoprep", "segment", "--camera", "3", "--model", "demo", "-w", str(work)])
    assert result.exit_code == 1 and f"run `{fix}`" in result.output
    ok(*shlex.split(fix)[1:], "-q")  # the command as printed is what fixes it
    ok("build-shards", raw, "-w", work, "-q")

    result = invoke("train", "-w", tmp_path / "empty")
    fix = shlex.join(["geoprep", "build-shards", "-w", str(tmp_path / "empty")])
    assert result.exit_code == 1 and f"run `{fix}`" in result.output
    result = invoke("evaluate", "-w", work)
    assert result.exit_code == 1 and "no trained run in this workdir: run `geoprep train" in result.output


def test_evaluate_takes_test_else_val_else_lists_the_splits(tmp_path, built):
    from geoprep.stages.evaluate import default_split

    _, work = built
    assert default_split(work / "shards") == "val"
    raw, again = synth_workdir(tmp_path / "again", frames=12, size=(160, 64))
    test = tmp_path / "test_files.txt"
    test.write_text(f"2011_01_01/{DRIVE} 0000000005 l\n")
    run_build_shards(raw, again, ShardOptions(splits=(str(test),), resize=(128, 64), workers=1),
                     progress=False)
    assert default_split(again / "shards") == "test"
    run_build_shards(raw, again, ShardOptions(resize=(128, 64), workers=1, val_fraction=0.0),
                     progress=False)  # the same workdir rebuilt with a train split alone
    assert default_split(again / "shards") == "train"  # with a warning (next test)
    mine = tmp_path / "mine.txt"
    mine.write_text(f"2011_01_01/{DRIVE} 0000000003 l\n")
    run_build_shards(raw, again, ShardOptions(splits=(f"mine={mine}",), resize=(128, 64),
                                              workers=1), progress=False)
    checkpoint = tmp_path / "any.pt"
    checkpoint.write_bytes(b"")
    result = invoke("evaluate", checkpoint, again / "shards")
    assert result.exit_code == 1
    assert ("no test, val or train split to evaluate; the manifest has mine: pass --split NAME"
            in result.output)
    assert len(result.output.strip().splitlines()) == 1


def test_a_drive_of_one_validation_block_trains_and_evaluates_on_train(tmp_path, monkeypatch):
    """Six frames (the real KITTI sample's length) are one validation block: build-shards'
    default fraction keeps it for train, and evaluate falls back on train, saying so."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("GEOPREP_WORKDIR", raising=False)
    ok("synth", "raw", "--frames", 6, "--size", "160x64", "-q")
    ok("gravity", "raw", "-q")
    ok("segment", "--model", "demo", "-q")
    ok("build-shards", "-q")
    work = tmp_path / "geoprep-work"
    manifest = json.loads((work / "shards" / "manifest.json").read_text())
    assert set(manifest["splits"]) == {"train"}
    ok("train", "--height", 64, "--width", 128, "--batch-size", 4, "--min-region-pixels", 32,
       "--epochs", 1, "-q")
    output = ok("evaluate", "stereo-sigl-seed0", "--pictures", 0, "-q")
    assert "warning: the shards have no test or val split: evaluating on train" in output
    report = json.loads((work / "runs" / "stereo-sigl-seed0" / "eval.json").read_text())
    assert report["split"] == "train"
    assert report["caps"]["80"]["images"] == manifest["splits"]["train"]["samples"]


def test_keep_checkpoints_keeps_the_newest_epochs(tmp_path, built):
    _, work = built  # 18 train samples: 2 batches of 9 an epoch
    ok("train", "-w", work, "--height", 64, "--width", 128, "--batch-size", 9,
       "--min-region-pixels", 32, "-q", "--epochs", 3, "--out", tmp_path / "run")
    assert sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir()) == [
        "epoch_002.pt", "epoch_003.pt", "last.pt"]
    result = invoke("evaluate", tmp_path / "run", "-w", work, "-q", "--pictures", 0)
    assert result.exit_code == 0, result.output


def test_prune_keeps_last_and_the_newest_epochs(tmp_path):
    from geoprep.train.checkpoint import prune_epoch_checkpoints

    for name in ("last.pt", "epoch_001.pt", "epoch_002.pt", "epoch_010.pt", "notes.txt"):
        (tmp_path / name).write_bytes(b"")
    assert [p.name for p in prune_epoch_checkpoints(tmp_path, 1)] == ["epoch_001.pt", "epoch_002.pt"]
    prune_epoch_checkpoints(tmp_path, 0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pt", "notes.txt"]


def test_verify_json(built, tmp_path):
    _, work = built
    report = json.loads(ok("verify", work / "shards", "--json"))
    assert report["ok"] is True and report["problems"] == [] and report["records"] > 0
    copy = tmp_path / "shards"
    shutil.copytree(work / "shards", copy)
    shard = sorted(copy.rglob("*.parquet"))[0]
    shard.write_bytes(shard.read_bytes()[:-100])
    result = invoke("verify", copy, "--json")
    report = json.loads(result.stdout)
    assert result.exit_code == 1 and report["ok"] is False
    assert any(shard.name in p and "truncated" in p for p in report["problems"])


def test_version_and_verbose(built):
    assert ok("--version").strip() == f"geoprep {__version__}"
    raw, work = built
    result = invoke("-v", "gravity", "-w", work, "--lidar-stride", 0)
    assert result.exit_code == 0, result.output
    assert f"info: raw root {raw}" in result.stderr
    assert "info:" not in invoke("gravity", "-w", work, "--lidar-stride", 0).stderr


def test_progress_bars_stay_off_a_non_tty_log(tmp_path):
    """A log file gets the summary, not a stream of bar updates (stderr is a pipe here)."""
    run = subprocess.run([sys.executable, "-m", "geoprep", "synth", str(tmp_path), "--frames", "3",
                          "--size", "128x64"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert run.stderr == "" and "\r" not in run.stdout and "synth: 3 frames" in run.stdout


def test_shell_completion_is_offered():
    output = ok("--help")
    assert "--install-completion" in output and "--show-completion" in output
