#!/usr/bin/env bash
# The full ShapeNetCore v2 data preparation on one machine (all cores), resumable:
#
#   bash pipelines/shapenet.sh /path/to/ShapeNetCore.v2 [WORKDIR]   (default WORKDIR: data/shapenet)
#
# Rerun the same command after an interruption, after raising --timeout, or after the tree
# changed: decimate reuses every model whose source is unchanged (docs/shapenet_runs.md).
# Without a terminal (SLURM, nohup) progress is one log line every 60 s.
set -euo pipefail
src="${1:?usage: shapenet.sh SHAPENET_ROOT [WORKDIR]}"
work="${2:-data/shapenet}"
meshgpt-data decimate "$src" --out "$work/decimated" --timeout 300 --log-every 60
# tokenize resumes only over the same decimated shards; after an incremental decimate it is
# redone (minutes, against the decimate stage's hours)
meshgpt-data tokenize "$work/decimated" --out "$work/tokenized" --overwrite --log-every 60
meshgpt-data verify "$work/tokenized" --quick
meshgpt-data info "$work/tokenized"
meshgpt-data stats "$work/tokenized" --plot "$work/stats.png"
