"""The mini MeshGPT benchmark's summary: reads what pipelines/mini_meshgpt.sh wrote under OUT,
writes OUT/table.md (the paper's Table 3 layout), OUT/grid.png (valid samples beside their
nearest training shapes) and OUT/summary.json, and prints that JSON on stdout (one object).

    python bench/mini_meshgpt.py OUT            # summarise a finished (or partial) run
    python bench/mini_meshgpt.py OUT --run      # run the pipeline (bash pipelines/mini_meshgpt.sh OUT), which summarises

The same definitions as the micro benchmark (bench/benchmark_summary.py): validity and the
metrics over valid samples from `evaluate generation`, near-copies against the training set's own
median nearest-neighbour distance. Targets: autoencoder test triangle accuracy >= 95 %, >= 90 % of
samples valid, COV >= 40, 1-NNA <= 80, < 25 % near-copies.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import benchmark_summary as bs

METHODS = {"codes": "MeshGPT (learned tokens)", "coordinates": "w/o Learned Tokens (coordinates)"}
SAMPLE_TARGETS = {"valid_share": (">=", 0.90), "cov": (">=", 40.0), "one_nna": ("<=", 80.0), "copy_share": ("<", 0.25)}


def summarise(out: Path, grid_rows: int = 8) -> dict:
    from meshgpt_data.formats.tokenized import TokenizedDataset

    seconds = bs.stages(out)
    summary: dict = {"benchmark": "mini", "out": str(out), "machine": bs.machine(), "stages_seconds": seconds,
                     "total_seconds": sum(seconds.values())}
    data = out / "tokenized"
    if (data / "index.json").is_file():
        ds = TokenizedDataset(data)
        splits = [m.split for m in ds]
        summary["counts"] = {k: splits.count(k) for k in sorted(set(splits))}
        summary["split"] = bs.split_statistics(data)
    threshold = summary.get("split", {}).get("train_median_nearest_chamfer")
    summary["autoencoder"] = {"test": bs.read_json(out / "ae_test.json"), "train": bs.read_json(out / "ae_train.json")}
    for name in ("ae", "gpt_codes", "gpt_coordinates"):
        state = bs.read_json(out / name / "checkpoint" / "trainer.json")
        if state:
            summary.setdefault("training_steps", {})[name] = state["step"]
    summary["methods"] = {name: bs.method(out, name, threshold) for name in METHODS}
    ae = summary["autoencoder"]["test"]
    targets = {}
    if ae:
        targets["ae_test_triangle_accuracy"] = {"value": ae["triangle_accuracy"], "target": ">= 0.95",
                                                "met": ae["triangle_accuracy"] >= 0.95}
    targets.update(bs.sample_targets(summary["methods"]["codes"], SAMPLE_TARGETS))
    summary["targets"] = targets
    lines = bs.table_rows([(label, summary["methods"][n]) for n, label in METHODS.items()],
                          ae["triangle_accuracy"] if ae else None)
    counts, split = summary.get("counts", {}), summary.get("split", {})
    lines += ["| *paper, ShapeNet chairs: MeshGPT* | *43.28* | *3.29* | *75.51* | | | | | | *98.49 %* | |",
              "| *paper, ShapeNet chairs: w/o Learned Tokens* | *27.50* | *4.51* | *93.15* | | | | | | | |", "",
              f"Mini benchmark (pipelines/mini_meshgpt.sh): {counts.get('test', '?')} test / {counts.get('train', '?')} "
              "train shapes of 4 procedural categories, 7-bit; unconditional samples vs the whole test split; COV, MMD "
              "(x 10^3), 1-NNA (%) over valid samples, Chamfer on 2048 points (longest side 1); near-copies against the "
              f"training set's median nearest-neighbour distance ({bs.fmt(split.get('train_median_nearest_chamfer'), '{:.5f}')})."]
    return bs.write_outputs(out, summary, "\n".join(lines) + "\n", grid_rows)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=Path)
    p.add_argument("--run", action="store_true", help="run pipelines/mini_meshgpt.sh OUT (it ends with this summary)")
    p.add_argument("--grid-rows", type=int, default=8, help="samples in grid.png (0: no grid)")
    p.add_argument("--quiet", action="store_true", help="write summary.json without printing it")
    args = p.parse_args()
    if args.run:
        bs.run_pipeline("mini_meshgpt.sh", args.out)
        return
    bs.summarise_and_print(summarise, args.out, args.grid_rows, args.quiet)


if __name__ == "__main__":
    main()
