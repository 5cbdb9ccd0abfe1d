#!/usr/bin/env bash
# One lever of the micro benchmark's learned-token lane, on the data of a finished benchmark run
# (BASE, from pipelines/micro_meshgpt.sh), through the CLI: train the autoencoder and the GPT on
# its codes with a preset's fields replaced (bench/with_preset.py), sample as many meshes as the
# test split (the benchmark's seed and sampler) once per decoding rule, and score each with the
# benchmark's commands. One core (OMP_NUM_THREADS=1), as one lane of the benchmark.
#
#   PATCH='{"autoencoder": {"sample_temperature": 0.1}}' bash bench/micro_lever.sh BASE OUT
#   python bench/micro_levers.py BASE OUT [OUT ...]     # the lever table
#
# Knobs (environment): PATCH ({}: the presets as they are), AE (a trained autoencoder run to
# reuse instead of training one), GPT (a trained GPT run on AE's codes to reuse: the decoding
# rules alone), AE_MINUTES (10), GPT_MINUTES (38), AE_STEPS, GPT_STEPS (steps
# instead of minutes), DECODES ("corner vertex": sample's --decode rules), SEED (0), NUM (empty:
# the test split's size), PYTHON (python). Resumable like the benchmark (OUT/.done/).
set -euo pipefail
base="${1:?usage: bash bench/micro_lever.sh BASE OUT}"
out="${2:?usage: bash bench/micro_lever.sh BASE OUT}"
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
python="${PYTHON:-python}"
patch="${PATCH:-{\}}"
seed="${SEED:-0}"
read -r -a decodes <<< "${DECODES:-corner vertex}"
mkdir -p "$out/.done"
stage_tag=lever
source "$here/../pipelines/lib.sh"  # stage, resume_flag
[ -e "$out/tokenized" ] || ln -s "$(cd "$base" && pwd)/tokenized" "$out/tokenized"
echo "$patch" > "$out/patch.json"
printf '{"ae": "%s", "gpt": "%s"}\n' "$(cd "$(dirname "${AE:-$out/ae}")" && pwd)/$(basename "${AE:-$out/ae}")" \
    "$(cd "$(dirname "${GPT:-$out/gpt_codes}")" && pwd)/$(basename "${GPT:-$out/gpt_codes}")" > "$out/runs.json"
export OMP_NUM_THREADS=1
num="${NUM:-$(meshgpt-data info "$out/tokenized" --json | "$python" -c 'import json, sys; print(json.load(sys.stdin)["splits"]["test"])')}"

cli() { "$python" "$here/with_preset.py" "$patch" micro -- "$@"; }
run_length() { if [ -n "$1" ]; then echo "--max-steps $1"; else echo "--time-limit $2"; fi; }

ae="${AE:-$out/ae}"
if [ -z "${AE:-}" ]; then
    stage train_autoencoder cli train autoencoder --data "$out/tokenized" --out "$out/ae" --preset micro \
        $(run_length "${AE_STEPS:-}" "${AE_MINUTES:-10}") --eval-every 1000 --device cpu $(resume_flag "$out/ae")
fi
stage evaluate_autoencoder bash -c "meshgpt-model evaluate autoencoder '$ae' --data '$out/tokenized' --split test --device cpu --json > '$out/ae_test.json'"
gpt="${GPT:-$out/gpt_codes}"
if [ -z "${GPT:-}" ]; then
    stage train_gpt_codes cli train gpt --data "$out/tokenized" --autoencoder "$ae" --out "$out/gpt_codes" --preset micro \
        --tokens codes $(run_length "${GPT_STEPS:-}" "${GPT_MINUTES:-38}") --eval-every 1000 --device cpu $(resume_flag "$out/gpt_codes")
fi
for rule in "${decodes[@]}"; do
    name="codes_$rule"
    stage "sample_$name" meshgpt-model sample "$gpt" --out "$out/samples_$name" --num "$num" --seed "$seed" --overwrite \
        --device cpu --decode "$rule" --no-progress
    stage "evaluate_$name" bash -c "meshgpt-model evaluate generation --samples '$out/samples_$name' --reference '$out/tokenized' --split test --device cpu --json > '$out/generation_$name.json' && meshgpt-model evaluate novelty --samples '$out/samples_$name' --train '$out/tokenized' --split train --out '$out/novelty_$name' --no-strips --candidates 16 --device cpu --json > /dev/null"
done
