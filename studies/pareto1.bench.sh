#!/usr/bin/env bash
# quiet benchmark of the study's front: fp32 and calibrated int8, ort and openvino, batch 1 and 32, OIDN timed in each run
set -euo pipefail
L=target/release/lightspeed
for m in p4-d3-w4-k3 p4-d3-w8 p4-d3-w16 k9s2-w32; do
  d=runs/pareto1/runs/$m
  $L export-onnx --checkpoint $d --precision int8 --calibrate data/pareto1-snap --out runs/pareto1-bench/$m.int8.onnx >/dev/null
  $L bench --model $d --runtimes ort,openvino --precisions fp32 --batches 1,32 --budget 4 --min-runs 3 --with-oidn --json runs/pareto1-bench/$m.fp32.json > runs/pareto1-bench/$m.fp32.md 2>/dev/null
  $L bench --model runs/pareto1-bench/$m.int8.onnx --runtimes ort,openvino --precisions int8 --batches 1,32 --budget 4 --min-runs 3 --json runs/pareto1-bench/$m.int8.json > runs/pareto1-bench/$m.int8.md 2>/dev/null
done
