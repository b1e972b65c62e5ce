"""Bad input through the CLI: a clear error naming the file, exit 1, nothing half-written."""

import json
import shutil

import pytest
from typer.testing import CliRunner

from geoprep.cli import app
from tests.conftest import DATE, DRIVE


def _gravity(raw, workdir, *extra):
    return CliRunner().invoke(app, ["gravity", str(raw), "-w", str(workdir), "-q", *extra])


@pytest.fixture
def primed(sample_copy, tmp_path):
    """A workdir holding a good gravity.parquet from the intact copy."""
    workdir = tmp_path / "work"
    assert _gravity(sample_copy, workdir).exit_code == 0
    return sample_copy, workdir, (workdir / "gravity.parquet").read_bytes()


def _drive(raw):
    return raw / DATE / DRIVE


def _replace_line(path, index, text):
    lines = path.read_text().split("\n")
    lines[index] = text
    path.write_text("\n".join(lines))


CASES = {
    "missing calib": (lambda raw: (raw / DATE / "calib_velo_to_cam.txt").unlink(),
                      "calib_velo_to_cam.txt: calibration file missing"),
    "calib missing key": (lambda raw: _replace_line(raw / DATE / "calib_imu_to_velo.txt", 2, ""),
                          "calib_imu_to_velo.txt: missing key 'T'"),
    "29 fields": (lambda raw: (_drive(raw) / "oxts/data/0000000009.txt").write_text("1 " * 29),
                  "0000000009.txt:1: expected 30 fields, found 29"),
    "non-numeric": (lambda raw: (_drive(raw) / "oxts/data/0000000009.txt").write_text(
        "1 " * 5 + "yaw " + "1 " * 24), "0000000009.txt:1: field 6 (yaw) is not a number"),
    "NaN": (lambda raw: (_drive(raw) / "oxts/data/0000000009.txt").write_text(
        "1 " * 13 + "nan " + "1 " * 16), "0000000009.txt:1: field 14 (az) is not finite"),
    "blank timestamp": (lambda raw: _replace_line(_drive(raw) / "oxts/timestamps.txt", 9, ""),
                        "oxts/timestamps.txt:10: blank timestamp for frame 9"),
    "no OXTS": (lambda raw: shutil.rmtree(_drive(raw) / "oxts"),
                "drive has no OXTS packets"),
    "truncated scan": (lambda raw: (_drive(raw) / "velodyne_points/data/0000000000.bin")
                       .write_bytes(b"\0" * 20), "0000000000.bin: size 20 bytes is not a multiple"),
}


@pytest.mark.parametrize("case", CASES)
def test_bad_input_is_named_and_nothing_is_lost(primed, case):
    raw, workdir, good = primed
    mutate, message = CASES[case]
    mutate(raw)
    result = _gravity(raw, workdir)
    assert result.exit_code == 1
    assert message in result.output
    assert result.output.startswith("error: ")
    assert (workdir / "gravity.parquet").read_bytes() == good
    assert not list(workdir.glob(".*.tmp"))


@pytest.mark.parametrize("case, rows", [("29 fields", 153), ("blank timestamp", 153),
                                        ("truncated scan", 154)])
def test_skip_policy_records_the_skip(primed, case, rows):
    raw, workdir, _ = primed
    mutate, message = CASES[case]
    mutate(raw)
    result = _gravity(raw, workdir, "--on-error", "skip")
    assert result.exit_code == 0, result.output
    assert "skipped 1 item(s)" in result.output and message.split(": ")[-1] in result.output
    report = json.loads((workdir / "gravity.report.json").read_text())
    assert report["rows"] == rows and len(report["skipped"]) == 1
    assert report["drives"][0]["skipped"] == 1


@pytest.mark.parametrize("layout", ["empty", "unrecognised", "missing"])
def test_bad_roots(tmp_path, layout):
    root = tmp_path / "root"
    if layout != "missing":
        root.mkdir()
    if layout == "unrecognised":
        (root / "data" / "2011_09_26").mkdir(parents=True)
    result = _gravity(root, tmp_path / "work")
    assert result.exit_code == 1
    assert str(root) in result.output
    assert not (tmp_path / "work" / "gravity.parquet").exists()


def test_usage_errors_exit_2(tmp_path):
    assert _gravity(tmp_path, tmp_path, "--method", "compass").exit_code == 2
    result = CliRunner().invoke(app, ["gravity", "-w", str(tmp_path / "fresh")])
    assert result.exit_code == 1 and "run `geoprep gravity RAW` first" in result.output
