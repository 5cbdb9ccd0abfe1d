#!/usr/bin/env bash
# The micro MeshGPT benchmark: a shape distribution small enough for an hour on two CPU cores to
# learn, held out, scored with the paper's metrics and two controls. Resumable, the CLI only:
#   sample (--low-poly: furniture of two to four boxes) -> decimate -> tokenize (--levels LEVELS,
#   --max-faces MAX_FACES: the models of at most 36 faces, the paper's 9:1 split), then two lanes,
#   one core each:
#     A: train autoencoder (micro) -> evaluate it (test split) -> train the GPT on its codes ->
#        sample -> evaluate generation (test split) and novelty (train split)
#     B: train the coordinates GPT ("w/o Learned Tokens", no autoencoder) -> sample -> evaluate;
#        the controls: held-out shapes (a fresh draw of the family, as many as the test split; they
#        must meet the sample targets) and random triangle soups with lane A's face counts (they
#        must miss them), scored by the same commands
#   -> OUT/table.md, OUT/grid.png, OUT/summary.json (one JSON line, printed at the end;
#   bench/micro_meshgpt.py).
#   With PEER=1, after the two lanes (its time apart from the hour): meshgpt-pytorch
#   (lucidrains) trained on the same shards, its autoencoder for AE_MINUTES and then its
#   transformer for GPT_MINUTES on one core, sampled as many times, written and scored by the
#   same commands (bench/peer_meshgpt_pytorch.py; OUT/peer/report.json, summary.json "peer").
#
#   bash pipelines/micro_meshgpt.sh OUT
#
# Knobs (environment): SEED (0: the sample tree's seed; the held-out control uses SEED + 1000000),
# COUNT (450 models drawn per category; about 60 % have at most 36 faces), LEVELS (32 bins per axis),
# MAX_FACES (36: tokenize rejects models with more faces), TEST_FRACTION (0.1), AE_MINUTES (10),
# GPT_MINUTES (38, the learned-token GPT), COORD_MINUTES (40, the coordinates GPT); AE_STEPS,
# GPT_STEPS, COORD_STEPS (empty: the minutes; a number: that many optimizer steps instead, the
# cosine decaying over them, so another machine reproduces the same point of training), NUM_SAMPLES
# (empty: as many as the test split), SAMPLE_ARGS (extra `sample` options; empty: the CLI's
# defaults), TRAIN_ARGS (extra options of every `train` command, e.g. "--warmup-steps 2" for a
# budget of seconds), DEVICE (cpu), BATCH_SIZE (empty: the micro presets'), GRID_ROWS (8),
# PYTHON (python); PEER (1: the peer lane above), PEER_ONLY (1: the data and the peer lane only,
# for a seed whose own lanes ran elsewhere), PEER_PYTHON (.peer/bin/python: the peer's own
# environment, `bash bench/peer_venv.sh .peer`), PEER_AE_MINUTES and PEER_GPT_MINUTES (the
# lanes' AE_MINUTES and GPT_MINUTES).
# Each finished stage leaves OUT/.done/<stage> holding its seconds; a rerun skips finished stages,
# and an interrupted training stage continues from its checkpoint (--resume) with a fresh budget.
# OUT/.done/.wall holds each invocation's wall-clock seconds.
set -euo pipefail
out="${1:?usage: bash pipelines/micro_meshgpt.sh OUT}"
seed="${SEED:-0}"
count="${COUNT:-450}"
levels="${LEVELS:-32}"
max_faces="${MAX_FACES:-36}"
test_fraction="${TEST_FRACTION:-0.1}"
ae_minutes="${AE_MINUTES:-10}"
gpt_minutes="${GPT_MINUTES:-38}"
coord_minutes="${COORD_MINUTES:-40}"
run_length() {  # run_length STEPS MINUTES: a train command's budget, steps when given
    if [ -n "$1" ]; then echo "--max-steps $1"; else echo "--time-limit $2"; fi
}
device="${DEVICE:-cpu}"
read -r -a sample_args <<< "${SAMPLE_ARGS:-}"
read -r -a train_args <<< "${TRAIN_ARGS:-}"
batch_args=()
[ -n "${BATCH_SIZE:-}" ] && batch_args=(--batch-size "$BATCH_SIZE")
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
python="${PYTHON:-python}"
mkdir -p "$out/.done"
export MICRO_STARTED="${MICRO_STARTED:-$(date +%s)}"  # this invocation's start, for the summary's wall clock
stage_tag=micro
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"  # stage, resume_flag

