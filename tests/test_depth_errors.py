"""Bad input to ``geoprep depth``: a clear error naming the file, exit 1, and the depth
maps already written left as they were; ``--on-error skip`` leaves the frame out and
records it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
from typer.testing import CliRunner, Result

from geoprep.cli import app
from geoprep.kitti.calib import CAM_TO_CAM
from geoprep.workdir import depth_png_path
from tests.conftest import DATE, DRIVE, copy_sample

FRAMES = (0, 1, 2)
BAD_FRAME = 1
"""The scan a case corrupts: frame 0 is projected before it, frame 2 after."""


def _depth(raw: Path, workdir: Path, *extra: object) -> Result:
    """``geoprep depth RAW -w WORKDIR -q --workers 1 EXTRA...`` in-process."""
    args = ["depth", str(raw), "-w", str(workdir), "-q", "--workers", "1", *map(str, extra)]
    return CliRunner().invoke(app, args)


def _pngs(workdir: Path) -> dict[int, bytes | None]:
    """frame -> bytes of its image_02 depth PNG (None if absent)."""
    paths = {f: depth_png_path(workdir, DRIVE, 2, f) for f in FRAMES}
    return {f: p.read_bytes() if p.exists() else None for f, p in paths.items()}


def _assert_error(result: Result, path: Path, message: str) -> None:
    """Exit 1 through the CLI's error handler, one ``error: PATH: MESSAGE...`` line."""
    assert result.exit_code == 1, result.output
    assert isinstance(result.exception, SystemExit), result.exception  # no traceback
    assert result.output.startswith("error: ") and result.output.count("\n") == 1, result.output
    assert f"{path.resolve()}: {message}" in result.output


def _bad_scan(raw: Path) -> Path:
    return raw / DATE / DRIVE / "velodyne_points" / "data" / f"{BAD_FRAME:010d}.bin"


def _cam_to_cam(raw: Path) -> Path:
    return raw / DATE / CAM_TO_CAM


def _with_nan(path: Path) -> None:
    """Make a few coordinates of a real scan NaN."""
    points = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    points[100:103, :3] = np.nan
    points.tofile(path)


def _drop_key(key: str) -> Callable[[Path], None]:
    """A mutation deleting the ``key:`` line of a calibration file."""
    def drop(path: Path) -> None:
        lines = path.read_text().splitlines(keepends=True)
        kept = [line for line in lines if not line.startswith(f"{key}:")]
        assert len(kept) == len(lines) - 1
        path.write_text("".join(kept))
    return drop


Case = tuple[Callable[[Path], Path], Callable[[Path], None], str]
"""(the file a case corrupts, given the raw root; how; the message naming what is wrong)."""

SCAN_CASES: dict[str, Case] = {
    "truncated scan": (_bad_scan, lambda p: p.write_bytes(b"\0" * 20),
                       "size 20 bytes is not a multiple of 16"),
    "empty scan": (_bad_scan, lambda p: p.write_bytes(b""), "Velodyne scan is empty"),
    "NaN points": (_bad_scan, _with_nan, "Velodyne scan has non-finite values"),
}
CASES: dict[str, Case] = {
    **SCAN_CASES,
    "no P_rect_02": (_cam_to_cam, _drop_key("P_rect_02"), "missing key 'P_rect_02'"),
    "no image size": (_cam_to_cam, _drop_key("S_rect_02"), "missing key 'S_rect_02'"),
}


@pytest.fixture
def raw(kitti_sample: Path, tmp_path: Path) -> Path:
    """A writable copy of the real sample with its first three scans."""
    return copy_sample(kitti_sample, tmp_path / "raw", scans=len(FRAMES))


def _corrupt(raw: Path, case: str) -> Path:
    """Apply ``case`` to ``raw``; the corrupted file."""
    target, mutate, _ = CASES[case]
    path = target(raw)
    mutate(path)
    return path


@pytest.mark.parametrize("case", CASES)
def test_bad_input_is_named_and_written_maps_stay(raw, tmp_path, case):
    workdir = tmp_path / "work"
    assert _depth(raw, workdir).exit_code == 0
    before = _pngs(workdir)
    assert all(before.values())
    path = _corrupt(raw, case)
    _assert_error(_depth(raw, workdir, "--force"), path, CASES[case][2])
    assert _pngs(workdir) == before
    assert not list(workdir.rglob("*.tmp"))


