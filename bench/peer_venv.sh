#!/usr/bin/env bash
# meshgpt-pytorch in a virtual environment of its own, every package pinned (constraints/peer.txt,
# the CPU build of torch), for bench/peer_meshgpt_pytorch.py and bench/compare_lucidrains.py:
#   bash bench/peer_venv.sh DIR          # then DIR/bin/python bench/peer_meshgpt_pytorch.py step ...
# Does nothing when DIR already holds the pinned meshgpt-pytorch.
set -euo pipefail
venv="${1:?usage: bash bench/peer_venv.sh DIR}"
lock="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)/constraints/peer.txt"
want="$(grep -i '^meshgpt-pytorch==' "$lock" | cut -d= -f3)"
if [ -x "$venv/bin/python" ] && [ "$("$venv/bin/python" -m pip show meshgpt-pytorch 2>/dev/null | sed -n 's/^Version: //p')" = "$want" ]; then
    exit 0
fi
python3 -m venv "$venv"
"$venv/bin/python" -m pip install -q --no-deps -r "$lock"
echo "meshgpt-pytorch $want in $venv" >&2
