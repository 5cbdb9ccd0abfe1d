#!/usr/bin/env bash
# The decimate stage on an existing Ray cluster (run on the head node, or anywhere that reaches
# it); the driver writes the dataset, so WORKDIR must be on the driver's disk.
#
#   bash pipelines/ray_cluster.sh /path/to/ShapeNetCore.v2 [RAY_ADDRESS] [WORKDIR]
#
# RAY_ADDRESS defaults to "auto" (the cluster this machine belongs to). Every node needs this
# package installed and the source tree at the same path. Rerun to resume.
set -euo pipefail
src="${1:?usage: ray_cluster.sh SHAPENET_ROOT [RAY_ADDRESS] [WORKDIR]}"
address="${2:-auto}"
work="${3:-data/shapenet}"
meshgpt-data decimate "$src" --out "$work/decimated" --ray "$address" --timeout 300
meshgpt-data tokenize "$work/decimated" --out "$work/tokenized"
meshgpt-data verify "$work/tokenized" --quick
