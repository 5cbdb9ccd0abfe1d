#!/usr/bin/env bash
# Refresh the lock: a fresh virtual environment takes the newest releases that pyproject.toml's
# ranges allow (torch: the CPU build pinned in cpu.txt), and constraints/lock.txt is rewritten
# from it. Then run the tests on a fresh install and commit the new lock if they pass.
#
#   bash constraints/refresh.sh
set -euo pipefail
cd "$(dirname "$0")/.."
torch_pin=$(grep -E '^torch==' constraints/cpu.txt)
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
python3 -m venv "$tmp/venv"
"$tmp/venv/bin/python" -m pip install --quiet -e ".[all]" "$torch_pin"
"$tmp/venv/bin/python" constraints/lock.py write
echo "now: rm -rf .venv, run the README install and test commands, commit constraints/lock.txt"
