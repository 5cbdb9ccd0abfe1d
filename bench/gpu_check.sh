#!/usr/bin/env bash
# The prepared device check: one command, no network, one JSON on stdout, also written
# to $OUT/gpu_check.json when $OUT is set. Sized for under 8 minutes on one H100.
#
#   bash bench/gpu_check.sh            # on the GPU machine
#   bash bench/gpu_check.sh --quick    # tiny presets, a few steps: runs on a CPU (tests/model/test_gpu_check.py)
#
# Extra arguments go to bench/gpu_check.py (--device, --out, --only). PYTHON picks the
# interpreter (default: python3 on PATH).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
export PYTHONPATH="$(dirname "$here")${PYTHONPATH:+:$PYTHONPATH}"
exec timeout 480 "${PYTHON:-python3}" "$here/gpu_check.py" "$@"
