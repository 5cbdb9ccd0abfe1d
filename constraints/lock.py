"""The tested lock of every dependency: write it from an environment, or check one against it.

    python constraints/lock.py check          # exit 1, naming each difference, if this
                                              # environment is not exactly the lock
    python constraints/lock.py write          # rewrite constraints/lock.txt from this environment

The lock is two files: ``lock.txt`` pins every distribution a CPU install of ``.[all]`` brings,
except torch, so a GPU user can keep their own torch and take the rest from it; ``cpu.txt``
(the README's install constraint) includes ``lock.txt`` and pins the CPU build of torch.
``bash constraints/refresh.sh`` rebuilds ``lock.txt`` from a fresh virtual environment.
Standard library only, so it runs before anything is installed.
"""

from __future__ import annotations

import argparse
import re
import sys
from importlib import metadata
from pathlib import Path

HERE = Path(__file__).resolve().parent
LOCK = HERE / "lock.txt"
CPU = HERE / "cpu.txt"

#: Never pinned: the installer itself and this project (installed editable from the checkout).
UNPINNED = {"pip", "meshgpt"}
#: Pinned in cpu.txt, not lock.txt: GPU users bring their own build.
OWN_BUILD = {"torch"}

HEADER = """\
# The tested environment: every distribution that `pip install -e ".[all]" -c constraints/cpu.txt`
# installed on the CPU machine where the whole test suite passed, except torch (pinned in
# cpu.txt, so GPU users can keep their own build). Do not edit by hand: refresh with
#     bash constraints/refresh.sh
# and run the tests. .ci/run checks that a fresh install matches this file exactly.
"""


def canonical(name: str) -> str:
    """PEP 503 normalised distribution name."""
    return re.sub(r"[-_.]+", "-", name).lower()


def read_pins(path: Path) -> dict[str, str]:
    """``name == version`` lines of a requirements/constraints file, following ``-c``/``-r``."""
    pins: dict[str, str] = {}
    for raw in path.read_text().splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        nested = re.match(r"^-[cr]\s*(\S+)$", line)
        if nested:
            pins.update(read_pins(path.parent / nested.group(1)))
            continue
        pin = re.match(r"^([A-Za-z0-9][A-Za-z0-9._-]*)\s*==\s*(\S+)$", line)
        if not pin:
            raise ValueError(f"{path.name}: not a 'name==version' pin: {raw!r}")
        pins[canonical(pin.group(1))] = pin.group(2)
    return pins


def installed() -> dict[str, str]:
    """Every distribution visible to this interpreter, by canonical name."""
    found: dict[str, str] = {}
    for dist in metadata.distributions():
        name = dist.metadata["Name"]
        if name:
            found.setdefault(canonical(name), dist.version)
    return found


def same_version(pinned: str, have: str) -> bool:
    """``==pinned`` as pip reads it: a pin without a local label accepts ``2.13.0+cpu``."""
    if "+" in pinned:
        return pinned == have
    return have == pinned or have.startswith(pinned + "+")


def differences(pins: dict[str, str], have: dict[str, str]) -> list[str]:
    """Every way the environment ``have`` differs from the lock ``pins``, one line each."""
    problems = []
    for name in sorted(pins):
        if name not in have:
            problems.append(f"{name}: locked at {pins[name]}, not installed")
        elif not same_version(pins[name], have[name]):
            problems.append(f"{name}: locked at {pins[name]}, installed {have[name]}")
    for name in sorted(set(have) - set(pins) - UNPINNED):
        problems.append(f"{name}: installed {have[name]}, not in the lock")
    return problems


def write(path: Path = LOCK) -> int:
    have = installed()
    lines = [f"{name}=={have[name]}" for name in sorted(set(have) - UNPINNED - OWN_BUILD)]
    path.write_text(HEADER + "\n".join(lines) + "\n")
    print(f"wrote {len(lines)} pins to {path}")
    return 0


def check() -> int:
    problems = differences(read_pins(CPU), installed())
    if problems:
        print(
            "error: the installed environment differs from the lock (constraints/cpu.txt + "
            "lock.txt):", file=sys.stderr,
        )
        for line in problems:
            print(f"  {line}", file=sys.stderr)
        print(
            "A dependency changed without the lock: refresh it with `bash constraints/refresh.sh`, "
            "run the tests, and commit constraints/lock.txt.", file=sys.stderr,
        )
        return 1
    print(f"environment matches the lock ({len(read_pins(CPU))} pins)")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("action", choices=["check", "write"])
    args = parser.parse_args(argv)
    return check() if args.action == "check" else write()


if __name__ == "__main__":
    sys.exit(main())
