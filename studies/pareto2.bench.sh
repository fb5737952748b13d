#!/usr/bin/env bash
# Quiet benchmark of the second front (studies/pareto2.json) and the shipped tiers: each model
# exported in int8 calibrated on the training split of data/mix-st1 (64 frames over its
# scenes), then one `bench` run per model — fp32 and int8 on ONNX Runtime and OpenVINO at
# batches 1 and 32 — with OIDN timed by its own oidnBenchmark in the same run. Stop every
# background job first (kill -STOP); results go to docs/bench/pareto2_NAME.{md,json}.
#   studies/pareto2.bench.sh NAME=DIR [NAME=DIR ...]
# Another study's points: CALIB=DATA (its data folder) and PREFIX=NAME (file names), e.g.
#   CALIB=data/ms3 PREFIX=pareto3 studies/pareto2.bench.sh p4-d3-w16=runs/pareto3/runs/p4-d3-w16
# PRECISIONS=fp32,bf16,int8 adds OpenVINO's bf16 rows (skipped, with the reason, on a CPU
# without bf16 units), as the fourth front's benchmarks were run.
set -euo pipefail
L=${L:-target/release/lightspeed}
out=${OUT:-docs/bench}
calib=${CALIB:-data/mix-st1}
prefix=${PREFIX:-pareto2}
precisions=${PRECISIONS:-fp32,int8}
tmp=${INT8_DIR:-runs/$prefix-bench}   # the int8 files stay here, for `eval --precisions int8`
mkdir -p "$tmp"
date
lscpu | grep -m1 "Model name"
for arg in "$@"; do
  name=${arg%%=*}
  dir=${arg#*=}
  "$L" export-onnx --checkpoint "$dir" --precision int8 --calibrate "$calib" --out "$tmp/$name.int8.onnx" >/dev/null
  "$L" bench --model "$tmp/$name.int8.onnx" --runtimes ort,openvino --precisions "$precisions" --batches 1,32 \
    --budget 3 --min-runs 3 --with-oidn --json "$out/${prefix}_$name.json" > "$out/${prefix}_$name.md" 2>"$tmp/$name.err" \
    || { cat "$tmp/$name.err" >&2; exit 1; }
  grep -E "fastest|OIDN" "$out/${prefix}_$name.md" | tail -3
done
date
