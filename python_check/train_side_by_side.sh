#!/bin/sh
# Training-step speed, side by side in one run (README "Training speed"): lightspeed's kernels
# and PyTorch interleaved for ROUNDS rounds (default 3), then candle's built-in ops once
# (skipped with CANDLE=0). Every line is the median of 5 steps (width, batch 32, 12 input
# channels, 64x64, L1 + Adam).
#
#   cargo build --release --example step_time
#   TORCH_PYTHON=/tmp/torchvenv/bin/python ROUNDS=5 python_check/train_side_by_side.sh
#   LOAD=1 TORCH_PYTHON=... python_check/train_side_by_side.sh   # the same, one core busy
#
# LOAD=1 runs every round beside a `nice -n 10` busy loop (one core's worth of work, as a
# render or a build beside a training is), started before the first round and stopped on
# exit: the loaded figure is as easy to reproduce as the quiet one. ST=PATH times another
# build of step_time (e.g. a copy of an older one) in place of target/release/examples/;
# ST="OLD NEW" times each of them in every round, so a change is compared in one run.
#
# PyTorch is optional (a multi-GB wheel; see python_check/torch_train_bench.py): without
# TORCH_PYTHON the PyTorch rows are skipped and said so.
set -eu
cd "$(dirname "$0")/.."
sts=${ST:-target/release/examples/step_time}
for st in $sts; do
  [ -x "$st" ] || { echo "$st: not found; build it first: cargo build --release --example step_time" >&2; exit 2; }
done
date
if [ "${LOAD:-0}" = 1 ]; then
  nice -n 10 sh -c 'while :; do :; done' &
  busy=$!
  trap 'kill "$busy" 2>/dev/null' EXIT INT TERM
  echo "load: a nice -n 10 busy loop (pid $busy) beside every round"
fi
rounds=${ROUNDS:-3}
round=0
while [ "$round" -lt "$rounds" ]; do
  round=$((round + 1))
  for st in $sts; do
    [ "$sts" = "$st" ] || echo "$st:"
    for w in 16 32 64; do "$st" "$w" 32 5 fast; done
  done
  if [ -n "${TORCH_PYTHON:-}" ]; then
    "$TORCH_PYTHON" python_check/torch_train_bench.py --widths 16,32,64 --steps 5
  else
    echo "PyTorch: skipped (set TORCH_PYTHON to a python with torch)"
  fi
done
[ "${CANDLE:-1}" = 0 ] && exit 0
for st in $sts; do :; done # the last one
"$st" 16 32 3 candle
"$st" 32 32 3 candle
"$st" 64 32 2 candle
