"""Where OpenVINO spends its time on a lightspeed ONNX file, and what equivalent graphs or
tensor formats would save (what is left of the 12x-OIDN-fast target is inside
OpenVINO).

Usage: python openvino_layers.py MODEL.onnx [--batch 32] [--precision bf16] [--rounds 20]

MODEL.onnx as written is the canonical graph; lightspeed's OpenVINO runtime compiles another
(the decoder Concat split away and a pooled head in one Conv per scale, `onnx::Layout`). To
profile what it runs, write that graph first: `cargo run --release --example ov_graph
MODEL.onnx OV.onnx`.

1. Per-layer profile: OpenVINO's own counters (PERF_COUNT) over 50 inferences of one
   static [B, C, 64, 64] request on 2 threads (LATENCY hint), the layers sorted by time, with
   the kernel OpenVINO picked for each ("ref_*" is its slow reference implementation), then
   the totals per layer type (and how many layers of each).
2. Equivalent graphs, compiled side by side and timed in interleaved rounds (the median of
   15 requests per round; the speed-up is the median over rounds of baseline time / variant
   time, so a shared machine's drift cancels): the file as it is; every decoder Concat + Conv
   split into two Convs on the two inputs and an Add (no Concat; int8 graphs: each input
   quantized with the Concat's range, the int8 weights split); every ConvTranspose 2x2 /
   stride 2 as a 1x1 Conv to 4x the channels + DepthToSpace; every output that leaves through a
   Transpose (a stem model's NHWC sub-pixel logits) left in NCHW instead; int8 files: every
   float ConvTranspose weight fed a dequantized input made int8 per output channel, and every
   int8 one made float (the two forms lightspeed's int8 export has written; each variant
   leaves a graph without such weights as it is). All give the same values to bf16 rounding
   (the NCHW one in another layout; the ConvTranspose ones to a 7-bit weight step).
3. Tensor formats (PrePostProcessor; the same compiled network otherwise): the input as
   f32 NCHW (what lightspeed hands over), f32 NHWC, bf16 NCHW, bf16 NHWC, and bf16 NHWC in
   with a bf16 output, timed the same way. The data is fed as ready-made tensors: the cost
   of producing that format on the caller's side is not included.
"""
import argparse
import collections
import os
import tempfile
import time

import numpy as np
import onnx
import openvino as ov
from onnx import helper
from onnx import numpy_helper as nh


def inits(m):
    return {i.name: nh.to_array(i) for i in m.graph.initializer}


def add_init(m, name, arr):
    m.graph.initializer.append(nh.from_array(np.ascontiguousarray(arr, dtype=np.float32), name))


def out_channels(m, tensor):
    """Channels of a tensor made by a Conv/ConvTranspose (possibly through a Relu)."""
    by_out = {n.output[0]: n for n in m.graph.node}
    w = inits(m)
    n = by_out[tensor]
    while n.op_type in ("Relu", "DepthToSpace", "QuantizeLinear", "DequantizeLinear"):
        scale = 4 if n.op_type == "DepthToSpace" else 1
        n = by_out[n.input[0]]
        if scale == 4:
            return w[n.input[1]].shape[0] // 4
    # the weight itself, or the int8 one a DequantizeLinear reads
    weight = {d.output[0]: d.input[0] for d in m.graph.node if d.op_type == "DequantizeLinear"}
    shape = w[weight.get(n.input[1], n.input[1])].shape
    return shape[1] if n.op_type == "ConvTranspose" else shape[0]


