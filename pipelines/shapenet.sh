#!/usr/bin/env bash
# The full ShapeNetCore v2 data preparation on one machine (all cores), resumable:
#
#   bash pipelines/shapenet.sh /path/to/ShapeNetCore.v2 [WORKDIR]   (default WORKDIR: data/shapenet)
#
# Rerun the same command after an interruption: finished models and shards are kept.
set -euo pipefail
src="${1:?usage: shapenet.sh SHAPENET_ROOT [WORKDIR]}"
work="${2:-data/shapenet}"
meshgpt-data decimate "$src" --out "$work/decimated" --timeout 300
meshgpt-data tokenize "$work/decimated" --out "$work/tokenized"
meshgpt-data verify "$work/tokenized" --quick
meshgpt-data info "$work/tokenized"
meshgpt-data stats "$work/tokenized" --plot "$work/stats.png"
