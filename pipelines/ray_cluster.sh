#!/usr/bin/env bash
# The decimate stage on an existing Ray cluster (run on the head node, or anywhere that reaches
# it); the driver writes the dataset, so WORKDIR must be on the driver's disk.
#
#   bash pipelines/ray_cluster.sh /path/to/ShapeNetCore.v2 [RAY_ADDRESS] [WORKDIR]
#
# RAY_ADDRESS defaults to "auto" (the cluster this machine belongs to). Every node needs this
# package installed and the source tree at the same path. Rerun to resume.
#
# Token authentication (on by default from Ray 2.61): every node and this driver need the same
# token. Make one once, before starting the head:
#     ray get-auth-token --generate          # writes ~/.ray/auth_token
# then copy ~/.ray/auth_token to each worker node and to the machine running this script (or
# set RAY_AUTH_TOKEN_PATH=/path/to/token on all of them; RAY_AUTH_TOKEN=<token> also works).
# A driver without it stops at once with a one-line error saying so. A cluster started with
# RAY_AUTH_MODE=disabled needs RAY_AUTH_MODE=disabled exported here too.
set -euo pipefail
src="${1:?usage: ray_cluster.sh SHAPENET_ROOT [RAY_ADDRESS] [WORKDIR]}"
address="${2:-auto}"
work="${3:-data/shapenet}"
meshgpt-data decimate "$src" --out "$work/decimated" --ray "$address" --timeout 300
meshgpt-data tokenize "$work/decimated" --out "$work/tokenized"
meshgpt-data verify "$work/tokenized" --quick