def split_concat(m):
    """Conv(Concat(a, b)) -> Conv_a(a) + Conv_b(b): the same sum, no Concat."""
    w = inits(m)
    convs_read = {n.input[0] for n in m.graph.node if n.op_type == "Conv"}
    # only the Concats a Conv reads (the decoder's): the albedo detail's Concat of the frame
    # and the albedo feeds the kernel head, not a Conv, and stays
    cats = {n.output[0]: n for n in m.graph.node if n.op_type == "Concat" and n.output[0] in convs_read}
    nodes = []
    for n in m.graph.node:
        if n.op_type == "Concat" and n.output[0] in cats:
            continue
        if n.op_type == "Conv" and n.input[0] in cats:
            cat, weight = cats[n.input[0]], w[n.input[1]]
            attrs = {a.name: helper.get_attribute_value(a) for a in n.attribute}
            parts, off = [], 0
            for k, src in enumerate(cat.input):
                c = out_channels(m, src)
                add_init(m, f"{n.name}.w{k}", weight[:, off:off + c])
                off += c
                ins = [src, f"{n.name}.w{k}"] + ([n.input[2]] if k == 0 else [])
                parts.append(f"{n.name}.part{k}")
                nodes.append(helper.make_node("Conv", ins, [parts[-1]], name=parts[-1], **attrs))
            assert off == weight.shape[1], "concat channels"
            nodes.append(helper.make_node("Add", parts, [n.output[0]], name=n.name + ".add"))
        else:
            nodes.append(n)
    del m.graph.node[:]
    m.graph.node.extend(nodes)
    return m


def split_concat_int8(m):
    """int8 graphs: Conv(DQ(Q(Concat(a, b)))) -> Conv_a(DQ(Q(a))) + Conv_b(DQ(Q(b))), each
    input quantized with the Concat's scale and the int8 weights split along input channels:
    the same sum, no Concat (split_concat leaves int8 graphs as they are)."""
    w = inits(m)
    by_out = {n.output[0]: n for n in m.graph.node}
    readers = collections.defaultdict(list)
    for n in m.graph.node:
        for t in n.input:
            readers[t].append(n)
    replace, drop = {}, set()
    for cat in (n for n in m.graph.node if n.op_type == "Concat"):
        q = readers[cat.output[0]]
        if len(q) != 1 or q[0].op_type != "QuantizeLinear":
            continue
        q = q[0]
        dq = readers[q.output[0]][0]
        conv = readers[dq.output[0]][0]
        if conv.op_type != "Conv" or conv.input[1] not in by_out:
            continue
        wdq = by_out[conv.input[1]]
        wq = w[wdq.input[0]]
        attrs = {a.name: helper.get_attribute_value(a) for a in conv.attribute}
        new, parts, off = [], [], 0
        for k, src in enumerate(cat.input):
            c = out_channels(m, src)
            b = f"{conv.name}.part{k}"
            m.graph.initializer.append(nh.from_array(np.ascontiguousarray(wq[:, off:off + c]), b + ".wq"))
            off += c
            new += [helper.make_node("DequantizeLinear", [b + ".wq", *wdq.input[1:]], [b + ".w"], name=b + ".wdq", axis=0),
                    helper.make_node("QuantizeLinear", [src, *q.input[1:]], [b + ".xq"], name=b + ".xq"),
                    helper.make_node("DequantizeLinear", [b + ".xq", *q.input[1:]], [b + ".x"], name=b + ".xdq"),
                    helper.make_node("Conv", [b + ".x", b + ".w"] + ([conv.input[2]] if k == 0 else []),
                                     [b], name=b, **attrs)]
            parts.append(b)
        assert off == wq.shape[1], "concat channels"
        new.append(helper.make_node("Add", parts, [conv.output[0]], name=conv.name + ".add"))
        replace[conv.output[0]] = new
        drop |= {cat.output[0], q.output[0], dq.output[0]}
    nodes = []
    for n in m.graph.node:
        if n.output[0] in replace:
            nodes += replace[n.output[0]]
        elif n.output[0] not in drop:
            nodes.append(n)
    del m.graph.node[:]
    m.graph.node.extend(nodes)
    return m


