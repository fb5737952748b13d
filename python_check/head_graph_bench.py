"""The kernel head's ONNX graph, three ways, timed on ONNX Runtime and OpenVINO.

lightspeed's kernel head weighs S*k*k shifted copies of the (pyramid of the) frame by a
softmax over S*k*k logits per pixel (src/onnx/export.rs writes it). In the exported graph
that is a Slice of the padded frame, a Slice of the weights and a Mul per tap, summed by one
Sum, the softmax written out (ReduceMax, Sub, Exp, ReduceSum, Div). This script builds the
head alone (inputs: the linear frame [N,3,64,64] and the logits [N,S*k*k,64,64]) as

  A  that graph;
  B  the Softmax op (axis 1) and one Split of the weights instead of a Slice per tap;
  C  the Softmax op, the shifted copies stacked by one Concat, one Mul and one ReduceSum;
  R  not the same filter but the one the multi-scale designs use (Vogels et al. 2018):
     scale s filters the frame average-pooled by 2^s with its own k*k taps at 1/4^s of the
     pixels (its logits an input at that resolution), is upsampled (Resize, linear) and
     blended by a per-pixel softmax over the S scales: what filtering at reduced resolution
     would cost in the same ops;

checks that A, B and C give the same numbers, and prints ms per frame (batch N) on ONNX
Runtime's CPU provider and OpenVINO's CPU plugin, each timed for --seconds after a warm-up.

    python_check/.venv/bin/python python_check/head_graph_bench.py [--k 5 --scales 4]
"""

import argparse
import time

import numpy as np
import onnx
import onnxruntime as ort
import openvino as ov
from onnx import TensorProto as T
from onnx import helper as h
from onnx import numpy_helper as nh

ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
ap.add_argument("--k", type=int, default=5, help="taps per side of each scale's kernel")
ap.add_argument("--scales", type=int, default=4, help="scales of the pyramid")
ap.add_argument("--batch", type=int, default=32, help="frames per call")
ap.add_argument("--seconds", type=float, default=2.0, help="timing budget per graph and runtime")
ap.add_argument("--variants", default="ABCR", help="which graphs, e.g. AR")
args = ap.parse_args()
K, S, H, W, N = args.k, args.scales, 64, 64, args.batch
KK = S * K * K
BIG = 2**62


def i64(name, v):
    return h.make_node("Constant", [], [name], value=nh.from_array(np.array(v, np.int64), name))


def f32(name, v):
    return h.make_node("Constant", [], [name], value=nh.from_array(np.array(v, np.float32), name))


