#!/usr/bin/env bash
# Gravity for a KITTI raw download, with horizon previews and the LiDAR road check.
#   pipelines/kitti_gravity.sh KITTI_RAW_ROOT [WORKDIR]
# Afterwards `geoprep` commands run with -w WORKDIR need no raw path.
set -euo pipefail
raw="${1:?usage: $0 KITTI_RAW_ROOT [WORKDIR]}"
workdir="${2:-geoprep-work}"
geoprep gravity "$raw" --workdir "$workdir" --preview 3 --on-error skip
echo "horizon previews: $workdir/previews/gravity/"