def convt_as_depth_to_space(m):
    """ConvTranspose 2x2/2 -> 1x1 Conv (4x channels, CRD order) + DepthToSpace; int8 weights
    stay int8 (each output channel's scale on its four rows)."""
    w = inits(m)
    dq = {n.output[0]: n for n in m.graph.node if n.op_type == "DequantizeLinear"}
    nodes = []
    for n in m.graph.node:
        if n.op_type != "ConvTranspose":
            nodes.append(n)
            continue
        bias = w[n.input[2]]
        if n.input[1] in dq:
            d = dq[n.input[1]]
            q, scale = w[d.input[0]], w[d.input[1]]
            ci, co = q.shape[:2]
            base = n.name + ".w1q"
            m.graph.initializer.extend([
                nh.from_array(np.ascontiguousarray(q.transpose(1, 2, 3, 0).reshape(co * 4, ci, 1, 1)), base),
                nh.from_array(np.repeat(scale, 4).astype(np.float32), base + "_scale"),
                nh.from_array(np.zeros(co * 4, dtype=np.int8), base + "_zp")])
            nodes.append(helper.make_node("DequantizeLinear", [base, base + "_scale", base + "_zp"],
                                          [n.name + ".w1"], name=base + "_dq", axis=0))
        else:
            weight = w[n.input[1]]
            ci, co = weight.shape[:2]
            add_init(m, n.name + ".w1", weight.transpose(1, 2, 3, 0).reshape(co * 4, ci, 1, 1))
        add_init(m, n.name + ".b1", np.repeat(bias, 4))
        nodes.append(helper.make_node("Conv", [n.input[0], n.name + ".w1", n.name + ".b1"],
                                      [n.name + ".c"], name=n.name + ".c", kernel_shape=[1, 1]))
        nodes.append(helper.make_node("DepthToSpace", [n.name + ".c"], [n.output[0]],
                                      name=n.name + ".d2s", blocksize=2, mode="CRD"))
    del m.graph.node[:]
    m.graph.node.extend(nodes)
    return m


def nchw_outputs(m):
    """Graph outputs produced by a Transpose (NCHW -> NHWC) leave in NCHW: the Transpose goes."""
    outs = {o.name: o for o in m.graph.output}
    nodes = []
    for n in m.graph.node:
        if n.op_type == "Transpose" and n.output[0] in outs:
            for p in m.graph.node:
                p.output[:] = [n.output[0] if t == n.input[0] else t for t in p.output]
            dims = outs[n.output[0]].type.tensor_type.shape.dim
            perm = list(helper.get_attribute_value(next(a for a in n.attribute if a.name == "perm")))
            old = [onnx.TensorShapeProto.Dimension() for _ in dims]
            for k, d in enumerate(dims):
                old[k].CopyFrom(d)
            for k, src in enumerate(perm):
                dims[src].CopyFrom(old[k])
            continue
        nodes.append(n)
    del m.graph.node[:]
    m.graph.node.extend(nodes)
    return m


def convt_int8_weights(m, bits=7):
    """A float ConvTranspose weight fed by a dequantized input -> int8 per output channel
    (axis 1 of [ci, co, kh, kw], symmetric, `bits` as lightspeed's Conv weights) through a
    DequantizeLinear, the pattern OpenVINO's low-precision pass runs in int8."""
    w = inits(m)
    dq_out = {n.output[0] for n in m.graph.node if n.op_type == "DequantizeLinear"}
    qmax = 2 ** (bits - 1) - 1
    nodes = []
    for n in m.graph.node:
        if n.op_type == "ConvTranspose" and n.input[0] in dq_out and n.input[1] in w:
            weight = w[n.input[1]].astype(np.float32)
            amax = np.abs(weight).max(axis=(0, 2, 3))
            scale = np.where(amax > 0, amax / qmax, 1.0).astype(np.float32)
            q = np.clip(np.round(weight / scale[None, :, None, None]), -qmax, qmax).astype(np.int8)
            base = n.name + ".wq"
            m.graph.initializer.extend([nh.from_array(q, base), nh.from_array(scale, base + "_scale"),
                                        nh.from_array(np.zeros_like(q[0, :, 0, 0]), base + "_zp")])
            nodes.append(helper.make_node("DequantizeLinear", [base, base + "_scale", base + "_zp"],
                                          [base + "_dq"], name=base + "_dq", axis=1))
            n.input[1] = base + "_dq"
        nodes.append(n)
    del m.graph.node[:]
    m.graph.node.extend(nodes)
    return m


