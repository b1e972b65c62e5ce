"""The fault suite: Hypothesis mutates one input file of a tiny synthetic drive
(calibration, OXTS packets and timestamps, Velodyne timestamps, PNG, ``.bin``, split
file, manifest) and runs a stage on it in-process; and one input of ``train`` and
``evaluate`` (the shards and manifest, a run's checkpoint and config.json, predictions
and ground truth: see the section at the end). Whatever the mutation, the stage:

- exits 1 with one ``error:`` line naming the mutated file, or
- exits 0 with outputs byte-identical to the clean run's, or (``--on-error skip``) a
  recorded skip naming the mutated file;
- never prints a traceback and never writes outside its workdir.

Mutations are the faults each format can detect: for a line of numbers, a bad token, a
missing or extra one, a repeated or swapped line; for a PNG, any truncation, flipped or
appended byte (its CRCs catch them); for a scan, a size off 16 bytes or an absurd value.
A plausible-but-wrong number is not a fault any reader can see, and is not generated.

Bounded for CI (``HYPOTHESIS_PROFILE=ci``, the default: ~360 examples, derandomised);
``HYPOTHESIS_PROFILE=deep`` runs 20x more with fresh randomness (~7000).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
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


def check(lab: Lab, stage: str, policy: str, mutated: Path):
    """Run ``stage`` on the mutated case and assert the suite's contract; the result."""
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
        return result
    assert result.exit_code == 0, result.output
    if outputs(stage, lab.work) != lab.baseline[stage]:
        assert policy == "skip" and str(mutated) in skipped_paths(stage, lab.work), \
            f"{stage} exited 0 with outputs that differ from the clean run's:\n{result.output}"
    return result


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
    """Also: every packet gravity keeps has its clean time (a deleted line shifts none)."""
    lab.reset()
    path = lab.drive() / "oxts" / "timestamps.txt"
    apply_text(path, edit)
    if check(lab, stage, policy, path).exit_code == 0 and stage == "gravity":
        times = {}
        for name, table in (("clean", lab.baseline["gravity"]["gravity.parquet"]),
                            ("case", (lab.work / "gravity.parquet").read_bytes())):
            rows = pq.read_table(pa.BufferReader(table), columns=["frame", "timestamp_ns"])
            times[name] = dict(zip(*rows.to_pydict().values()))
        assert all(times["clean"][f] == t for f, t in times["case"].items()), times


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

BYTE_EDITS = ("truncate", "flip", "append", "empty", "delete")


def mutate_bytes(path: Path, kind: str, at: int, value: int) -> None:
    """Truncate at, flip the byte at (xor value), append, empty or delete ``path``."""
    if kind == "delete":
        path.unlink()
        return
    data = bytearray(path.read_bytes())
    if kind == "truncate":
        data = data[:at % max(len(data), 1)]
    elif kind == "flip":
        data[at % len(data)] ^= value
    elif kind == "append":
        data += bytes([value]) * (1 + at % 64)
    else:
        data = bytearray()
    path.write_bytes(bytes(data))


@budget(20)
@given(frame=st.integers(0, FRAMES - 1), side=st.sampled_from(("image_02", "image_03")),
       kind=st.sampled_from(("truncate", "flip", "append", "empty")),
       at=st.integers(0, 10 ** 6), value=st.integers(1, 255),
       stage=st.sampled_from(("segment", "build-shards")), policy=st.sampled_from(("fail", "skip")))
def test_png_faults(lab, frame, side, kind, at, value, stage, policy):
    lab.reset()
    path = lab.drive() / side / "data" / f"{frame:010d}.png"
    mutate_bytes(path, kind, at, value)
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


# train and evaluate ------------------------------------------------------------------
# One clean run trained for one step on the lab's shards is shared by every example; each
# example mutates a copy of one input the stage reads and runs the stage on it. "The same
# result" is the clean run's weights (train) or eval.json metrics (evaluate).

TRAIN = ["--height", "64", "--width", "64", "--batch-size", "2", "--max-steps", "1",
         "--workers", "0", "--keep-checkpoints", "0", "--quiet"]
EVAL = ["--split", "train", "--crop", "none", "--pictures", "0", "--quiet"]
GT_LINES = ["2011_09_26/2011_09_26_drive_0002_sync 0000000069 l",
            "2011_09_26/2011_09_26_drive_0002_sync 0000000070 r"]


def weights(run: Path) -> dict:
    import torch
    return torch.load(run / "checkpoints" / "last.pt", weights_only=True)["model"]