data_stages() {  # data_stages DIR SEED COUNT TEST_FRACTION: a low-poly tree, decimated and tokenized
    local dir="$1" s="$2" n="$3" tf="$4" name="${5:-}"
    stage "sample$name" meshgpt-data sample "$dir/shapenet" --low-poly --count "$n" --seed "$s"
    # Low-poly boxes barely change under the planar dissolve: three angles show it does nothing.
    stage "decimate$name" meshgpt-data decimate "$dir/shapenet" --out "$dir/decimated" --angles 1,10,30 --no-progress
    stage "tokenize$name" meshgpt-data tokenize "$dir/decimated" --out "$dir/tokenized" --levels "$levels" \
        --max-faces "$max_faces" --test-fraction "$tf" --no-progress
}

train_autoencoder() {
    meshgpt-model train autoencoder --data "$out/tokenized" --out "$out/ae" --preset micro \
        $(run_length "${AE_STEPS:-}" "$ae_minutes") --eval-every 1000 --device "$device" "${batch_args[@]}" "${train_args[@]}" \
        $(resume_flag "$out/ae")
}

train_gpt() {  # train_gpt NAME TOKENS MINUTES STEPS
    local ae=()
    [ "$2" = codes ] && ae=(--autoencoder "$out/ae")
    meshgpt-model train gpt --data "$out/tokenized" "${ae[@]}" --out "$out/$1" --preset micro --tokens "$2" \
        $(run_length "${4:-}" "$3") --eval-every 1000 --device "$device" "${batch_args[@]}" "${train_args[@]}" \
        $(resume_flag "$out/$1")
}

sample_gpt() {  # sample_gpt NAME: NUM_SAMPLES meshes from OUT/gpt_NAME into OUT/samples_NAME
    meshgpt-model sample "$out/gpt_$1" --out "$out/samples_$1" --num "$num" --seed "$seed" --device "$device" --overwrite \
        "${sample_args[@]}"
}

evaluate_samples() {  # evaluate_samples NAME: OUT/samples_NAME against the test split, and novelty
    meshgpt-model evaluate generation --samples "$out/samples_$1" --reference "$out/tokenized" --split test \
        --device "$device" --json > "$out/generation_$1.json" 2> "$out/generation_$1.err" \
        || echo "{\"error\": \"$(tail -1 "$out/generation_$1.err" | tr -d '"\\')\"}" > "$out/generation_$1.json"
    meshgpt-model evaluate novelty --samples "$out/samples_$1" --train "$out/tokenized" --split train \
        --out "$out/novelty_$1" --no-strips --candidates 16 --device "$device" --json > /dev/null \
        2> "$out/novelty_$1.err" || echo "[micro] novelty of $1 failed: $(tail -1 "$out/novelty_$1.err")" >&2
}

held_out_shapes() {  # the positive control's shapes: a fresh draw, every model exported as OBJ
    meshgpt-data export "$out/control/tokenized" --out "$out/samples_held_out" --format obj --overwrite
}

soups() {  # the negative control: random triangle soups with the learned-token samples' face counts
    "$python" "$here/../bench/micro_meshgpt.py" "$out" --write-soups "$out/samples_soup" --seed "$seed"
}

data_stages "$out" "$seed" "$count" "$test_fraction"
counts="$(meshgpt-data info "$out/tokenized" --json | "$python" -c '
import json, math, sys
info = json.load(sys.stdin)
test = info["splits"]["test"]
# the held-out control: a draw per category that keeps about as many models as the test split
# holds once --max-faces has rejected its share, all of them "test"
print(test, max(1, math.ceil(test * int(sys.argv[1]) / max(1, info["models"]))))' "$count")"
read -r test_count control_count <<< "$counts"
num="${NUM_SAMPLES:-$test_count}"
data_stages "$out/control" "$((seed + 1000000))" "$control_count" 1.0 _control

