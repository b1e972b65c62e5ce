"""The command line: command list, the demo chain, usage errors."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
from typer.testing import CliRunner

from geoprep.cli import app
from geoprep.workdir import read_record


def test_help_lists_working_commands():
    result = CliRunner().invoke(app, ["--help"])
    assert result.exit_code == 0
    for command in ("gravity", "synth", "demo"):
        assert command in result.output


def test_the_command_line_puts_arrow_on_the_system_allocator():
    """pyarrow's mimalloc pool grew a build's RSS with every shard; the CLI picks the
    system allocator before pyarrow loads, unless the user chose one."""
    code = "import geoprep.cli, pyarrow as pa; print(pa.default_memory_pool().backend_name)"
    env = {k: v for k, v in os.environ.items() if k != "ARROW_DEFAULT_MEMORY_POOL"}
    run = [sys.executable, "-c", code]
    assert subprocess.run(run, env=env, capture_output=True, text=True,
                          check=True).stdout.strip() == "system"
    chosen = subprocess.run(run, env={**env, "ARROW_DEFAULT_MEMORY_POOL": "jemalloc"},
                            capture_output=True, text=True, check=True).stdout.strip()
    assert chosen == "jemalloc"


def test_demo_runs_the_chain_and_checks_truth(tmp_path):
    workdir = tmp_path / "work"
    result = CliRunner().invoke(app, ["demo", "-w", str(workdir), "-q", "--frames", "2",
                                      "--steps", "4", "--drives", "1"])
    assert result.exit_code == 0, result.output
    assert "truth check" in result.output and "(bound 95%)" in result.output
    assert result.output.rstrip().endswith("PASS")
    assert pq.read_table(workdir / "gravity.parquet").num_rows == 4  # 2 drives x 2 frames
    assert read_record(workdir)["raw_root"] == str(workdir / "synthetic")
    assert len(list((workdir / "masks").rglob("image_0[23]/*.png"))) == 8
    for stage in ("gravity", "segment"):
        assert len(list((workdir / "previews" / stage).rglob("*.png"))) >= 2
    manifest = json.loads((workdir / "shards" / "manifest.json").read_text())
    assert {s: v["samples"] for s, v in manifest["splits"].items()} == {"train": 4, "test": 2}
    report = json.loads((workdir / "runs" / "demo" / "eval.json").read_text())
    assert report["split"] == "test" and "abs_rel" in report["caps"]["80"]["metrics"]
    pictures = [line.split(": ", 1)[1] for line in result.output.splitlines()
                if line.startswith("picture: ")]
    assert len(pictures) == 2 and all(Path(p).is_file() for p in pictures)
    assert "AbsRel" in result.output
    # last.pt and at most the newest 2 epoch checkpoints are kept (4 one-batch epochs here)
    kept = sorted(p.name for p in (workdir / "runs" / "demo" / "checkpoints").iterdir())
    assert kept[-1] == "last.pt" and len(kept) <= 3


def test_demo_at_another_size_reports_the_masks_unbounded(tmp_path):
    result = CliRunner().invoke(app, ["demo", "-w", str(tmp_path), "-q", "--frames", "2",
                                      "--size", "320x96", "--steps", "1", "--drives", "2"])
    assert result.exit_code == 0, result.output
    assert "not bounded: the demo segmenter was trained at 1242x375" in result.output
    manifest = json.loads((tmp_path / "shards" / "manifest.json").read_text())
    assert {s: v["samples"] for s, v in manifest["splits"].items()} == {"train": 8, "test": 2}
    assert len(manifest["splits"]["train"]["drives"]) == 2


def test_workdir_from_environment(tmp_path, monkeypatch):
    raw = tmp_path / "raw"
    assert CliRunner().invoke(app, ["synth", str(raw), "--frames", "2", "--size", "128x64",
                                    "-q"]).exit_code == 0
    monkeypatch.setenv("GEOPREP_WORKDIR", str(tmp_path / "envwork"))
    result = CliRunner().invoke(app, ["gravity", str(raw), "-q"])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "envwork" / "gravity.parquet").exists()


def test_synth_argument_errors(tmp_path):
    bad_size = CliRunner().invoke(app, ["synth", str(tmp_path), "--size", "wide"])
    assert bad_size.exit_code == 2 and "WIDTHxHEIGHT" in bad_size.output
    too_small = CliRunner().invoke(app, ["synth", str(tmp_path), "--size", "10x10"])
    assert too_small.exit_code == 1 and "at least 64x32" in too_small.output
    bad_date = CliRunner().invoke(app, ["synth", str(tmp_path), "--date", "2011_13_01"])
    assert bad_date.exit_code == 1 and "YYYY_MM_DD" in bad_date.output
    assert CliRunner().invoke(app, ["synth", str(tmp_path), "--frames", "0"]).exit_code == 2
