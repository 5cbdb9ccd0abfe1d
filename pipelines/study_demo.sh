#!/usr/bin/env bash
# A preference study on the sample data, after pipelines/quickstart.sh:
#   method A = each model's selected decimation, method B = its least decimated stored variant.
#
#   bash pipelines/study_demo.sh [WORKDIR]      (default WORKDIR: data/quickstart)
#
# Writes WORKDIR/study/{a,b}/ (OBJ files), WORKDIR/study/study.sqlite (+ .files/), then prints the
# commands that serve it and report on it. Rerunning starts a new study file.
set -euo pipefail
work="${1:-data/quickstart}"
export_dir="$work/export"
[ -d "$export_dir" ] || { echo "run pipelines/quickstart.sh $work first" >&2; exit 2; }
study="$work/study"
rm -rf "$study" && mkdir -p "$study/a" "$study/b"
for selected in $(find "$export_dir" -name '*.obj' ! -name '*.a*.obj' | sort); do
    id="$(basename "$selected" .obj)"
    finest="$(find "$(dirname "$selected")" -name "$id.a*.obj" | sort -V | head -n 1)"
    [ -n "$finest" ] || continue     # models with a single variant have nothing to compare
    cp "$selected" "$study/a/$id.obj"
    cp "$finest" "$study/b/$id.obj"
done
meshgpt-model study create --a "$study/a" --b "$study/b" --out "$study/study.sqlite" --seed 0 \
    --a-name selected --b-name finest-variant
echo "serve:  meshgpt-model study serve $study/study.sqlite      (then open http://127.0.0.1:8766/)"
echo "report: meshgpt-model study report $study/study.sqlite"
echo "browse: meshgpt-data browse $work/tokenized                (http://127.0.0.1:8765/)"