def convt_float_weights(m):
    """The inverse of convt_int8_weights: a ConvTranspose whose weights come through a
    DequantizeLinear gets them as float (lightspeed's int8 export before 2026-12-25)."""
    w = inits(m)
    dq = {n.output[0]: n for n in m.graph.node if n.op_type == "DequantizeLinear"}
    drop = set()
    for n in m.graph.node:
        if n.op_type == "ConvTranspose" and n.input[1] in dq:
            d = dq[n.input[1]]
            q, scale = w[d.input[0]].astype(np.float32), w[d.input[1]]
            add_init(m, n.name + ".wf", q * scale[None, :, None, None])
            n.input[1] = n.name + ".wf"
            drop.add(d.output[0])
    keep = [n for n in m.graph.node if n.output[0] not in drop]
    del m.graph.node[:]
    m.graph.node.extend(keep)
    return m


def nhwc_outputs(m, min_channels=2):
    """The inverse of nchw_outputs: every NCHW graph output of at least `min_channels` channels
    leaves through a Transpose to NHWC (what a stem model's sub-pixel logits do)."""
    made_by_transpose = {n.output[0] for n in m.graph.node if n.op_type == "Transpose"}
    for o in m.graph.output:
        dims = o.type.tensor_type.shape.dim
        if o.name in made_by_transpose or len(dims) != 4 or dims[1].dim_value < min_channels:
            continue
        inner = o.name + "_nchw"
        for p in m.graph.node:
            p.output[:] = [inner if t == o.name else t for t in p.output]
            p.input[:] = [inner if t == o.name else t for t in p.input]
        m.graph.node.append(helper.make_node("Transpose", [inner], [o.name], name=o.name + "_nhwc",
                                             perm=[0, 2, 3, 1]))
        old = [onnx.TensorShapeProto.Dimension() for _ in dims]
        for k, d in enumerate(dims):
            old[k].CopyFrom(d)
        for k, src in enumerate([0, 2, 3, 1]):
            dims[k].CopyFrom(old[src])
    return m


def channels(m):
    return m.graph.input[0].type.tensor_type.shape.dim[1].dim_value


def compile_(core, model, batch, c, prec, perf=False, tensor=None):
    """tensor: None, or (input element type, input layout, output element type or None)."""
    model.reshape({model.inputs[0].get_any_name(): [batch, c, 64, 64]})
    shape, etype = [batch, c, 64, 64], ov.Type.f32
    if tensor is not None:
        in_t, in_l, out_t = tensor
        p = ov.preprocess.PrePostProcessor(model)
        p.input().tensor().set_element_type(in_t).set_layout(ov.Layout(in_l))
        p.input().model().set_layout(ov.Layout("NCHW"))
        if out_t is not None:  # every output: a graph cut at the logits has several
            for k in range(len(model.outputs)):
                p.output(k).tensor().set_element_type(out_t)
        model = p.build()
        shape = [batch, 64, 64, c] if in_l == "NHWC" else shape
        etype = in_t
    cfg = {"INFERENCE_PRECISION_HINT": prec, "INFERENCE_NUM_THREADS": "2", "PERFORMANCE_HINT": "LATENCY"}
    if perf:
        cfg["PERF_COUNT"] = "YES"
    compiled = core.compile_model(model, "CPU", cfg)
    req = compiled.create_infer_request()
    x = ov.Tensor(etype, shape)
    if etype == ov.Type.f32:
        x.data[:] = np.random.default_rng(0).random(shape, dtype=np.float32)
    for _ in range(10):
        req.infer({0: x})
    return compiled, req, x


