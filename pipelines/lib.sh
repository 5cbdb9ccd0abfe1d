# Shared by the pipelines (sourced, not run): resumable stages and the flag that continues a
# training run. The caller sets $out (the output folder) and $stage_tag (its name in log lines).

stage() {  # stage NAME COMMAND...: run once, record its seconds in $out/.done/NAME
    local name="$1"; shift
    if [ -f "$out/.done/$name" ]; then
        echo "[$stage_tag] $name: done before ($(cat "$out/.done/$name") s)" >&2
        return
    fi
    echo "[$stage_tag] $name" >&2
    local start=$SECONDS
    "$@"
    echo $((SECONDS - start)) > "$out/.done/$name"
}

# --resume when a training run left a checkpoint; --overwrite when it died before its first
# (train refuses a folder that holds a run otherwise)
resume_flag() {
    if [ -f "$1/checkpoint/trainer.json" ]; then echo --resume; elif [ -e "$1/metrics.csv" ]; then echo --overwrite; fi
}
