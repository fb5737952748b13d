"""Several OpenVINO graphs timed in turns in one process, each at its own precision, so that a
shared machine's drift cancels (the steadier comparison where `lightspeed bench` runs a minute
apart disagree).

Usage: python openvino_turns.py GRAPH.onnx@PRECISION ... [ROUNDS=20 in the environment]

GRAPH is the graph lightspeed's OpenVINO runtime compiles (`cargo run --release --example
ov_graph MODEL.onnx GRAPH.onnx`; for an int8 file too), PRECISION OpenVINO's
INFERENCE_PRECISION_HINT (f32 for an int8 file's graph, as lightspeed runs it; bf16; f16).
Batch 32, 2 threads, LATENCY hint; each round runs 15 requests of every graph in turn, and the
speed-up is the median over rounds of the first graph's time / this one's (see
openvino_layers.interleaved).
"""
import os
import sys

import onnx
import openvino as ov

import openvino_layers as L


def main():
    if len(sys.argv) < 2 or any("@" not in a for a in sys.argv[1:]):
        sys.exit(__doc__)
    core = ov.Core()
    built = []
    for spec in sys.argv[1:]:
        path, prec = spec.rsplit("@", 1)
        c = L.channels(onnx.load(path))
        built.append((f"{os.path.basename(path)} @ {prec}", L.compile_(core, core.read_model(path), 32, c, prec)))
    L.interleaved(built, int(os.environ.get("ROUNDS", 20)), 32)


if __name__ == "__main__":
    main()
