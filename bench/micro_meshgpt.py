"""The micro MeshGPT benchmark's summary: reads what pipelines/micro_meshgpt.sh wrote under OUT,
writes OUT/table.md, OUT/grid.png (valid samples beside their nearest training shapes) and
OUT/summary.json (one JSON object), and prints that JSON on stdout.

    python bench/micro_meshgpt.py OUT                        # summarise a finished (or partial) run
    python bench/micro_meshgpt.py OUT --write-soups DIR      # write the negative control's soups
    python bench/micro_meshgpt.py OUT --run                  # run the pipeline, which summarises

Targets (on the held-out split; the paper's metrics): autoencoder test triangle accuracy >= 95 %;
>= 90 % of samples valid; COV >= 40 and 1-NNA <= 80 over valid samples; < 25 % of valid samples
near-copies of a training shape; at most 25 % of test shapes closer to a training shape than the
training set's own median nearest-neighbour distance; the whole pipeline in <= 60 minutes. The
held-out shapes (positive control) must meet the sample targets, the random soups (negative
control) must miss every one. Definitions: bench/benchmark_summary.py.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import benchmark_summary as bs

METHODS = {"codes": "MeshGPT (learned tokens)", "coordinates": "w/o Learned Tokens (coordinates)",
           "held_out": "control: held-out shapes (a fresh draw)", "soup": "control: random triangle soups"}
#: The peer row (PEER=1): meshgpt-pytorch trained on the same shards, after the hour.
PEER_LABEL = "meshgpt-pytorch (lucidrains), same shards and minutes"
SAMPLE_TARGETS = {"valid_share": (">=", 0.90), "cov": (">=", 40.0), "one_nna": ("<=", 80.0), "copy_share": ("<", 0.25)}
SECONDS_TARGET = 3600


def wall_seconds(out: Path) -> int:
    """End-to-end wall clock: the earlier invocations' (OUT/.done/.wall, one line each) plus this
    one's so far (MICRO_STARTED, set by the pipeline). The lanes run side by side, so the sum of
    the stages' seconds would count the overlap twice."""
    wall = out / ".done" / ".wall"
    total = sum(int(x) for x in wall.read_text().split()) if wall.is_file() else 0
    started = os.environ.get("MICRO_STARTED")
    return total + (int(time.time()) - int(started) if started else 0)