def taps(scale_dilates=True):
    """(scale, dy, dx) of every tap, in logit order (src/model/kernel_head.rs, all_taps)."""
    r = K // 2
    return [
        (s, (j // K - r) << (s if scale_dilates else 0), (j % K - r) << (s if scale_dilates else 0))
        for s in range(S)
        for j in range(K * K)
    ]


def edge_pad(nodes, src, out, r):
    nodes.append(i64(out + ".pads", [0, 0, r, r, 0, 0, r, r]))
    nodes.append(h.make_node("Pad", [src, out + ".pads"], [out], mode="edge"))


def atrous_sources(nodes):
    """The frame and the levels of its 1-2-1 tent pyramid, each edge-padded by its reach."""
    pads, src = [], "lin"
    tent = np.array([0.25, 0.5, 0.25], np.float32)
    for s in range(S):
        if s > 0:
            step = 1 << (s - 1)
            edge_pad(nodes, src, f"tent{s}.in", step)
            nodes.append(f32(f"tent{s}.w", np.tile(np.outer(tent, tent)[None, None], (3, 1, 1, 1))))
            nodes.append(
                h.make_node("Conv", [f"tent{s}.in", f"tent{s}.w"], [f"tent{s}"], group=3,
                            kernel_shape=[3, 3], dilations=[step, step])
            )
            src = f"tent{s}"
        r = (K // 2) << s
        edge_pad(nodes, src, f"padded{s}", r)
        pads.append((f"padded{s}", r))
    return pads


def shifted(nodes, src, r, dy, dx, out):
    """Rows dy + r .. and columns dx + r .. of a source padded by r: one tap's copy."""
    oy, ox = dy + r, dx + r
    end = lambda o: BIG if o == 2 * r else o - 2 * r  # noqa: E731
    nodes.append(i64(out + ".start", [oy, ox]))
    nodes.append(i64(out + ".end", [end(oy), end(ox)]))
    nodes.append(h.make_node("Slice", [src, out + ".start", out + ".end", "axes23"], [out]))


def softmax_written_out(nodes, x, out):
    nodes.append(h.make_node("ReduceMax", [x], [out + ".max"], axes=[1], keepdims=1))
    nodes.append(h.make_node("Sub", [x, out + ".max"], [out + ".c"]))
    nodes.append(h.make_node("Exp", [out + ".c"], [out + ".e"]))
    nodes.append(h.make_node("ReduceSum", [out + ".e", "axis1"], [out + ".s"], keepdims=1))
    nodes.append(h.make_node("Div", [out + ".e", out + ".s"], [out]))


def graph(variant):
    nodes = [i64("axes23", [2, 3]), i64("axis1", [1]), i64("axis2", [2])]
    inputs = [h.make_tensor_value_info("lin", T.FLOAT, ["N", 3, H, W])]
    if variant in "ABC":
        inputs.append(h.make_tensor_value_info("logits", T.FLOAT, ["N", KK, H, W]))
        pads = atrous_sources(nodes)
        sh = []
        for j, (s, dy, dx) in enumerate(taps()):
            shifted(nodes, pads[s][0], pads[s][1], dy, dx, f"shift{j}")
            sh.append(f"shift{j}")
        if variant == "A":
            softmax_written_out(nodes, "logits", "wts")
            ws = []
            for j in range(KK):
                nodes.append(i64(f"w{j}.s", [j]))
                nodes.append(i64(f"w{j}.e", [j + 1]))
                nodes.append(h.make_node("Slice", ["wts", f"w{j}.s", f"w{j}.e", "axis1"], [f"w{j}"]))
                ws.append(f"w{j}")
        else:
            nodes.append(h.make_node("Softmax", ["logits"], ["wts"], axis=1))
            ws = [f"w{j}" for j in range(KK)]
        if variant == "B":
            nodes.append(h.make_node("Split", ["wts"], ws, axis=1))
        if variant in "AB":
            for j in range(KK):
                nodes.append(h.make_node("Mul", [sh[j], ws[j]], [f"prod{j}"]))
            nodes.append(h.make_node("Sum", [f"prod{j}" for j in range(KK)], ["out"]))
        else:
            for j in range(KK):
                nodes.append(h.make_node("Unsqueeze", [sh[j], "axis2"], [f"u{j}"]))
            nodes.append(h.make_node("Concat", [f"u{j}" for j in range(KK)], ["patches"], axis=2))
            nodes.append(h.make_node("Unsqueeze", ["wts", "axis1"], ["wts5"]))
            nodes.append(h.make_node("Mul", ["patches", "wts5"], ["weighted"]))
            nodes.append(h.make_node("ReduceSum", ["weighted", "axis2"], ["out"], keepdims=0))
    else:  # R: per-scale filtering at reduced resolution, upsampled and blended
        inputs.append(h.make_tensor_value_info("blend", T.FLOAT, ["N", S, H, W]))
        softmax_written_out(nodes, "blend", "beta")
        r, ups = K // 2, []
        for s in range(S):
            hs, src = H >> s, "lin"
            inputs.append(h.make_tensor_value_info(f"logits{s}", T.FLOAT, ["N", K * K, hs, W >> s]))
            if s > 0:
                f = 1 << s
                nodes.append(h.make_node("AveragePool", ["lin"], [f"pool{s}"], kernel_shape=[f, f], strides=[f, f]))
                src = f"pool{s}"
            edge_pad(nodes, src, f"padded{s}", r)
            softmax_written_out(nodes, f"logits{s}", f"wts{s}")
            prods = []
            for j in range(K * K):
                dy, dx = j // K - r, j % K - r
                shifted(nodes, f"padded{s}", r, dy, dx, f"s{s}.shift{j}")
                nodes.append(i64(f"s{s}.w{j}.s", [j]))
                nodes.append(i64(f"s{s}.w{j}.e", [j + 1]))
                nodes.append(h.make_node("Slice", [f"wts{s}", f"s{s}.w{j}.s", f"s{s}.w{j}.e", "axis1"], [f"s{s}.w{j}"]))
                nodes.append(h.make_node("Mul", [f"s{s}.shift{j}", f"s{s}.w{j}"], [f"s{s}.p{j}"]))
                prods.append(f"s{s}.p{j}")
            nodes.append(h.make_node("Sum", prods, [f"filtered{s}"]))
            if s > 0:
                nodes.append(f32(f"scales{s}", [1, 1, 1 << s, 1 << s]))
                nodes.append(h.make_node("Resize", [f"filtered{s}", "", f"scales{s}"], [f"up{s}"], mode="linear"))
            else:
                nodes.append(h.make_node("Identity", ["filtered0"], ["up0"]))
            nodes.append(i64(f"b{s}.s", [s]))
            nodes.append(i64(f"b{s}.e", [s + 1]))
            nodes.append(h.make_node("Slice", ["beta", f"b{s}.s", f"b{s}.e", "axis1"], [f"beta{s}"]))
            nodes.append(h.make_node("Mul", [f"up{s}", f"beta{s}"], [f"blended{s}"]))
            ups.append(f"blended{s}")
        nodes.append(h.make_node("Sum", ups, ["out"]))
    g = h.make_graph(nodes, "head", inputs, [h.make_tensor_value_info("out", T.FLOAT, ["N", 3, H, W])])
    m = h.make_model(g, opset_imports=[h.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.checker.check_model(m)
    return m


def per_frame_ms(run):
    run()
    t, n = time.perf_counter(), 0
    while time.perf_counter() - t < args.seconds:
        run()
        n += 1
    return (time.perf_counter() - t) / n / N * 1e3


rng = np.random.default_rng(0)
feeds = {"lin": rng.random((N, 3, H, W), np.float32),
         "logits": rng.standard_normal((N, KK, H, W)).astype(np.float32),
         "blend": rng.standard_normal((N, S, H, W)).astype(np.float32)}
for s in range(S):
    feeds[f"logits{s}"] = rng.standard_normal((N, K * K, H >> s, W >> s)).astype(np.float32)
core, ref = ov.Core(), None
print(f"kernel head, {S} scales of {K}x{K} taps, batch {N}, 64x64; ms per frame")
for v in args.variants:
    b = graph(v).SerializeToString()
    so = ort.SessionOptions()
    so.log_severity_level = 3  # the unused axis constants are no news
    sess = ort.InferenceSession(b, so, providers=["CPUExecutionProvider"])
    names = [i.name for i in sess.get_inputs()]
    feed = {k: feeds[k] for k in names}
    out = sess.run(None, feed)[0]
    cm = core.compile_model(core.read_model(b, b""), "CPU")
    ov_out = cm([feed[k] for k in names])[0]
    same = ""
    if v in "ABC":
        ref = out if ref is None else ref
        same = f"  max |diff| to the first: ort {np.abs(out - ref).max():.1e}, openvino {np.abs(ov_out - ref).max():.1e}"
    t_ort = per_frame_ms(lambda: sess.run(None, feed))
    t_ov = per_frame_ms(lambda: cm([feed[k] for k in names]))
    print(f"{v}: ort {t_ort:.3f}  openvino {t_ov:.3f}{same}")
