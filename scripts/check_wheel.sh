#!/usr/bin/env bash
# The data-only install a user gets: a wheel built from the repo, installed in a fresh
# venv, pulls no torch, and the data stages run from a folder outside the repo.
# Usage: bash scripts/check_wheel.sh
set -euo pipefail
repo=$(cd "$(dirname "$0")/.." && pwd)
work=$(mktemp -d "${TMPDIR:-/tmp}/geoprep-wheel.XXXXXX")
trap 'rm -rf "$work"' EXIT
python3 -m venv "$work/venv"
"$work/venv/bin/pip" wheel --quiet --no-deps --wheel-dir "$work/dist" "$repo"
"$work/venv/bin/pip" install --quiet "$work"/dist/geoprep-*.whl
bash "$repo/scripts/data_stages.sh" "$work/venv" "$work/run"