def same_weights(a: dict, b: dict) -> bool:
    import torch
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def metrics(path: Path) -> dict:
    return json.loads(path.read_text())["caps"]


class TrainLab:
    """The clean inputs of train and evaluate (under ``root/clean``) and their results;
    ``case`` is the one folder each example mutates a copy in."""

    def __init__(self, lab: Lab, root: Path):
        self.clean = root / "clean"
        self.clean.mkdir()
        shutil.copytree(lab.clean_shards, self.clean / "shards")
        self.case = root / "case"
        run = self.clean / "run"
        assert self.invoke("train", self.clean / "shards", *TRAIN, "--out", run).exit_code == 0
        self.weights = weights(run)
        self.resumed = self.resume(self.clean)
        assert self.resumed is not None and not same_weights(self.resumed, self.weights)
        self.make_ground_truth(self.clean)
        self.eval_run = self.evaluate_run(self.clean)
        self.eval_npz = self.evaluate_predictions(self.clean, "gt.npz")
        self.eval_tree = self.evaluate_predictions(self.clean, "annotated")
        assert self.eval_run and self.eval_npz and self.eval_tree
        assert self.eval_npz != self.eval_tree  # the tree's maps are quantised to 1/256 m

    @staticmethod
    def invoke(*args):
        return CliRunner().invoke(app, [str(a) for a in args])

    @staticmethod
    def make_ground_truth(folder: Path) -> None:
        """predictions.npy (2, 32, 64) disparities, gt.npz and an annotated tree (48x96)."""
        from geoprep.io.depth_png import depth_to_uint16
        from geoprep.io.eval_npz import write_eval_npz
        rng = np.random.default_rng(5)
        maps = [np.where(rng.random((48, 96)) < 0.4, rng.uniform(1, 60, (48, 96)), 0)
                .astype(np.float32) for _ in GT_LINES]
        np.save(folder / "predictions.npy", rng.uniform(0.02, 0.3, (2, 32, 64)).astype(np.float32))
        write_eval_npz(folder / "gt.npz", GT_LINES, maps)
        for line, depth in zip(GT_LINES, maps):
            drive, frame, side = line.split()[0].split("/")[1], *line.split()[1:]
            png = (folder / "annotated" / "val" / drive / "proj_depth" / "groundtruth"
                   / f"image_0{2 if side == 'l' else 3}" / f"{frame}.png")
            png.parent.mkdir(parents=True, exist_ok=True)
            png.write_bytes(cv2_png(depth_to_uint16(depth)))
        (folder / "split.txt").write_text("\n".join(GT_LINES) + "\n")

    def reset(self, *names: str) -> None:
        if self.case.exists():
            shutil.rmtree(self.case)
        self.case.mkdir()
        for name in names:
            (shutil.copytree if (self.clean / name).is_dir() else shutil.copy)(
                self.clean / name, self.case / name)

    def resume(self, folder: Path, run: Path | None = None):
        """Weights after ``train --resume`` one more step on a copy of the clean run."""
        run = run or folder / "resumed"
        if run != folder / "run":
            shutil.copytree(self.clean / "run", run)
        result = self.invoke("train", self.clean / "shards", *TRAIN[:6], "--max-steps", "2",
                             *TRAIN[8:], "--resume", "--out", run)
        return result if result.exit_code else weights(run)

    def evaluate_run(self, folder: Path, out: Path | None = None):
        out = out or folder / "eval" / "eval.json"
        result = self.invoke("evaluate", folder / "run", self.clean / "shards", *EVAL,
                             "--out", out)
        return result if result.exit_code else metrics(out)

    def evaluate_predictions(self, folder: Path, gt: str, out: Path | None = None):
        out = out or folder / "eval" / f"{gt}.json"
        result = self.invoke("evaluate", "--predictions", folder / "predictions.npy",
                             "--ground-truth", folder / gt, "--split-file",
                             folder / "split.txt", "--crop", "none", "--quiet", "--out", out)
        return result if result.exit_code else metrics(out)


def cv2_png(image: np.ndarray) -> bytes:
    import cv2
    ok, data = cv2.imencode(".png", image)
    assert ok
    return data.tobytes()


@pytest.fixture(scope="module")
def train_lab(lab, tmp_path_factory) -> TrainLab:
    import torch
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield TrainLab(lab, tmp_path_factory.mktemp("train_faults"))
    torch.set_num_threads(threads)


