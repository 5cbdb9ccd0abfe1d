#!/usr/bin/env bash
# Quickstart on the bundled sample data, in one command:
#   sample -> decimate -> tokenize -> verify -> export -> stats -> preview
#
#   bash pipelines/quickstart.sh [WORKDIR]      (default WORKDIR: data/quickstart)
#
# Writes under WORKDIR: shapenet/ (a ShapeNetCore v2-style sample tree), decimated/ and
# tokenized/ (sharded zarr datasets), export/ (OBJ files + manifest.jsonl to open in MeshLab or
# Blender), stats.png and preview.png. Rerunning resumes / reuses what is already there.
set -euo pipefail
work="${1:-data/quickstart}"
meshgpt-data sample "$work/shapenet" --count 3 --seed 0
meshgpt-data decimate "$work/shapenet" --out "$work/decimated"
meshgpt-data tokenize "$work/decimated" --out "$work/tokenized"
meshgpt-data verify "$work/tokenized"
meshgpt-data export "$work/decimated" --out "$work/export" --variants all --overwrite
meshgpt-data stats "$work/tokenized" --plot "$work/stats.png"
meshgpt-data preview "$work/tokenized" --out "$work/preview.png" --count 6
echo "done: datasets in $work/decimated and $work/tokenized, meshes in $work/export, $work/stats.png, $work/preview.png"
