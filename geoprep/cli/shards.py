"""``geoprep build-shards`` and ``geoprep verify``."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated

import typer

from geoprep.cli.common import (OnErrorChoice, QuietOpt, RawArg, SchedulerOpt, WorkdirOpt, app,
                                handles_errors, parse_size, show_progress)


class FormatChoice(str, Enum):
    parquet = "parquet"
    hdf5 = "hdf5"
    both = "both"


class ModeChoice(str, Enum):
    stereo = "stereo"
    mono = "mono"
    both = "both"


class CodecChoice(str, Enum):
    raw = "raw"
    png = "png"
    jpeg = "jpeg"


class HashChoice(str, Enum):
    blake3 = "blake3"
    sha256 = "sha256"


@app.command("build-shards")
@handles_errors
def build_shards(
    raw: RawArg = None,
    splits: Annotated[list[str] | None, typer.Option(
        "--splits", metavar="DIR|FILE|NAME=FILE",
        help="Split files, repeatable: a folder (every `*_files.txt` in it, e.g. "
             "`splits/eigen_zhou` -> train, val), a file (`test_files.txt` -> test) or "
             "NAME=FILE; the standard splits ship with geoprep and go by name: `eigen_zhou`, "
             "`eigen_full`, `eigen/test_files.txt` (or `eigen`), `eigen_benchmark`. Lines as `2011_09_26/2011_09_26_drive_0002_sync 0000000069 "
             "l` (l = image_02, r = image_03). Without a train or val file, train and val are "
             "all frames of the raw root's drives (less any test split's drives) divided by "
             "--val-fraction.", show_default=False)] = None,
    format: Annotated[FormatChoice, typer.Option(
        "--format", help="parquet (opens with pyarrow, pandas, Hugging Face datasets), hdf5 "
                         "(h5py) or both (same records, same order).")] = FormatChoice.parquet,
    samples_per_shard: Annotated[int | None, typer.Option(
        min=1, help="Records per shard file. Default: pack by --shard-mb.",
        show_default=False)] = None,
    shard_mb: Annotated[float | None, typer.Option(
        min=0.001, help="Target shard size in MiB, packed by an estimate of each record's "
                        "bytes (default 256).", show_default=False)] = None,
    mode: Annotated[ModeChoice, typer.Option(
        help="stereo: store the other side's image (image_stereo). mono: store frames - 1 "
             "and + 1 (image_prev, image_next) and their OXTS poses T_prev_cur, T_next_cur; "
             "only samples with both neighbours (the eigen_zhou convention). both: "
             "all of them.")] = ModeChoice.both,
    resize: Annotated[str | None, typer.Option(
        metavar="WxH", help="Resize images once at build time (cv2.INTER_AREA; masks "
                            "nearest-neighbour) to W x H, e.g. 640x192; K is scaled to "
                            "match. Depth ground truth stays at native size. Default: the "
                            "original PNG bytes, copied.", show_default=False)] = None,
    image_codec: Annotated[CodecChoice | None, typer.Option(
        help="Encoding of resized images: raw (uint8 RGB, decodes by a memory copy; "
             "default), png (lossless, ~4 ms to decode 640x192), jpeg (q95, lossy, "
             "~0.8 ms). Native images are always their own PNG bytes.",
        show_default=False)] = None,
    val_fraction: Annotated[float, typer.Option(
        min=0.0, max=0.99, help="Without train/val split files: the fraction of frames put "
                                "in val, chosen per block of 10 consecutive frames by a "
                                "hash of (drive, block), so the same on every machine. "
                                "Train and val each keep at least one block where there are "
                                "two; a single block (e.g. the 6 frames of the KITTI sample) "
                                "is train.")] = 0.1,
    workers: Annotated[int, typer.Option(
        min=0, help="Processes writing shards in parallel (one shard each at a time); 0 = "
                    "one per CPU core.")] = 0,
    scheduler: SchedulerOpt = None,
    on_error: Annotated[OnErrorChoice, typer.Option(
        help="fail: stop at the first bad sample (corrupt PNG, truncated scan, missing "
             "mask or gravity row, a split line naming a missing frame); shards finished "
             "so far stay and a re-run resumes. skip: leave the sample out and record the "
             "reason in the manifest and the summary.")] = OnErrorChoice.fail,
    allow_test_leakage: Annotated[bool, typer.Option(
        "--allow-test-leakage",
        help="Build even when a train/val sample comes from a drive of a test split "
             "(the standard protocol forbids it); recorded in the manifest.")] = False,
    hash: Annotated[HashChoice, typer.Option(
        "--hash", help="Checksum of each shard file in the manifest, which `geoprep verify` "
                       "checks: blake3 (cryptographic, ~5x faster than sha256) or sha256 (for "
                       "provenance tools that expect it). The shards' bytes are the same "
                       "either way; switching rewrites them.")] = HashChoice.blake3,
    dry_run: Annotated[bool, typer.Option(
        "--dry-run", "--plan-only",
        help="Plan only, write nothing: resolve every split line against the raw tree, run "
             "the leakage guard, and report samples, shards, drives and estimated bytes per "
             "split, with the samples that cannot be built listed per drive as frame ranges "
             "and the stage outputs still to make. Reads folder listings and file sizes "
             "only: seconds for the full eigen_zhou + Eigen test lists.")] = False,
    workdir: WorkdirOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Training shards: one record per sample (a frame of one camera side), joining the
    images, K, baseline, gravity, OXTS poses, the category mask and sparse LiDAR depth.

    Writes `<workdir>/shards/<split>/<split>-00000.parquet` (or `.h5`) and, last,
    `<workdir>/shards/manifest.json` (format, schema version, every shard's samples,
    bytes and checksum (BLAKE3, or sha256 with `--hash sha256`), skipped samples,
    provenance). Needs `geoprep gravity` and
    `geoprep segment` outputs in the workdir; depth is projected inline (or read from
    `geoprep depth`'s maps when present). The record schema is
    `schemas/shard_record.json`. Samples of all drives are interleaved across shards.
    Each shard is written under a temporary name and renamed when complete: an
    interrupted build (even kill -9) re-run with the same arguments resumes and ends
    byte-identical to an uninterrupted one. Check a build with `geoprep verify`.

    Examples:

        geoprep build-shards --splits eigen_zhou --splits eigen/test_files.txt --mode mono --resize 640x192

        geoprep build-shards /data/kitti_raw --splits eigen_zhou --splits eigen/test_files.txt --dry-run

        geoprep build-shards /data/kitti_raw --format both --samples-per-shard 512 --workers 8

        geoprep build-shards --scheduler tcp://scheduler:8786 --on-error skip
    """
    from geoprep.stages.shards import ShardOptions, format_summary, run_build_shards
    from geoprep.io.lock import workdir_lock
    from geoprep.workdir import record_raw_root, resolve_raw_root, workdir_path

    wd = workdir_path(workdir)
    root = resolve_raw_root(raw, wd)
    formats = ("parquet", "hdf5") if format is FormatChoice.both else (format.value,)
    options = ShardOptions(
        splits=tuple(splits or ()), formats=formats, samples_per_shard=samples_per_shard,
        shard_mb=shard_mb, mode=mode.value, resize=parse_size(resize) if resize else None,
        codec=image_codec.value if image_codec else None, val_fraction=val_fraction,
        workers=workers, scheduler=scheduler, on_error=on_error.value,
        allow_test_leakage=allow_test_leakage, hash=hash.value)
    if dry_run:  # writes nothing, so takes no workdir lock
        from geoprep.stages.shards_dry_run import format_dry_run, run_dry_run

        typer.echo(format_dry_run(run_dry_run(root, wd, options)))
        return
    with workdir_lock(wd, "build-shards"):
        summary = run_build_shards(root, wd, options, progress=show_progress(quiet))
        record_raw_root(wd, root)
    typer.echo(format_summary(summary))


@app.command()
@handles_errors
def verify(
    shards: Annotated[Path, typer.Argument(
        help="The shards folder holding manifest.json, e.g. `<workdir>/shards`.")],
    as_json: Annotated[bool, typer.Option(
        "--json", help="Print the report as one JSON object (ok, folder, files, records, "
                       "problems, seconds) instead of the summary.")] = False,
) -> None:
    """Re-check a build: every shard's size and checksum (BLAKE3 or sha256, as the
    manifest records it; manifest versions 1 and 2) against the manifest, its schema
    and version, its record count, and that every record decodes (images, mask, depth).

    Exits 1 and lists each problem with its shard and record if anything is wrong.
    """
    from geoprep.stages.verify import format_report, report_json, run_verify

    report = run_verify(shards)
    typer.echo(report_json(report) if as_json else format_report(report))
    if not report.ok:
        raise typer.Exit(1)