def profile(core, path, batch, prec):
    m = core.read_model(path)
    c = m.inputs[0].get_partial_shape()[1].get_length()
    _, req, x = compile_(core, m, batch, c, prec, perf=True)
    agg, kind, times = collections.defaultdict(float), {}, []
    n = 50
    for _ in range(n):
        t = time.perf_counter()
        req.infer({0: x})
        times.append(time.perf_counter() - t)
        for p in req.profiling_info:
            agg[p.node_name] += p.real_time.total_seconds() * 1e6 / n / batch
            kind[p.node_name] = (p.node_type, p.exec_type)
    total = sum(agg.values())
    print(f"## per-layer profile, {prec}, batch {batch}: {np.median(times) * 1e3 / batch:.4f} ms per frame "
          f"(median request / B, counters on), layers sum to {total / 1e3:.4f}")
    for name, us in sorted(agg.items(), key=lambda kv: -kv[1]):
        if us > 0:
            print(f"{us:8.2f} us/frame {100 * us / total:5.1f} %  {kind[name][0]:24s} {kind[name][1]:30s} {name}")
    by_type, count = collections.defaultdict(float), collections.Counter()
    for name, us in agg.items():
        by_type[kind[name][0]] += us
        count[kind[name][0]] += 1
    print("by layer type: " + ", ".join(f"{t} {100 * us / total:.1f} % ({count[t]})"
                                        for t, us in sorted(by_type.items(), key=lambda kv: -kv[1]) if us > 0))


def interleaved(built, rounds, batch):
    res = {name: [] for name, _ in built}
    for _ in range(rounds):
        for name, (_, req, x) in built:
            ts = []
            for _ in range(15):
                t = time.perf_counter()
                req.infer({0: x})
                ts.append(time.perf_counter() - t)
            res[name].append(np.median(ts) * 1e3 / batch)
    base = np.array(res[built[0][0]])
    for name, v in res.items():
        v = np.array(v)
        print(f"{name:34s} {np.median(v):.4f} ms/frame ({1e3 / np.median(v):6.0f} frames/s), "
              f"speed-up {np.median(base / v):.3f}", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--precision", default="bf16", help="OpenVINO's INFERENCE_PRECISION_HINT")
    ap.add_argument("--rounds", type=int, default=20)
    a = ap.parse_args()
    core = ov.Core()
    profile(core, a.model, a.batch, a.precision)

    print(f"\n## equivalent graphs, {a.precision}, batch {a.batch}, {a.rounds} interleaved rounds")
    src = onnx.load(a.model)
    c = channels(src)
    variants = [("as exported", lambda m: m), ("decoder Concat split into two Convs", split_concat),
                ("int8 decoder Concat split into two Convs", split_concat_int8),
                ("ConvTranspose as Conv + DepthToSpace", convt_as_depth_to_space),
                ("NHWC outputs left in NCHW", nchw_outputs),
                ("NCHW outputs in NHWC", nhwc_outputs),
                ("ConvTranspose weights in int8", convt_int8_weights),
                ("ConvTranspose weights in float", convt_float_weights)]
    built = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, f in variants:
            path = os.path.join(tmp, "v.onnx")
            onnx.save(f(onnx.load(a.model)), path)
            built.append((name, compile_(core, core.read_model(path), a.batch, c, a.precision)))
    interleaved(built, a.rounds, a.batch)

    print(f"\n## tensor formats, {a.precision}, batch {a.batch}, {a.rounds} interleaved rounds")
    bf, f32 = ov.Type.bf16, ov.Type.f32
    formats = [("f32 NCHW in (lightspeed's)", (f32, "NCHW", None)), ("f32 NHWC in", (f32, "NHWC", None)),
               ("bf16 NCHW in", (bf, "NCHW", None)), ("bf16 NHWC in", (bf, "NHWC", None)),
               ("bf16 NHWC in, bf16 out", (bf, "NHWC", bf))]
    built = [(name, compile_(core, core.read_model(a.model), a.batch, c, a.precision, tensor=t))
             for name, t in formats]
    interleaved(built, a.rounds, a.batch)


if __name__ == "__main__":
    main()
