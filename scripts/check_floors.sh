#!/usr/bin/env bash
# Keeps pyproject.toml's dependency floors honest: a fresh venv gets every core
# dependency at the lowest release its floor allows (uv --resolution lowest-direct; no
# torch, no extras), then every data stage runs (scripts/data_stages.sh).
# Usage: bash scripts/check_floors.sh   (a few minutes: it downloads the old releases)
set -euo pipefail
repo=$(cd "$(dirname "$0")/.." && pwd)
work=$(mktemp -d "${TMPDIR:-/tmp}/geoprep-floors.XXXXXX")
trap 'rm -rf "$work"' EXIT
python3 -m venv "$work/venv"
"$work/venv/bin/pip" install --quiet uv
"$work/venv/bin/uv" pip install --quiet --python "$work/venv/bin/python" \
    --resolution lowest-direct "$repo"
bash "$repo/scripts/data_stages.sh" "$work/venv" "$work/run"
