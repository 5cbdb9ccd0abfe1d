#!/usr/bin/env bash
# The mini MeshGPT benchmark on CPU (the paper's Table 3 ablation in miniature), resumable:
#   sample -> decimate -> tokenize -> train autoencoder (tiny, augmented) -> evaluate it on the
#   test split -> train GPT (tiny) -> sample -> evaluate generation (test) + novelty (train)
#   -> the same GPT budget with --tokens coordinates ("w/o learned tokens") -> sample -> evaluate
#   -> OUT/table.md (Table 3 layout), OUT/grid.png (samples beside their nearest training
#   shapes), OUT/summary.json (one JSON line, printed on stdout at the end).
#
#   bash pipelines/mini_meshgpt.sh OUT
#
# Budget knobs (environment): COUNT models per category (100), ANGLES dissolve sweep in degrees
# (a coarse 12-angle sweep; the full default is 1-60), AE_MINUTES (20) and GPT_MINUTES (8, for
# each GPT) of training wall clock, AUGMENT_DRAWS (0: a fresh augmentation every epoch; N > 0
# cycles N per mesh and caches the codes GPT's codes, which saves the frozen encoder's ~5 % of
# a step), NUM_SAMPLES (64),
# SAMPLE_ARGS (extra `sample` options; empty: the CLI's default sampling), TEST_FRACTION (0.2),
# DEVICE (cpu), BATCH_SIZE (empty: the tiny preset's), GRID_ROWS (8 samples in grid.png),
# FINE_LAYERS (0: the paper's flat GPT; N > 0: both GPTs hierarchical, `train gpt --fine-layers N`).
# Each finished stage leaves OUT/.done/<stage> holding its seconds; a rerun skips finished
# stages, and an interrupted training stage continues from its checkpoint (--resume) with a
# fresh time budget.
set -euo pipefail
out="${1:?usage: bash pipelines/mini_meshgpt.sh OUT}"
count="${COUNT:-100}"
angles="${ANGLES:-1,2,3,4,6,8,11,15,20,30,45,60}"
ae_minutes="${AE_MINUTES:-20}"
gpt_minutes="${GPT_MINUTES:-8}"
augment_draws="${AUGMENT_DRAWS:-0}"
fine_layers="${FINE_LAYERS:-0}"
num="${NUM_SAMPLES:-64}"
test_fraction="${TEST_FRACTION:-0.2}"
device="${DEVICE:-cpu}"
read -r -a sample_args <<< "${SAMPLE_ARGS:-}"
batch_args=()
[ -n "${BATCH_SIZE:-}" ] && batch_args=(--batch-size "$BATCH_SIZE")
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
mkdir -p "$out/.done"

stage_tag=mini
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"  # stage, resume_flag

train_gpt() {  # train_gpt NAME TOKENS
    meshgpt-model train gpt --data "$out/tokenized" --autoencoder "$out/ae" --out "$out/$1" \
        --preset tiny --tokens "$2" --time-limit "$gpt_minutes" --max-steps 1000000 --augment-draws "$augment_draws" \
        --fine-layers "$fine_layers" --eval-every 500 --checkpoint-every 500 --device "$device" "${batch_args[@]}" $(resume_flag "$out/$1")
}

evaluate_samples() {  # evaluate_samples NAME: generation vs test, novelty vs train
    # No sample that can be measured is a result, not a crash: record the error and go on.
    meshgpt-model evaluate generation --samples "$out/samples_$1" --reference "$out/tokenized" \
        --split test --device "$device" --json > "$out/generation_$1.json" 2> "$out/generation_$1.err" \
        || echo "{\"error\": \"$(tail -1 "$out/generation_$1.err" | tr -d '"\\')\"}" > "$out/generation_$1.json"
    meshgpt-model evaluate novelty --samples "$out/samples_$1" --train "$out/tokenized" --split train \
        --out "$out/novelty_$1" --no-strips --candidates 16 --device "$device" --json > /dev/null 2> "$out/novelty_$1.err" \
        || echo "[mini] novelty of $1 failed: $(tail -1 "$out/novelty_$1.err")" >&2
}

stage sample meshgpt-data sample "$out/shapenet" --count "$count" --seed 0
stage decimate meshgpt-data decimate "$out/shapenet" --out "$out/decimated" --angles "$angles" --no-progress
stage tokenize meshgpt-data tokenize "$out/decimated" --out "$out/tokenized" --test-fraction "$test_fraction"
stage train_autoencoder meshgpt-model train autoencoder --data "$out/tokenized" --out "$out/ae" --preset tiny \
    --time-limit "$ae_minutes" --max-steps 1000000 --eval-every 500 --checkpoint-every 500 --device "$device" \
    "${batch_args[@]}" $(resume_flag "$out/ae")
stage evaluate_autoencoder bash -c "meshgpt-model evaluate autoencoder '$out/ae' --data '$out/tokenized' --split test --device '$device' --json > '$out/ae_test.json' && meshgpt-model evaluate autoencoder '$out/ae' --data '$out/tokenized' --split train --device '$device' --json > '$out/ae_train.json'"
stage train_gpt_codes train_gpt gpt_codes codes
stage sample_codes meshgpt-model sample "$out/gpt_codes" --out "$out/samples_codes" --num "$num" --seed 0 --overwrite \
    --device "$device" "${sample_args[@]}"
stage evaluate_codes evaluate_samples codes
stage train_gpt_coordinates train_gpt gpt_coordinates coordinates
stage sample_coordinates meshgpt-model sample "$out/gpt_coordinates" --out "$out/samples_coordinates" --num "$num" --overwrite \
    --seed 0 --device "$device" "${sample_args[@]}"
stage evaluate_coordinates evaluate_samples coordinates
stage summary "${PYTHON:-python}" "$here/../bench/mini_meshgpt.py" "$out" --grid-rows "${GRID_ROWS:-8}" --quiet
cat "$out/summary.json"