def check_result(tl: TrainLab, run, same, mutated: Path, capfd, outputs: Path) -> None:
    """``run()`` -> the stage's result (weights or metrics) or its failed CliRunner result:
    assert exit 1 with one line naming ``mutated`` and nothing on the process's own
    stderr (a C library's message), or ``same(result)``; nothing written outside
    ``outputs``."""
    capfd.readouterr()
    before = snapshot(tl.case, outputs)
    result = run()
    assert snapshot(tl.case, outputs) == before, "a write outside the stage's outputs"
    stray = capfd.readouterr()
    assert not stray.err.strip() and not stray.out.strip(), f"stray output: {stray}"
    if isinstance(result, dict):
        assert same(result), "the stage exited 0 with a result other than the clean run's"
        return
    assert result.exception is None or isinstance(result.exception, SystemExit), \
        f"raised {result.exception!r}:\n{result.output}"
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert result.exit_code == 1 and len(lines) == 1 and lines[0].startswith("error: "), \
        result.output
    named = str(mutated) if mutated.exists() else f"{mutated.parent.name}/{mutated.name}"
    assert named in lines[0], f"the error does not name {mutated}: {lines[0]}"


@budget(8)
@given(target=st.sampled_from(("manifest", "shard")), kind=st.sampled_from(BYTE_EDITS),
       edit=st.sampled_from(MANIFEST_EDITS), at=st.integers(0, 10 ** 6),
       value=st.integers(1, 255), file=st.sampled_from(BAD_FILES))