@pytest.mark.parametrize("case", SCAN_CASES)
def test_skip_policy_records_the_bad_scan(raw, tmp_path, case):
    workdir = tmp_path / "work"
    path = _corrupt(raw, case)
    result = _depth(raw, workdir, "--on-error", "skip")
    assert result.exit_code == 0, result.output
    assert "skipped 1 frame(s)" in result.output
    assert f"{path.resolve()}: {CASES[case][2]}" in result.output
    report = json.loads((workdir / "depth" / "report.json").read_text())
    assert [s["path"] for s in report["skipped"]] == [str(path.resolve())]
    assert report["written"] == len(FRAMES) - 1
    written = {f for f, png in _pngs(workdir).items() if png}
    assert written == set(FRAMES) - {BAD_FRAME}


MISSING_DRIVE = f"{DATE}_drive_0099_sync"


def _export(raw: Path, tmp_path: Path, lines: list[str], *extra: str) -> tuple[Result, Path]:
    """``--export-eval`` of a split file holding ``lines``; (result, the npz path)."""
    split, out = tmp_path / "split.txt", tmp_path / "eval.npz"
    split.write_text("".join(f"{line}\n" for line in lines))
    return _depth(raw, tmp_path / "work", "--export-eval", split, out, *extra), out


def test_export_eval_names_a_missing_drive(raw, tmp_path):
    result, out = _export(raw, tmp_path, [f"{DATE}/{MISSING_DRIVE} 0000000000 l"])
    _assert_error(result, raw / DATE / MISSING_DRIVE, "split sample")
    assert "drive not found" in result.output
    assert not out.exists()


def test_export_eval_skips_a_missing_drive(raw, tmp_path):
    good = f"{DATE}/{DRIVE} {BAD_FRAME:010d} l"
    result, out = _export(raw, tmp_path, [f"{DATE}/{MISSING_DRIVE} 0000000000 l", good],
                          "--on-error", "skip")
    assert result.exit_code == 0, result.output
    assert "1 sample(s)" in result.output and "skipped 1" in result.output
    assert str((raw / DATE / MISSING_DRIVE).resolve()) in result.output
    with np.load(out, allow_pickle=False) as npz:
        assert sorted(npz.files) == ["depth_00000", "samples"]
        assert npz["samples"].tolist() == [good]
        assert npz["depth_00000"].shape == (375, 1242)
        assert np.count_nonzero(npz["depth_00000"]) > 15000


@pytest.mark.parametrize("level", ["date folder", "drive folder"])
def test_export_eval_accepts_every_raw_root(raw, tmp_path, level):
    root = raw / DATE if level == "date folder" else raw / DATE / DRIVE
    good = f"{DATE}/{DRIVE} {BAD_FRAME:010d} l"
    result, out = _export(root, tmp_path, [good])
    assert result.exit_code == 0, result.output
    with np.load(out, allow_pickle=False) as npz:
        assert npz["samples"].tolist() == [good]


def test_bad_oxts_packet_is_not_silently_left_uncompensated(raw, tmp_path):
    """A frame whose packet is bad cannot be compensated: an error naming the packet, or
    under skip a recorded skip of that frame (never a silently uncompensated map)."""
    packet = raw / DATE / DRIVE / "oxts" / "data" / f"{BAD_FRAME:010d}.txt"
    packet.write_text("1 " * 29)
    failed = _depth(raw, tmp_path / "work")
    assert failed.exit_code == 1
    assert f"{packet.name}:1: expected 30 fields, found 29" in failed.output
    skipped = _depth(raw, tmp_path / "work", "--on-error", "skip")
    assert skipped.exit_code == 0, skipped.output
    assert "skipped 1 frame(s)" in skipped.output and packet.name in skipped.output
    assert not depth_png_path(tmp_path / "work", DRIVE, 2, BAD_FRAME).exists()
    assert depth_png_path(tmp_path / "work", DRIVE, 2, BAD_FRAME + 1).exists()


@pytest.mark.parametrize("extra", [("--frames", "abc"), ("--camera", "4")])
def test_usage_errors_exit_2(raw, tmp_path, extra):
    workdir = tmp_path / "work"
    result = _depth(raw, workdir, *extra)
    assert result.exit_code == 2, result.output
    assert not (workdir / "depth").exists()
