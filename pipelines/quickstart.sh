#!/usr/bin/env bash
# Quickstart on the bundled sample data: sample -> decimate -> export, in one command.
#
#   bash pipelines/quickstart.sh [WORKDIR]      (default WORKDIR: data/quickstart)
#
# Writes WORKDIR/shapenet (a ShapeNetCore v2-style sample tree), WORKDIR/decimated (the sharded
# zarr dataset) and WORKDIR/export (OBJ files + manifest.jsonl to open in MeshLab or Blender).
# Rerunning resumes / reuses what is already there.
set -euo pipefail
work="${1:-data/quickstart}"
meshgpt-data sample "$work/shapenet" --count 3 --seed 0
meshgpt-data decimate "$work/shapenet" --out "$work/decimated"
meshgpt-data export "$work/decimated" --out "$work/export" --variants all
echo "done: dataset in $work/decimated, meshes in $work/export (see manifest.jsonl)"
