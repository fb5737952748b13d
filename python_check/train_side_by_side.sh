#!/bin/sh
# Training-step speed, side by side in one run (README "Training speed"): lightspeed's kernels
# and PyTorch interleaved for ROUNDS rounds (default 3), then candle's built-in ops once
# (skipped with CANDLE=0). Every line is the median of 5 steps (width, batch 32, 12 input
# channels, 64x64, L1 + Adam).
#
#   cargo build --release --example step_time
#   TORCH_PYTHON=/tmp/torchvenv/bin/python ROUNDS=5 python_check/train_side_by_side.sh
#
# PyTorch is optional (a multi-GB wheel; see python_check/torch_train_bench.py): without
# TORCH_PYTHON the PyTorch rows are skipped and said so.
set -eu
cd "$(dirname "$0")/.."
st=target/release/examples/step_time
[ -x "$st" ] || { echo "build it first: cargo build --release --example step_time" >&2; exit 2; }
date
rounds=${ROUNDS:-3}
round=0
while [ "$round" -lt "$rounds" ]; do
  round=$((round + 1))
  for w in 16 32 64; do "$st" "$w" 32 5 fast; done
  if [ -n "${TORCH_PYTHON:-}" ]; then
    "$TORCH_PYTHON" python_check/torch_train_bench.py --widths 16,32,64 --steps 5
  else
    echo "PyTorch: skipped (set TORCH_PYTHON to a python with torch)"
  fi
done
[ "${CANDLE:-1}" = 0 ] && exit 0
"$st" 16 32 3 candle
"$st" 32 32 3 candle
"$st" 64 32 2 candle
