"""OpenVINO's own Python API on a lightspeed ONNX file: the speed OpenVINO reaches without
lightspeed's input preparation, copies and output transform around it (the speed target's yardstick
for `--runtime openvino`).

Usage: python openvino_probe.py MODEL.onnx [--precisions bf16,f32] [--batches 1,4,32] [--secs 2]

For each precision (OpenVINO's INFERENCE_PRECISION_HINT), performance mode (LATENCY: one
request on both threads; THROUGHPUT: one stream per thread, requests in flight on each) and
batch, it compiles the model for a static [B, 12, 64, 64] input on 2 threads, feeds the same
random input tensor over and over for --secs seconds and prints ms per frame (LATENCY: median
request time / B; THROUGHPUT: wall time / frames).
"""
import argparse
import time

import numpy as np
import openvino as ov


def run(core, path, batch, mode, prec, secs):
    m = core.read_model(path)
    m.reshape({m.inputs[0].get_any_name(): [batch, 12, 64, 64]})
    cfg = {"INFERENCE_PRECISION_HINT": prec, "INFERENCE_NUM_THREADS": "2", "PERFORMANCE_HINT": mode}
    c = core.compile_model(m, "CPU", cfg)
    x = np.random.default_rng(0).random((batch, 12, 64, 64), dtype=np.float32)
    if mode == "LATENCY":
        r = c.create_infer_request()
        for _ in range(5):
            r.infer({0: x})
        ts = []
        end = time.perf_counter() + secs
        while time.perf_counter() < end:
            t = time.perf_counter()
            r.infer({0: x})
            ts.append(time.perf_counter() - t)
        return float(np.median(ts)) * 1e3 / batch
    q = ov.AsyncInferQueue(c, int(c.get_property("OPTIMAL_NUMBER_OF_INFER_REQUESTS")))
    for _ in range(8):
        q.start_async({0: x})
    q.wait_all()
    n, t = 0, time.perf_counter()
    while time.perf_counter() - t < secs:
        for _ in range(8):
            q.start_async({0: x})
        q.wait_all()
        n += 8
    return (time.perf_counter() - t) * 1e3 / (n * batch)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model")
    ap.add_argument("--precisions", default="bf16,f32")
    ap.add_argument("--batches", default="1,4,32")
    ap.add_argument("--secs", type=float, default=2.0)
    a = ap.parse_args()
    core = ov.Core()
    for prec in a.precisions.split(","):
        for mode in ["LATENCY", "THROUGHPUT"]:
            for b in [int(v) for v in a.batches.split(",")]:
                ms = run(core, a.model, b, mode, prec, a.secs)
                print(f"{a.model} {prec} {mode} batch {b}: {ms:.3f} ms/frame, {1e3 / ms:.0f} frames/s", flush=True)


if __name__ == "__main__":
    main()