lane_a() {
    stage train_autoencoder train_autoencoder
    stage evaluate_autoencoder bash -c "meshgpt-model evaluate autoencoder '$out/ae' --data '$out/tokenized' --split test --device '$device' --json > '$out/ae_test.json' && meshgpt-model evaluate autoencoder '$out/ae' --data '$out/tokenized' --split train --device '$device' --json > '$out/ae_train.json'"
    stage train_gpt_codes train_gpt gpt_codes codes "$gpt_minutes" "${GPT_STEPS:-}"
    stage sample_codes sample_gpt codes
    stage evaluate_codes evaluate_samples codes
}

lane_b() {
    stage train_gpt_coordinates train_gpt gpt_coordinates coordinates "$coord_minutes" "${COORD_STEPS:-}"
    stage sample_coordinates sample_gpt coordinates
    stage evaluate_coordinates evaluate_samples coordinates
    stage held_out_shapes held_out_shapes
    stage evaluate_held_out evaluate_samples held_out
    # the soups copy lane A's face counts: wait for its samples
    while [ ! -f "$out/.done/sample_codes" ]; do
        if ! kill -0 "$lane_a_pid" 2> /dev/null; then return 1; fi
        sleep 5
    done
    stage soups soups
    stage evaluate_soup evaluate_samples soup
}

peer_python="${PEER_PYTHON:-$here/../.peer/bin/python}"
peer_script="$here/../bench/peer_meshgpt_pytorch.py"

lane_peer() {  # meshgpt-pytorch on the same shards, one core, after the hour
    if [ ! -x "$peer_python" ]; then
        echo "[micro] PEER=1 needs the peer's environment at $peer_python: bash bench/peer_venv.sh .peer" >&2
        return 1
    fi
    mkdir -p "$out/peer"
    stage peer_export bash -c "'$python' '$peer_script' export '$out/tokenized' --split train --out '$out/peer/train.npz' && '$python' '$peer_script' export '$out/tokenized' --split test --out '$out/peer/test.npz'"
    stage peer_train bash -c "OMP_NUM_THREADS=1 '$peer_python' '$peer_script' train '$out/peer/train.npz' --test '$out/peer/test.npz' --out '$out/peer' --ae-minutes '${PEER_AE_MINUTES:-$ae_minutes}' --gpt-minutes '${PEER_GPT_MINUTES:-$gpt_minutes}' --num '$num' --seed '$seed' --threads 1 > '$out/peer/train.log' 2>&1 || { tail -5 '$out/peer/train.log' >&2; exit 1; }"
    stage peer_samples "$python" "$peer_script" write-samples "$out/peer/samples.npz" --out "$out/samples_peer"
    stage evaluate_peer evaluate_samples peer
}

if [ "${PEER_ONLY:-0}" != 1 ]; then
    export OMP_NUM_THREADS=1  # one core per lane
    lane_a & lane_a_pid=$!
    lane_b & lane_b_pid=$!
    failed=0
    wait "$lane_a_pid" || failed=1
    wait "$lane_b_pid" || failed=1
    unset OMP_NUM_THREADS
    if [ "$failed" = 1 ]; then echo "[micro] a lane failed; rerun the same command to resume" >&2; exit 1; fi
fi
echo $(( $(date +%s) - MICRO_STARTED )) >> "$out/.done/.wall"  # the hour's wall clock, the peer apart
unset MICRO_STARTED
if [ "${PEER:-0}" = 1 ] || [ "${PEER_ONLY:-0}" = 1 ]; then
    lane_peer || { echo "[micro] the peer lane failed; rerun the same command to resume" >&2; exit 1; }
    rm -f "$out/.done/summary"  # the summary gains the peer row
fi
stage summary "$python" "$here/../bench/micro_meshgpt.py" "$out" --grid-rows "${GRID_ROWS:-8}" --quiet
cat "$out/summary.json"
