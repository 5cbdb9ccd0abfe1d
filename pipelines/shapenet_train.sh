#!/usr/bin/env bash
# The full-scale MeshGPT recipe on GPUs (paper Sec. 3-4), resumable stage by stage:
#   autoencoder (paper preset) on every category -> GPT (paper preset) pretrained on every category
#   -> fine-tuned on chair, table, bench, lamp (one run each, from the pretrained weights)
#   -> 1,000 samples per category -> evaluate generation (test split) + novelty (train) -> tables
#
#   bash pipelines/shapenet_train.sh TOKENIZED OUT [GPUS]
#
# TOKENIZED: `pipelines/shapenet.sh`'s tokenized ShapeNetCore v2 (train/test split of the four
# categories, every other category "pretrain"); GPUS: processes per node for torchrun (default 1).
# Steps are knobs (environment): AE_STEPS (default 60000), GPT_STEPS (200000), TUNE_STEPS (20000),
# NUM_SAMPLES (1000), SAMPLE_ARGS (extra `sample` options; empty: the CLI's default sampling;
# the authors' prompted beam search: "--beam 6 --temperature 0 --prompt-from $TOKENIZED"). Every training stage checkpoints
# every 1,000 steps and on SIGTERM (a cluster's pre-emption); rerunning the command resumes it
# (--resume) and skips finished stages (OUT/.done/<stage>).
#
# Effective batch = 8 meshes x grad-accum 8 x GPUS (the paper: 64): with GPUS > 1 lower the
# accumulation to keep 64 (GRAD_ACCUM, default 8 / GPUS, at least 1).
#
# Expected cost (a PROJECTION, not a measurement: no GPU run of this recipe has been made here):
# the paper reports the autoencoder at ~2 days on 2 A100 (~96 A100-hours) and the GPT at ~5 days
# on 4 A100 (~480 A100-hours). From throughputs measured in this repository on a 2-core CPU
# (docs/benchmarks.md: paper autoencoder 466 faces/s, paper GPT 102 tokens/s) the same work takes
# ~1,000x longer on that CPU; measure the GPU you have with
#   python bench/bench_autoencoder.py throughput --presets paper --device cuda
#   python bench/bench_gpt.py --device cuda
# and project: autoencoder hours = AE_STEPS x 64 meshes x ~250 faces / (faces/s) / 3600;
# GPT hours = (GPT_STEPS + 4 x TUNE_STEPS) x 64 x ~1,500 tokens / (tokens/s) / 3600.
# With AE_FACES_PER_S and GPT_TOKENS_PER_S set (per GPU, from those benches) this script prints
# that projection first.
set -euo pipefail
data="${1:?usage: shapenet_train.sh TOKENIZED OUT [GPUS]}"
out="${2:?usage: shapenet_train.sh TOKENIZED OUT [GPUS]}"
gpus="${3:-1}"
ae_steps="${AE_STEPS:-60000}"
gpt_steps="${GPT_STEPS:-200000}"
tune_steps="${TUNE_STEPS:-20000}"
num="${NUM_SAMPLES:-1000}"
read -r -a sample_args <<< "${SAMPLE_ARGS:-}"
accum="${GRAD_ACCUM:-$(( 8 / gpus > 0 ? 8 / gpus : 1 ))}"
categories=(chair table bench lamp)
mkdir -p "$out/.done"

if [ -n "${AE_FACES_PER_S:-}" ] && [ -n "${GPT_TOKENS_PER_S:-}" ]; then
    awk -v ae="$ae_steps" -v gpt="$gpt_steps" -v tune="$tune_steps" -v f="$AE_FACES_PER_S" \
        -v t="$GPT_TOKENS_PER_S" -v g="$gpus" 'BEGIN {
        a = ae * 64 * 250 / f / 3600; b = (gpt + 4 * tune) * 64 * 1500 / t / 3600
        printf "[shapenet] PROJECTION (not measured): autoencoder %.0f GPU-hours, GPT %.0f GPU-hours, %.1f days on %d GPUs\n", a, b, (a + b) / g / 24, g
    }' >&2
fi

stage_tag=shapenet
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"  # stage, resume_flag
launch() { torchrun --standalone --nproc_per_node "$gpus" -m meshgpt_model.cli "$@"; }

stage autoencoder launch train autoencoder --data "$data" --out "$out/autoencoder" --preset paper \
    --max-steps "$ae_steps" --grad-accum "$accum" --checkpoint-every 1000 --eval-every 5000 \
    $(resume_flag "$out/autoencoder")
stage evaluate_autoencoder bash -c "meshgpt-model evaluate autoencoder '$out/autoencoder' --data '$data' --split test --json > '$out/autoencoder_test.json'"
stage pretrain launch train gpt --data "$data" --autoencoder "$out/autoencoder" --out "$out/gpt_pretrain" \
    --preset paper --max-steps "$gpt_steps" --grad-accum "$accum" --checkpoint-every 1000 --eval-every 5000 \
    $(resume_flag "$out/gpt_pretrain")
for cat in "${categories[@]}"; do
    stage "finetune_$cat" launch train gpt --data "$data" --autoencoder "$out/autoencoder" --out "$out/gpt_$cat" \
        --preset paper --categories "$cat" --init-from "$out/gpt_pretrain" --max-steps "$tune_steps" \
        --grad-accum "$accum" --checkpoint-every 1000 --eval-every 2000 $(resume_flag "$out/gpt_$cat")
    stage "sample_$cat" meshgpt-model sample "$out/gpt_$cat" --out "$out/samples/$cat" --num "$num" --seed 0 --overwrite "${sample_args[@]}"
    stage "evaluate_$cat" bash -c "meshgpt-model evaluate generation --samples '$out/samples/$cat' --reference '$data' --split test --category '$cat' --json --table '$out/table_$cat.md' > '$out/generation_$cat.json'"
    stage "novelty_$cat" meshgpt-model evaluate novelty --samples "$out/samples/$cat" --train "$data" --split train \
        --category "$cat" --out "$out/novelty/$cat"
done
cat "$out"/table_*.md
echo "done: $out/autoencoder_test.json, $out/generation_<category>.json, $out/table_<category>.md, $out/novelty/"