def summarise(out: Path, grid_rows: int = 8) -> dict:
    from meshgpt_data.formats.tokenized import TokenizedDataset

    seconds = bs.stages(out)
    summary: dict = {"benchmark": "micro", "out": str(out), "machine": bs.machine(), "stages_seconds": seconds,
                     "seconds": wall_seconds(out)}
    data = out / "tokenized"
    if (data / "index.json").is_file():
        ds = TokenizedDataset(data)
        splits = [m.split for m in ds]
        summary["counts"] = {k: splits.count(k) for k in sorted(set(splits))}
        summary["levels"] = ds.levels
        test_faces = [len(m.faces) for m in ds if m.split == "test"]
        summary["test_faces_median"] = float(bs.np.median(test_faces)) if test_faces else None
        summary["split"] = bs.split_statistics(data)
    split = summary.get("split", {})
    threshold = split.get("train_median_nearest_chamfer")
    summary["test_near_train_share"] = split.get("test_near_train_share")
    ae_test, ae_train = bs.read_json(out / "ae_test.json"), bs.read_json(out / "ae_train.json")
    summary["autoencoder"] = {"test": ae_test, "train": ae_train}
    summary["ae_test_triangle_accuracy"] = ae_test["triangle_accuracy"] if ae_test else None
    for name in ("ae", "gpt_codes", "gpt_coordinates"):
        state = bs.read_json(out / name / "checkpoint" / "trainer.json")
        if state:
            summary.setdefault("training_steps", {})[name] = state["step"]
    methods = {name: bs.method(out, name, threshold) for name in METHODS}
    summary["methods"] = methods
    codes = methods["codes"]
    # The headline figures, flat: the learned-token GPT's, then the baseline's under "coordinates".
    keys = ("valid_share", "valid_share_cleaned", "manifold_edge_share_median", "cov", "mmd", "one_nna", "copy_share", "samples",
            "sample_faces_median")
    summary.update({k: codes.get(k) for k in keys})
    summary["coordinates"] = {k: methods["coordinates"].get(k) for k in keys}
    summary["soup_control"] = {k: methods["soup"].get(k) for k in ("cov", "one_nna", "valid_share", "valid_share_cleaned", "all")}
    summary["held_out_control"] = {k: methods["held_out"].get(k) for k in keys}
    targets = {"ae_test_triangle_accuracy": {"value": summary["ae_test_triangle_accuracy"], "target": ">= 0.95",
                                             "met": bs.check(summary["ae_test_triangle_accuracy"], ">=", 0.95)},
               **bs.sample_targets(codes, SAMPLE_TARGETS),
               "test_near_train_share": {"value": summary["test_near_train_share"], "target": "<= 0.25",
                                         "met": bs.check(summary["test_near_train_share"], "<=", 0.25)},
               "seconds": {"value": summary["seconds"], "target": f"<= {SECONDS_TARGET}",
                           "met": bs.check(summary["seconds"], "<=", SECONDS_TARGET)}}
    peer = peer_summary(out, threshold, keys)
    if peer:
        summary["peer"] = peer
    summary["targets"] = targets
    summary["controls"] = {
        "held_out_meets_every_sample_target": all(t["met"] for t in bs.sample_targets(methods["held_out"], SAMPLE_TARGETS).values()),
        "soup_misses_every_sample_target": not any(t["met"] for t in bs.sample_targets(methods["soup"], SAMPLE_TARGETS).values()),
        "held_out": bs.sample_targets(methods["held_out"], SAMPLE_TARGETS),
        "soup": bs.sample_targets(methods["soup"], SAMPLE_TARGETS),
    }
    return bs.write_outputs(out, summary, table(summary), grid_rows)


def peer_summary(out: Path, threshold: float | None, keys: tuple[str, ...]) -> dict | None:
    """The peer row's figures (PEER=1): its samples scored as ours, its autoencoder's held-out
    triangle accuracy, steps and seconds from OUT/peer/report.json; None when it did not run."""
    report = bs.read_json(out / "peer" / "report.json")
    if report is None and not (out / "generation_peer.json").is_file():
        return None
    figures = bs.method(out, "peer", threshold)
    stages = bs.stages(out)
    peer = {"method": figures, **{k: figures.get(k) for k in keys},
            "seconds": sum(v for k, v in stages.items() if k.startswith(("peer_", "evaluate_peer")))}
    if report:
        ae, tr = report.get("autoencoder", {}), report.get("transformer", {})
        peer.update({"ae_test_triangle_accuracy": ae.get("test_triangle_accuracy"),
                     "ae_train_triangle_accuracy": ae.get("train_triangle_accuracy"),
                     "training_steps": {"autoencoder": ae.get("steps"), "transformer": tr.get("steps")},
                     "parameters": {"autoencoder": ae.get("parameters"), "transformer": tr.get("parameters")},
                     "training_seconds": {"autoencoder": ae.get("seconds"), "transformer": tr.get("seconds")},
                     "sampling": report.get("sampling"), "meshgpt_pytorch": report.get("meshgpt_pytorch")})
    return peer


