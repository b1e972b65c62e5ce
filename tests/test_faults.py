"""The fault suite: Hypothesis mutates one input file of a tiny synthetic drive
(calibration, OXTS packets and timestamps, Velodyne timestamps, PNG, ``.bin``, split
file, manifest) and runs a stage on it in-process. Whatever the mutation, the stage:

- exits 1 with one ``error:`` line naming the mutated file, or
- exits 0 with outputs byte-identical to the clean run's, or (``--on-error skip``) a
  recorded skip naming the mutated file;
- never prints a traceback and never writes outside its workdir.

Mutations are the faults each format can detect: for a line of numbers, a bad token, a
missing or extra one, a repeated or swapped line; for a PNG, any truncation, flipped or
appended byte (its CRCs catch them); for a scan, a size off 16 bytes or an absurd value.
A plausible-but-wrong number is not a fault any reader can see, and is not generated.

Bounded for CI (``HYPOTHESIS_PROFILE=ci``, the default: ~300 examples, derandomised);
``HYPOTHESIS_PROFILE=deep`` runs 20x more with fresh randomness (~6000).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from geoprep.cli import app
from geoprep.errors import GeoprepError
from geoprep.shards.reader import iter_records
from geoprep.stages.oracle import synth_workdir
from tests import onnx_models

pytestmark = pytest.mark.faults

PROFILE = os.environ.get("HYPOTHESIS_PROFILE", "ci")
SCALE = {"ci": 2, "deep": 40}[PROFILE]


def budget(examples: int):
    """Hypothesis settings for one target: 2 x ``examples`` in CI, 40 x under ``deep``."""
    return settings(max_examples=examples * SCALE, deadline=None, database=None,
                    derandomize=PROFILE == "ci", print_blob=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture,
                                           HealthCheck.too_slow, HealthCheck.data_too_large])


FRAMES = 4
BUILD = ["--samples-per-shard", "2", "--workers", "1", "--val-fraction", "0.3", "-q"]
BAD_NUMBERS = ["nan", "inf", "-inf", "1e30", "-1e30", "x", "1.2.3", "0x1f", "--1"]


class Lab:
    """A clean drive and workdir, a case folder reused by every example (same paths,
    so clean and mutated outputs compare byte for byte), and the clean outputs."""

    def __init__(self, root: Path):
        raw, work = synth_workdir(root / "source", frames=FRAMES)
        self.clean_raw, self.clean_work = root / "clean_raw", root / "clean_work"
        date = next(p for p in raw.iterdir() if p.name != "truth")
        shutil.copytree(date, self.clean_raw / date.name)  # no truth/: inputs only
        shutil.copytree(work, self.clean_work)
        self.model = onnx_models.colour_classes(root / "model.onnx")
        self.case = root / "case"
        self.raw, self.work = self.case / "raw", self.case / "work"
        drive = next(self.clean_raw.glob("*/*_sync"))
        self.split = root / "train_files.txt"
        self.split.write_text("".join(f"{drive.parent.name}/{drive.name} {f:010d} {s}\n"
                                      for f in (1, 2) for s in "lr"))
        self.baseline: dict[tuple[str, bool], dict[str, bytes]] = {}
        for stage in STAGES:
            self.reset()
            result = self.run(stage, "fail")
            assert result.exit_code == 0, (stage, result.output)
            self.baseline[stage] = outputs(stage, self.work)
        self.reset()
        assert self.run("build-shards", "fail").exit_code == 0
        self.clean_shards = root / "clean_shards"
        shutil.copytree(self.work / "shards", self.clean_shards)
        self.clean_records = record_keys(self.clean_shards)

    def reset(self) -> None:
        if self.case.exists():
            shutil.rmtree(self.case)
        shutil.copytree(self.clean_raw, self.raw)
        shutil.copytree(self.clean_work, self.work)

    def drive(self) -> Path:
        return next(self.raw.glob("*/*_sync"))

    def command(self, stage: str, policy: str) -> list[str]:
        raw, work, on = str(self.raw), str(self.work), ["--on-error", policy]
        return {
            "gravity": ["gravity", raw, "-w", work, "-q", "--workers", "1", *on],
            "depth": ["depth", raw, "-w", work, "-q", "--workers", "1", *on],
            "segment": ["segment", raw, "--model", str(self.model), "-w", work, "-q",
                        "--force", "--batch", "2", *on],
            "build-shards": ["build-shards", raw, "-w", work, *BUILD, *on],
            "build-split": ["build-shards", raw, "-w", work, *BUILD, *on, "--splits",
                            str(self.case / "train_files.txt")],
        }[stage]

    def run(self, stage: str, policy: str):
        if stage == "build-split" and not (self.case / "train_files.txt").exists():
            shutil.copy(self.split, self.case / "train_files.txt")
        return CliRunner().invoke(app, self.command(stage, policy))


STAGES = ("gravity", "depth", "segment", "build-shards", "build-split")
OUTPUTS = {"gravity": ["gravity.parquet"], "depth": ["depth/*/proj_depth/*/*/*.png"],
           "segment": ["masks/*/*/*.png"], "build-shards": ["shards/*/*.parquet"],
           "build-split": ["shards/*/*.parquet"]}
REPORTS = {"gravity": "gravity.report.json", "depth": "depth/report.json",
           "segment": "masks/report.json", "build-shards": "shards/manifest.json",
           "build-split": "shards/manifest.json"}


def outputs(stage: str, work: Path) -> dict[str, bytes]:
    return {p.relative_to(work).as_posix(): p.read_bytes()
            for pattern in OUTPUTS[stage] for p in sorted(work.glob(pattern))}


def skipped_paths(stage: str, work: Path) -> set[str]:
    """Every ``path`` of a ``skipped`` record in the stage's report or manifest."""
    path = work / REPORTS[stage]
    if not path.exists():
        return set()
    found: set[str] = set()

    def walk(node):
        if isinstance(node, dict):
            for key, value in node.items():
                if key == "skipped" and isinstance(value, list):
                    found.update(str(s.get("path")) for s in value if isinstance(s, dict))
                walk(value)
        elif isinstance(node, list):
            for item in node:
                walk(item)
    walk(json.loads(path.read_text()))
    return found


