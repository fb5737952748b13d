#!/usr/bin/env bash
# A first look at generalisation on held-out scenes, until `lightspeed study` exists: trains
# the configurations below on one frozen snapshot of the random-family corpus (split by scene)
# with one short schedule, then scores each on the held-out sample (samples/random-test60:
# noisy, Gaussian blur, the model) with `lightspeed eval`. Reruns skip finished runs and
# resume half-finished ones.
#
#   scripts/generalisation_study.sh                 # defaults below
#   SNAP=data/random-snap E1=20 E2=10 OUT=runs/study1 scripts/generalisation_study.sh
set -euo pipefail
cd "$(dirname "$0")/.."
L=${L:-target/release/lightspeed}
CORPUS=${CORPUS:-data/random-seed0}
SNAP=${SNAP:-data/random-seed0-snap}
OUT=${OUT:-runs/study1}
SCHED=(--epochs1 "${E1:-20}" --epochs2 "${E2:-10}" --batch 32 --seed 0 --width "${WIDTH:-16}")

# the corpus grows while it renders: every run trains on the same frozen views
if [ ! -f "$SNAP/manifest.csv" ]; then
  "$L" dataset merge "$CORPUS" --out "$SNAP"
fi
"$L" dataset info "$SNAP" --limit 1 | sed -n '/^split/,/^$/p'
mkdir -p "$OUT"

run() {
  local name=$1
  shift
  local dir=$OUT/$name
  if [ ! -f "$dir/report.json" ]; then
    local resume=()
    [ -f "$dir/checkpoint.safetensors" ] && resume=(--resume)
    "$L" train --data "$SNAP" --out "$dir" "${SCHED[@]}" "$@" "${resume[@]}" 2>&1 | tail -3
  fi
  if [ ! -f "$dir/eval_sample.json" ]; then
    "$L" eval samples/random-test60 --model "$dir" --runtimes tract --precisions fp32 \
      --json "$dir/eval_sample.json" > "$dir/eval_sample.md"
  fi
}

run log1p --transform log1p
run demod --transform demod
run log1p-aug --transform log1p --aug-flips --aug-permute --aug-exposure 1
run demod-aug --transform demod --aug-flips --aug-permute --aug-exposure 1

# one table: corpus test split (held-out scenes) from each report, the sample from each eval
python3 - "$OUT" <<'PY'
import json, sys, os
out = sys.argv[1]
print("| run | train s | corpus test PSNR (noisy → model) | sample PSNR | sample SSIM |")
print("|---|---:|---:|---:|---:|")
base = None
for name in sorted(os.listdir(out)):
    d = os.path.join(out, name)
    if not os.path.isfile(os.path.join(d, "eval_sample.json")):
        continue
    rep = json.load(open(os.path.join(d, "report.json")))
    ev = json.load(open(os.path.join(d, "eval_sample.json")))
    rows = {r["method"]: r for r in ev["rows"]}
    m = [r for k, r in rows.items() if k.startswith("lightspeed")][0]
    base = rows
    print(f"| {name} | {rep['wall_seconds']:.0f} | {rep['test_psnr_noisy']:.2f} → {rep['test_psnr_model']:.2f} "
          f"| {m['psnr_db']:.2f} | {m['ssim']:.3f} |")
if base:
    for k in ("noisy (1 spp)", "Gaussian blur σ=3 px"):
        print(f"| {k} | | | {base[k]['psnr_db']:.2f} | {base[k]['ssim']:.3f} |")
PY
