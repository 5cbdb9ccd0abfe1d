"""The lever table of the micro benchmark's learned-token lane: one row per lever run
(``bench/micro_lever.sh``) and decoding rule, beside the benchmark run whose data they share.

    python bench/micro_levers.py BASE OUT [OUT ...] [--json]

Columns: the lever (OUT/patch.json, or the run's name), the decoding rule, autoencoder and GPT
steps, the autoencoder's held-out triangle accuracy, the GPT's held-out token accuracy (its last
evaluation), valid samples strict and after the authors' cleanup, COV and 1-NNA over valid
samples, near-copies (the benchmark's threshold: BASE's training set's median nearest-neighbour
distance).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import benchmark_summary as bs  # noqa: E402


def _steps(run: Path) -> int | None:
    state = bs.read_json(run / "checkpoint" / "trainer.json")
    return state["step"] if state else None


def _last(run: Path, column: str) -> float | None:
    path = run / "metrics.csv"
    if not path.is_file():
        return None
    values = [row[column] for row in csv.DictReader(path.open()) if row.get(column)]
    return float(values[-1]) if values else None


def _runs(out: Path) -> tuple[Path, Path]:
    """The autoencoder and GPT runs a lever folder used (its own, or those it was given)."""
    ae = out / "ae" if (out / "ae").is_dir() else None
    gpt = out / "gpt_codes" if (out / "gpt_codes").is_dir() else None
    given = bs.read_json(out / "runs.json") or {}
    return Path(given.get("ae", ae or "")), Path(given.get("gpt", gpt or ""))


def rows(base: Path, outs: list[Path]) -> list[dict]:
    summary = bs.read_json(base / "summary.json") or {}
    threshold = (summary.get("split") or {}).get("train_median_nearest_chamfer")
    table = [{"lever": "benchmark run (as sampled then)", "run": str(base), "decode": _decode_of(base / "samples_codes"),
              "ae_steps": _steps(base / "ae"), "gpt_steps": _steps(base / "gpt_codes"),
              "ae_test_triangle_accuracy": (bs.read_json(base / "ae_test.json") or {}).get("triangle_accuracy"),
              "gpt_test_token_accuracy": _last(base / "gpt_codes", "test_token_accuracy"),
              **_figures(bs.method(base, "codes", threshold))}]
    for out in outs:
        patch = (out / "patch.json").read_text().strip() if (out / "patch.json").is_file() else "{}"
        ae, gpt = _runs(out)
        for gen in sorted(out.glob("generation_codes_*.json")):
            rule = gen.stem.removeprefix("generation_codes_")
            table.append({"lever": patch, "run": str(out), "decode": rule, "ae_steps": _steps(ae), "gpt_steps": _steps(gpt),
                          "ae_test_triangle_accuracy": (bs.read_json(out / "ae_test.json") or {}).get("triangle_accuracy"),
                          "gpt_test_token_accuracy": _last(gpt, "test_token_accuracy"),
                          **_figures(bs.method(out, f"codes_{rule}", threshold))})
    return table


def _decode_of(samples: Path) -> str:
    """The decoding rule a samples folder was written with (its manifest; ``corner`` before the
    manifest recorded it)."""
    manifest = samples / "manifest.jsonl"
    first = manifest.read_text().splitlines()[:1] if manifest.is_file() else []
    return json.loads(first[0]).get("decode", "corner") if first else "corner"


def _figures(m: dict) -> dict:
    return {k: m.get(k) for k in ("samples", "valid_share", "valid_share_cleaned", "cov", "one_nna", "copy_share", "reasons")}


def markdown(table: list[dict]) -> str:
    lines = ["| lever | decode | AE steps | GPT steps | AE test tri. | GPT test tok. | valid | valid after cleanup | "
             "COV | 1-NNA | near-copies |", "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in table:
        lines.append(f"| {r['lever']} ({Path(r['run']).name}) | {r['decode']} | {bs.fmt(r['ae_steps'], '{:,}')} | "
                     f"{bs.fmt(r['gpt_steps'], '{:,}')} | {bs.fmt(r['ae_test_triangle_accuracy'], '{:.1%}')} | "
                     f"{bs.fmt(r['gpt_test_token_accuracy'], '{:.1%}')} | {bs.fmt(r['valid_share'], '{:.0%}')} | "
                     f"{bs.fmt(r['valid_share_cleaned'], '{:.0%}')} | {bs.fmt(r['cov'])} | {bs.fmt(r['one_nna'])} | "
                     f"{bs.fmt(r['copy_share'], '{:.0%}')} |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("base", type=Path)
    p.add_argument("outs", type=Path, nargs="*")
    p.add_argument("--json", action="store_true", help="print the rows as JSON lines instead of a table")
    args = p.parse_args()
    table = rows(args.base, args.outs)
    print("\n".join(json.dumps(r) for r in table) if args.json else markdown(table))


if __name__ == "__main__":
    main()
