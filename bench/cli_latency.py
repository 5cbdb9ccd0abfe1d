"""How fast the command lines answer a mistake: seconds from start to exit per case.

Each case runs the installed console script in a fresh process (as a user types it), a few times,
and prints the median wall time, the exit code and the first line of the error. Mistakes that
need no model (a bad choice, a bad device, a run of the wrong kind, a run about to be
overwritten) should be answered before torch loads: the goal is under 2 s each.

    python bench/cli_latency.py [--repeats 3] [--json]

A scratch folder gets a fake autoencoder run (checkpoint/config.json of that format; the checks
read JSON only) and a fake tokenized dataset folder, so the script needs no data and no training.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BIN = Path(sys.executable).parent


def cases(scratch: Path) -> list[tuple[str, list[str]]]:
    data = scratch / "tokenized"
    ae = scratch / "runs" / "ae"
    return [
        ("--preset huge", ["meshgpt-model", "train", "autoencoder", "--data", str(data), "--out", str(scratch / "x"), "--preset", "huge"]),
        ("--schedule linear", ["meshgpt-model", "train", "autoencoder", "--data", str(data), "--out", str(scratch / "x"), "--schedule", "linear"]),
        ("--device tpu", ["meshgpt-model", "train", "autoencoder", "--data", str(data), "--out", str(scratch / "x"), "--device", "tpu"]),
        ("--precision fp16", ["meshgpt-model", "sample", str(ae), "--out", str(scratch / "s"), "--precision", "fp16"]),
        ("sample runs/ae (wrong kind)", ["meshgpt-model", "sample", str(ae), "--out", str(scratch / "s")]),
        ("train into a run (no --resume)", ["meshgpt-model", "train", "autoencoder", "--data", str(data), "--out", str(ae)]),
        ("train gpt --resume on an autoencoder run", ["meshgpt-model", "train", "gpt", "--data", str(data), "--autoencoder", str(ae), "--out", str(ae), "--resume"]),
        ("evaluate generation --normalization foo", ["meshgpt-model", "evaluate", "generation", "--samples", str(scratch), "--reference", str(data), "--normalization", "foo"]),
        ("decimate --angles 70-1", ["meshgpt-data", "decimate", str(scratch), "--out", str(scratch / "d"), "--angles", "70-1"]),
        ("decimate --delimit foo", ["meshgpt-data", "decimate", str(scratch), "--out", str(scratch / "d"), "--delimit", "foo"]),
        ("meshgpt-model --help", ["meshgpt-model", "--help"]),
    ]


def setup(scratch: Path) -> None:
    ckpt = scratch / "runs" / "ae" / "checkpoint"
    ckpt.mkdir(parents=True)
    (ckpt / "config.json").write_text(json.dumps({"format": "meshgpt-autoencoder", "version": 1, "config": {}}))
    (ckpt / "trainer.json").write_text(json.dumps({"step": 12}))
    (scratch / "tokenized").mkdir()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="cli_latency_") as tmp:
        scratch = Path(tmp)
        setup(scratch)
        rows = []
        for name, argv in cases(scratch):
            times, result = [], None
            for _ in range(args.repeats):
                t = time.perf_counter()
                result = subprocess.run([str(BIN / argv[0]), *argv[1:]], capture_output=True, text=True, timeout=120)
                times.append(time.perf_counter() - t)
            lines = [x for x in (result.stderr or result.stdout).splitlines() if x.strip()]
            message = next((x for x in lines if x.lower().startswith(("error", "usage"))), lines[0] if lines else "")
            errors = [x for x in lines if x.lower().startswith("error")]
            rows.append({"case": name, "seconds": round(statistics.median(times), 3), "max_seconds": round(max(times), 3),
                         "exit": result.returncode, "message": (errors[-1] if errors else message)[:160]})
    if args.json:
        print(json.dumps(rows))
        return
    for r in rows:
        print(f"{r['seconds']:6.2f} s (max {r['max_seconds']:.2f})  exit {r['exit']}  {r['case']}: {r['message']}")
    worst = max(r["seconds"] for r in rows)
    print(f"slowest median: {worst:.2f} s (goal: under 2 s)")


if __name__ == "__main__":
    main()