def table(summary: dict) -> str:
    m = summary["methods"]
    rows = [(label, m[name]) for name, label in METHODS.items()]
    peer = summary.get("peer")
    if peer:
        rows.insert(2, (PEER_LABEL, peer["method"]))
    lines = bs.table_rows(rows, summary["ae_test_triangle_accuracy"],
                          {PEER_LABEL: peer.get("ae_test_triangle_accuracy")} if peer else None)
    p = bs.PAPER
    lines += [f"| *paper, ShapeNet chairs: MeshGPT* | *{p['codes']['cov']}* | *{p['codes']['mmd']}* | "
              f"*{p['codes']['one_nna']}* | | | | | | *98.49 %* | |",
              f"| *paper, ShapeNet chairs: w/o Learned Tokens* | *{p['coordinates']['cov']}* | "
              f"*{p['coordinates']['mmd']}* | *{p['coordinates']['one_nna']}* | | | | | | | |"]
    counts, split = summary.get("counts", {}), summary.get("split", {})
    lines += ["", f"Micro benchmark (pipelines/micro_meshgpt.sh): {counts.get('test', '?')} test / "
              f"{counts.get('train', '?')} train low-poly shapes of 4 procedural categories, {summary.get('levels', '?')} "
              f"levels per axis; {m['codes'].get('samples', '?')} unconditional samples per method vs the whole test "
              "split. COV, MMD (x 10^3), 1-NNA (%) over valid samples, Chamfer on 2048 points (longest side 1). Valid: "
              "ended with END, >= 4 faces, no face repeating a vertex, no duplicate face, >= 80 % of edge uses on "
              "two-face edges after the close-vertex merge (1 % of the diagonal at 128 levels, as many bins here); valid "
              "after cleanup: the same after the authors' merge and removal of faces that repeat a vertex and duplicate "
              "faces. Near-copies: valid samples closer to a training shape "
              f"than the training set's median nearest-neighbour distance ({bs.fmt(split.get('train_median_nearest_chamfer'), '{:.5f}')}; "
              f"{bs.fmt(split.get('test_near_train_share'), '{:.0%}')} of the test shapes are that close)."]
    by_faces = [f"{label}: " + ", ".join(f"{k} faces {v[0]}/{v[1]}" for k, v in m[name]["valid_by_faces"].items())
                for name, label in (("codes", "learned tokens"), ("coordinates", "coordinates"))
                if m[name].get("valid_by_faces")]
    if by_faces:
        lines += ["", "Valid samples by decoded face count (valid/samples): " + "; ".join(by_faces) + "."]
    steps = summary.get("training_steps", {})
    if steps:
        lines += ["", "Optimizer steps: autoencoder " + bs.fmt(steps.get("ae"), "{:,}") + ", learned-token GPT "
                  + bs.fmt(steps.get("gpt_codes"), "{:,}") + ", coordinates GPT " + bs.fmt(steps.get("gpt_coordinates"), "{:,}") + "."]
    if peer:
        ps = peer.get("training_steps") or {}
        lines += ["", f"{PEER_LABEL} (PEER=1, after the hour, one core, {bs.fmt(peer.get('seconds'), '{:,}')} s): "
                  f"meshgpt-pytorch {peer.get('meshgpt_pytorch') or '?'} at the micro presets' widths, depths and "
                  "codebook size, its own defaults otherwise (2 residual LFQ levels per vertex, its hierarchical "
                  "transformer, its sampling: temperature 1, top-k of the likeliest tenth, per-corner decoding); "
                  f"autoencoder {bs.fmt(ps.get('autoencoder'), '{:,}')} steps, transformer "
                  f"{bs.fmt(ps.get('transformer'), '{:,}')} steps (bench/peer_meshgpt_pytorch.py)."]
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=Path)
    p.add_argument("--run", action="store_true", help="run pipelines/micro_meshgpt.sh OUT (it ends with this summary)")
    p.add_argument("--write-soups", type=Path, default=None, metavar="DIR",
                   help="write the negative control: a random soup per learned-token sample, same face count")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--grid-rows", type=int, default=8, help="samples in grid.png (0: no grid)")
    p.add_argument("--quiet", action="store_true", help="write summary.json without printing it")
    args = p.parse_args()
    if args.run:
        bs.run_pipeline("micro_meshgpt.sh", args.out)
        return
    if args.write_soups is not None:
        sys.path.insert(0, str(bs.ROOT))
        n = bs.write_soups(args.out, args.write_soups, args.seed)
        print(f"wrote {n} soups to {args.write_soups}", file=sys.stderr)
        return
    bs.summarise_and_print(summarise, args.out, args.grid_rows, args.quiet)


if __name__ == "__main__":
    main()
