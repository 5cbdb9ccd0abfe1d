#!/usr/bin/env bash
# The paper's evaluation (Table 1 + shape novelty) for a trained GPT run:
#   sample -> evaluate generation (MMD/COV/1-NNA, |V|, |F|) -> evaluate novelty
#   -> render 8 metallic views of samples and reference -> evaluate fid (FID/KID)
#
#   bash pipelines/evaluate.sh GPT_RUN TOKENIZED OUT [INCEPTION_WEIGHTS] [NUM_SAMPLES] [CATEGORY]
#
# GPT_RUN: a `meshgpt-model train gpt` run; TOKENIZED: the dataset it was trained on (its test
# split is the reference, its train split the novelty search space); INCEPTION_WEIGHTS: the FID
# Inception-v3 weights you supply (pytorch-fid's pt_inception-2015-12-05-6726825d.pth); without
# it the FID/KID step is skipped. Writes under OUT: samples/, generation.json, table.md, novelty/,
# renders/{generated,reference}/ and fid.json. Rerunning re-samples but resumes the renders.
#
# The paper's scale (1000+ samples per category) wants a GPU for sampling and the Chamfer pass
# (docs/benchmarks.md); rendering is CPU Cycles (about 0.8 s per view at 256 px on 2 cores).
set -euo pipefail
run="$1"; data="$2"; out="$3"; weights="${4:-}"; num="${5:-100}"; category="${6:-}"
cat_args=()
[ -n "$category" ] && cat_args=(--category "$category")

meshgpt-model sample "$run" --num "$num" --out "$out/samples" --seed 0 --overwrite
meshgpt-model evaluate generation --samples "$out/samples" --reference "$data" --split test \
    "${cat_args[@]}" --json --table "$out/table.md" > "$out/generation.json"
meshgpt-model evaluate novelty --samples "$out/samples" --train "$data" --split train \
    "${cat_args[@]}" --out "$out/novelty"
meshgpt-model render "$out/samples" --out "$out/renders/generated"
meshgpt-model render "$data" --split test "${cat_args[@]}" --out "$out/renders/reference"
if [ -n "$weights" ]; then
    meshgpt-model evaluate fid --generated "$out/renders/generated" --reference "$out/renders/reference" \
        --features "$weights" --json > "$out/fid.json"
fi
cat "$out/table.md"
echo "done: $out/generation.json, $out/table.md, $out/novelty/, $out/renders/${weights:+, $out/fid.json}"