def record_keys(folder: Path) -> list[tuple]:
    return [(r["split"], r["drive"], r["frame"], r["side"]) for r in iter_records(folder)]


def snapshot(folder: Path, skip: Path) -> dict[str, tuple[int, int]]:
    """Size and mtime of every file under ``folder`` outside ``skip``."""
    return {str(p): (p.stat().st_size, p.stat().st_mtime_ns) for p in folder.rglob("*")
            if p.is_file() and not p.is_relative_to(skip)}


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> Lab:
    return Lab(tmp_path_factory.mktemp("faults"))


def check(lab: Lab, stage: str, policy: str, mutated: Path) -> None:
    """Run ``stage`` on the mutated case and assert the suite's contract."""
    before = snapshot(lab.case, lab.work)
    result = lab.run(stage, policy)
    assert result.exception is None or isinstance(result.exception, SystemExit), \
        f"{stage} raised {result.exception!r}:\n{result.output}"
    assert "Traceback" not in result.output
    assert snapshot(lab.case, lab.work) == before, "a write outside the workdir"
    if result.exit_code == 1:
        lines = [line for line in result.output.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("error: "), result.output
        assert str(mutated) in lines[0], f"the error does not name {mutated}: {lines[0]}"
        return
    assert result.exit_code == 0, result.output
    if outputs(stage, lab.work) != lab.baseline[stage]:
        assert policy == "skip" and str(mutated) in skipped_paths(stage, lab.work), \
            f"{stage} exited 0 with outputs that differ from the clean run's:\n{result.output}"


# text mutations ----------------------------------------------------------------------

LINE_EDITS = ("dup_line", "swap_lines", "del_line", "bad_token", "drop_token", "extra_token",
              "empty", "garbage_line", "truncate_lines")


def text_edit(kinds, tokens=BAD_NUMBERS):
    return st.tuples(st.sampled_from(kinds), st.integers(0, 999), st.integers(0, 999),
                     st.sampled_from(tokens))


def apply_text(path: Path, edit) -> None:
    kind, a, b, token = edit
    lines = path.read_text().rstrip("\n").split("\n")
    i = a % len(lines)
    words = lines[i].split(" ")
    j = b % len(words)
    if kind == "dup_line":
        lines.insert(i, lines[i])
    elif kind == "swap_lines" and len(lines) > 1:
        k = (i + 1) % len(lines)
        lines[i], lines[k] = lines[k], lines[i]
    elif kind == "del_line":
        del lines[i]
    elif kind == "bad_token":
        words[j] = token
        lines[i] = " ".join(words)
    elif kind == "drop_token":
        del words[j]
        lines[i] = " ".join(words)
    elif kind == "extra_token":
        words.insert(j, "1.0")
        lines[i] = " ".join(words)
    elif kind == "empty":
        lines = []
    elif kind == "garbage_line":
        lines.insert(i, "garbage")
    elif kind == "truncate_lines":
        lines = lines[:i]
    path.write_text("\n".join(lines) + ("\n" if lines else ""))


CALIBS = ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt")


@budget(24)
@given(name=st.sampled_from(CALIBS), edit=text_edit(LINE_EDITS),
       stage=st.sampled_from(("gravity", "depth", "build-shards")),
       policy=st.sampled_from(("fail", "skip")))
def test_calibration_faults(lab, name, edit, stage, policy):
    lab.reset()
    path = lab.drive().parent / name
    apply_text(path, edit)
    check(lab, stage, policy, path)


@budget(16)
@given(frame=st.integers(0, FRAMES - 1),
       edit=text_edit(("bad_token", "drop_token", "extra_token", "empty", "garbage_line")),
       stage=st.sampled_from(("gravity", "depth")), policy=st.sampled_from(("fail", "skip")))
def test_oxts_packet_faults(lab, frame, edit, stage, policy):
    lab.reset()
    path = lab.drive() / "oxts" / "data" / f"{frame:010d}.txt"
    apply_text(path, edit)
    check(lab, stage, policy, path)


TIMESTAMP_TOKENS = ["nan", "2011-13-01", "12:00:61.0", "x", "2011-01-01T12:00:00"]


@budget(16)
@given(edit=text_edit(("dup_line", "swap_lines", "del_line", "bad_token", "garbage_line",
                       "truncate_lines", "empty"), TIMESTAMP_TOKENS),
       stage=st.sampled_from(("gravity", "depth")), policy=st.sampled_from(("fail", "skip")))
def test_oxts_timestamp_faults(lab, edit, stage, policy):
    lab.reset()
    path = lab.drive() / "oxts" / "timestamps.txt"
    apply_text(path, edit)
    check(lab, stage, policy, path)


@budget(12)
@given(name=st.sampled_from(("timestamps.txt", "timestamps_start.txt", "timestamps_end.txt")),
       edit=text_edit(("dup_line", "swap_lines", "bad_token", "garbage_line"),
                      TIMESTAMP_TOKENS),
       stage=st.sampled_from(("depth", "build-shards")), policy=st.sampled_from(("fail", "skip")))
def test_velodyne_timestamp_faults(lab, name, edit, stage, policy):
    lab.reset()
    path = lab.drive() / "velodyne_points" / name
    apply_text(path, edit)
    check(lab, stage, policy, path)


SPLIT_TOKENS = ["..", "../..", "/etc", "../../x", "9999999999", "x", "nan", "2011_01_01/.."]


@budget(14)
@given(edit=text_edit(("dup_line", "swap_lines", "bad_token", "drop_token", "extra_token",
                       "empty", "garbage_line"), SPLIT_TOKENS),
       policy=st.sampled_from(("fail", "skip")))
def test_split_file_faults(lab, edit, policy):
    lab.reset()
    path = lab.case / "train_files.txt"
    shutil.copy(lab.split, path)
    apply_text(path, edit)
    check(lab, "build-split", policy, path)


# binary mutations ----------------------------------------------------------------------

@budget(20)
@given(frame=st.integers(0, FRAMES - 1), side=st.sampled_from(("image_02", "image_03")),
       kind=st.sampled_from(("truncate", "flip", "append", "empty")),
       at=st.integers(0, 10 ** 6), value=st.integers(1, 255),
       stage=st.sampled_from(("segment", "build-shards")), policy=st.sampled_from(("fail", "skip")))
def test_png_faults(lab, frame, side, kind, at, value, stage, policy):
    lab.reset()
    path = lab.drive() / side / "data" / f"{frame:010d}.png"
    data = bytearray(path.read_bytes())
    if kind == "truncate":
        data = data[:at % len(data)]
    elif kind == "flip":
        data[at % len(data)] ^= value
    elif kind == "append":
        data += bytes([value]) * (1 + at % 64)
    else:
        data = bytearray()
    path.write_bytes(bytes(data))
    check(lab, stage, policy, path)


SCAN_VALUES = [float("nan"), float("inf"), -float("inf"), 1e30, -1e30, 300.0, 1e5]


@budget(20)
@given(frame=st.integers(0, FRAMES - 1), kind=st.sampled_from(("cut", "append", "value", "empty")),
       at=st.integers(0, 10 ** 7), rest=st.integers(1, 15), value=st.sampled_from(SCAN_VALUES),
       stage=st.sampled_from(("depth", "build-shards", "gravity")),
       policy=st.sampled_from(("fail", "skip")))
def test_scan_faults(lab, frame, kind, at, rest, value, stage, policy):
    lab.reset()
    path = lab.drive() / "velodyne_points" / "data" / f"{frame:010d}.bin"
    data = path.read_bytes()
    if kind == "cut":  # a size that is no multiple of 16 (a multiple is a valid scan)
        data = data[:16 * (at % (len(data) // 16)) + rest]
    elif kind == "append":
        data += b"\x01" * rest
    elif kind == "value":
        points = np.frombuffer(data, dtype="<f4").reshape(-1, 4).copy()
        points[at % len(points), rest % 3] = value
        data = points.tobytes()
    else:
        data = b""
    path.write_bytes(data)
    check(lab, stage, policy, path)


# manifest mutations ------------------------------------------------------------------

MANIFEST_EDITS = ("file", "duplicate", "format", "digest", "bytes", "samples", "drop_key",
                  "truncate", "split_name", "extra_key", "second_hash", "old_version")
BAD_FILES = ["/etc/passwd", "../x.parquet", "train/../../x.parquet", ".hidden/x.parquet",
             "train/x.h5", "", "val/train-00000.parquet", "train//x.parquet"]


def mutate_manifest(path: Path, kind: str, at: int, file: str) -> None:
    text = path.read_text()
    doc = json.loads(text)
    split = sorted(doc["splits"])[at % len(doc["splits"])]
    shards = doc["splits"][split]["shards"]
    entry = shards[at % len(shards)]
    if kind == "file":
        entry["file"] = file
    elif kind == "duplicate":
        shards.append(dict(entry))
    elif kind == "format":
        entry["format"] = "hdf5" if entry["format"] == "parquet" else "parquet"
    elif kind == "digest":  # another 64-hex checksum in the entry's own algorithm
        entry["blake3"] = f"{at:064x}"[-64:]
    elif kind == "second_hash":  # one entry may carry exactly one checksum
        entry["sha256"] = f"{at:064x}"[-64:]
    elif kind == "old_version":  # version 1 entries carry sha256, not blake3
        doc["manifest_version"] = 1
    elif kind in ("bytes", "samples"):
        entry[kind] += 1 + at % 3
    elif kind == "drop_key":
        del entry[sorted(entry)[at % len(entry)]]
    elif kind == "truncate":
        path.write_text(text[:at % len(text)])
        return
    elif kind == "split_name":
        doc["splits"]["../" + split] = doc["splits"].pop(split)
    elif kind == "extra_key":
        entry["path"] = "/etc/passwd"
    path.write_text(json.dumps(doc))


@budget(30)
@given(kind=st.sampled_from(MANIFEST_EDITS), at=st.integers(0, 10 ** 6),
       file=st.sampled_from(BAD_FILES))
def test_manifest_faults(lab, kind, at, file):
    folder = lab.case / "shards"
    if folder.exists():
        shutil.rmtree(folder)
    shutil.copytree(lab.clean_shards, folder)
    manifest = folder / "manifest.json"
    mutate_manifest(manifest, kind, at, file)
    result = CliRunner().invoke(app, ["verify", str(folder)])
    assert result.exception is None or isinstance(result.exception, SystemExit), result.output
    assert "Traceback" not in result.output and "root:" not in result.output
    if kind in ("digest", "bytes", "samples") or result.exit_code == 0:
        # a manifest that parses: verify compares it with the files (or it is harmless)
        assert result.exit_code == 1 or json.loads(manifest.read_text()) == \
            json.loads((lab.clean_shards / "manifest.json").read_text()), result.output
    else:
        lines = [line for line in result.output.splitlines() if line.strip()]
        assert result.exit_code == 1 and len(lines) == 1 and str(manifest) in lines[0], \
            result.output
    try:
        keys = record_keys(folder)
    except GeoprepError:
        return
    assert keys == lab.clean_records, "the reader silently read another dataset"
