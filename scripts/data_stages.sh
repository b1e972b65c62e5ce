#!/usr/bin/env bash
# Runs every data stage of an installed geoprep, with no torch, in an empty folder.
# Usage: scripts/data_stages.sh VENV FOLDER  (VENV holds bin/geoprep and bin/python)
# Exits non-zero at the first failing stage, or if torch is importable in VENV.
set -euo pipefail
venv=$(cd "$1" && pwd)
mkdir -p "$2" && cd "$2"
export PATH="$venv/bin:$PATH" GEOPREP_WORKDIR="$PWD/geoprep-work"
if python -c "import torch" 2>/dev/null; then
    echo "data_stages: torch is installed in $venv (a data-only install must not pull it)" >&2
    exit 1
fi
python - <<'PY'
from importlib.metadata import version
print("versions:", ", ".join(f"{p} {version(p)}" for p in (
    "numpy", "scipy", "opencv-python-headless", "onnxruntime", "onnx", "h5py", "pyarrow", "blake3",
    "isal", "imagecodecs", "typer", "tqdm")))
PY
geoprep --version
# a usage error is a one-screen message and exit 2, not a traceback
status=0; geoprep segment --camera 7 > usage.out 2>&1 || status=$?
if [ "$status" -ne 2 ] || grep -q Traceback usage.out; then
    echo "data_stages: a usage error gave exit $status:" >&2; cat usage.out >&2; exit 1
fi
geoprep synth raw --frames 12 --size 320x96 -q
geoprep gravity raw -q
geoprep depth -q
geoprep segment --model demo -q
geoprep build-shards --format both -q
geoprep verify geoprep-work/shards
python - <<'PY'
from geoprep.shards.reader import iter_records
records = list(iter_records("geoprep-work/shards", split="train"))
assert records and records[0]["depth_value"].size > 0, "no records or no depth"
print(f"plain reader: {len(records)} train records")
PY
# stereo shards hold a null T_prev_cur / T_next_cur in every record: pyarrow's own
# Parquet reader must open them (shard schema v2: a null fixed-size list was unreadable
# before pyarrow 26, apache/arrow GH-35692)
cp -r geoprep-work stereo-work && rm -r stereo-work/shards
geoprep build-shards -w stereo-work --mode stereo -q
geoprep verify stereo-work/shards
python - <<'PY'
import glob
import pyarrow.parquet as pq
files = sorted(glob.glob("geoprep-work/shards/*/*.parquet") + glob.glob("stereo-work/shards/*/*.parquet"))
nulls = sum(pq.read_table(f).column("T_prev_cur").null_count for f in files)
assert files and nulls, f"{len(files)} shards, {nulls} null poses"
print(f"pq.read_table: {len(files)} shards, {nulls} null poses")
PY
# training needs the train extra: the error says so in one line, exit 1
if geoprep train > train.out 2>&1; then
    echo "data_stages: geoprep train ran without torch" >&2; exit 1
fi
grep -q "pip install 'geoprep\[train\]'" train.out && [ "$(wc -l < train.out)" -eq 1 ] || {
    echo "data_stages: geoprep train without torch said:" >&2; cat train.out >&2; exit 1; }
echo "data_stages: OK (synth, gravity, depth, segment, build-shards, verify, reader, pq.read_table; no torch)"