def test_train_input_faults(train_lab, capfd, target, kind, edit, at, value, file):
    tl = train_lab
    tl.reset("shards")
    shards = tl.case / "shards"
    if target == "manifest":
        path = shards / "manifest.json"
        mutate_manifest(path, edit, at, file)
    else:
        files = sorted(shards.glob("*/*.parquet"))
        path = files[at % len(files)]
        mutate_bytes(path, kind, at // len(files), value)
    run = tl.case / "run"

    def train():
        result = tl.invoke("train", shards, *TRAIN, "--out", run)
        return result if result.exit_code else weights(run)
    check_result(tl, train, lambda w: same_weights(w, tl.weights),
                 path if target == "shard" else shards, capfd, run)


CHECKPOINT_EDITS = ("nan", "inf", "shape", "half", "int", "drop_weight", "extra_weight",
                    "drop_key", "format", "not_tensor", "config_text", "config_key",
                    "config_value", "step")


def mutate_checkpoint(path: Path, kind: str, at: int) -> None:
    """Rewrite a loadable checkpoint with one defect in its content."""
    import torch
    state = torch.load(path, weights_only=True)
    model = state["model"]
    names = sorted(k for k, v in model.items() if v.is_floating_point() and v.numel() > 1)
    name = names[at % len(names)]
    config = json.loads(state["config"])
    field = sorted(config)[at % len(config)]
    if kind in ("nan", "inf"):
        model[name] = model[name].clone()
        model[name].view(-1)[at % model[name].numel()] = float(kind)
    elif kind == "shape":
        model[name] = model[name].reshape(-1)[:-1].clone()
    elif kind in ("half", "int"):
        model[name] = model[name].to(torch.float16 if kind == "half" else torch.int64)
    elif kind == "drop_weight":
        del model[name]
    elif kind == "extra_weight":
        model["extra.weight"] = torch.zeros(3)
    elif kind == "drop_key":
        del state[sorted(state)[at % len(state)]]
    elif kind == "format":
        state["format"] = "geoprep.train.checkpoint/0"
    elif kind == "not_tensor":
        model[name] = 1.0
    elif kind == "config_text":
        state["config"] = state["config"][:at % len(state["config"])]
    elif kind == "config_key":
        del config[field]
        state["config"] = json.dumps(config)
    elif kind == "config_value":
        config[field] = [None, "x", -1, 1e308, {"a": 1}][at % 5]
        state["config"] = json.dumps(config)
    elif kind == "step":
        state[["epoch", "batch", "step"][at % 3]] = [-1, "x", 1.5, None][at % 4]
    torch.save(state, path)


@budget(10)
@given(target=st.sampled_from(("checkpoint", "checkpoint_bytes", "config.json")),
       kind=st.sampled_from(CHECKPOINT_EDITS), byte_edit=st.sampled_from(BYTE_EDITS),
       text=text_edit(LINE_EDITS, ["nan", "null", "x", "-1", "1e999", "[]"]),
       at=st.integers(0, 10 ** 6), value=st.integers(1, 255),
       stage=st.sampled_from(("evaluate", "resume")))
def test_run_folder_faults(train_lab, capfd, target, kind, byte_edit, text, at, value, stage):
    tl = train_lab
    tl.reset("run")
    run = tl.case / "run"
    if target == "config.json":
        path = run / "config.json"
        apply_text(path, text)
    else:
        path = run / "checkpoints" / "last.pt"
        if target == "checkpoint":
            mutate_checkpoint(path, kind, at)
        else:
            mutate_bytes(path, byte_edit, at, value)
    if stage == "evaluate":
        out = tl.case / "eval"
        check_result(tl, lambda: tl.evaluate_run(tl.case, out / "eval.json"),
                     lambda m: m == tl.eval_run, path, capfd, out)
    else:
        check_result(tl, lambda: tl.resume(tl.case, run),
                     lambda w: same_weights(w, tl.resumed), path, capfd, run)


ARRAY_EDITS = ("nan", "inf", "negative", "zero", "ndim", "count", "float64", "int", "bool",
               "object", "fortran", "scalar")
"""Defects of a predictions or ground-truth array. What is no defect is not generated: a
plausible value (a float16 rounding; a zero in ground truth, which means no measurement)
or another map size (predictions are resized to each ground-truth map's own size)."""


def bad_array(array: np.ndarray, kind: str, at: int) -> np.ndarray:
    """``array`` with one defect in its values, shape or dtype."""
    out = array.copy()
    flat = out.reshape(-1)
    if kind in ("nan", "inf", "negative", "zero"):
        flat[at % flat.size] = {"nan": np.nan, "inf": np.inf, "negative": -1.0, "zero": 0.0}[kind]
    elif kind == "ndim":
        out = out.reshape(-1)
    elif kind == "count":
        out = out[:-1] if out.ndim == 3 else np.stack([out, out])
    elif kind in ("float64", "int", "bool"):
        out = out.astype({"float64": np.float64, "int": np.int64, "bool": bool}[kind])
    elif kind == "object":
        out = out.astype(object)
    elif kind == "fortran":
        out = np.asfortranarray(out)
    elif kind == "scalar":
        out = np.float32(1.0)
    return out


@budget(10)
@given(target=st.sampled_from(("predictions", "npz", "npz_bytes", "tree_png", "tree_depth")),
       kind=st.sampled_from(ARRAY_EDITS), byte_edit=st.sampled_from(BYTE_EDITS),
       key=st.sampled_from(("samples", "depth_00000", "depth_00001", "extra")),
       at=st.integers(0, 10 ** 6), value=st.integers(1, 255))
def test_predictions_and_ground_truth_faults(train_lab, capfd, target, kind, byte_edit, key,
                                             at, value):
    tl = train_lab
    tl.reset("predictions.npy", "gt.npz", "annotated", "split.txt")
    gt = "annotated" if target.startswith("tree") else "gt.npz"
    if target == "predictions":
        path = tl.case / "predictions.npy"
        if byte_edit in ("truncate", "flip") and at % 2:  # .npy has no checksum: a flip
            mutate_bytes(path, byte_edit, at % 128 if byte_edit == "flip" else at, value)
            # in the data is a plausible number; one in the 128-byte header is a fault
        else:
            array = bad_array(np.load(path), kind, at)
            np.save(path, array, allow_pickle=array.dtype == object)
    elif target == "npz":
        path = tl.case / "gt.npz"
        with np.load(path) as data:
            arrays = {k: data[k] for k in data.files}
        if key == "extra":
            arrays["depth_00002"] = arrays["depth_00000"]
        elif at % 3 == 0:
            del arrays[key]
        elif key == "samples":  # a line missing, or lines that match no prediction
            arrays[key] = arrays[key][:1] if at % 3 == 1 else np.array(["x y z"] * 2)
        else:
            arrays[key] = bad_array(arrays[key], kind if kind != "zero" else "negative", at)
        np.savez(path, **arrays)  # an object array is pickled: geoprep must refuse it
    elif target == "npz_bytes":
        path = tl.case / "gt.npz"
        mutate_bytes(path, byte_edit, at, value)
    else:
        path = sorted((tl.case / "annotated").rglob("*.png"))[at % 2]
        if target == "tree_png":
            mutate_bytes(path, byte_edit, at, value)
        else:
            import cv2
            depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            # another size is no defect: predictions are resized to each map's own size
            variants = [(depth // 256).astype(np.uint8), np.dstack([depth] * 3)]
            path.write_bytes(cv2_png(variants[at % len(variants)]))
    out = tl.case / "eval"
    clean = tl.eval_tree if gt == "annotated" else tl.eval_npz
    check_result(tl, lambda: tl.evaluate_predictions(tl.case, gt, out / "eval.json"),
                 lambda m: m == clean, path, capfd, out)
