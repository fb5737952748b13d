//! ONNX export: the graph of a folded UNet, walked from the model's layer table.

use std::collections::HashSet;
use std::path::Path;

use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor};
use prost::Message;
use tract_onnx::pb;

use super::{
    parse, quant, Metadata, OnnxModel, Precision, IR_VERSION, KEY_CALIBRATION, KEY_CONFIG,
    KEY_PRECISION, KEY_PSNR, KEY_TRAINING, OPSET,
};
use crate::model::folded::{FoldedUNet, LayerKind};
use crate::model::{kernel_head, Head, ModelConfig, Pyramid};

fn attr_ints(name: &str, v: &[i64]) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Ints as i32,
        ints: v.to_vec(),
        ..Default::default()
    }
}

fn attr_int(name: &str, v: i64) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Int as i32,
        i: v,
        ..Default::default()
    }
}

fn node(op: &str, name: &str, inputs: &[&str], output: &str) -> pb::NodeProto {
    pb::NodeProto {
        op_type: op.into(),
        name: name.into(),
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: vec![output.into()],
        ..Default::default()
    }
}

/// A 2×2 window at stride 2 (MaxPool, the stem's Conv, ConvTranspose): the one op shape that
/// moves between levels.
fn node_2x2_s2(op: &str, name: &str, inputs: &[&str], output: &str) -> pb::NodeProto {
    let mut n = node(op, name, inputs, output);
    n.attribute.push(attr_ints("kernel_shape", &[2, 2]));
    n.attribute.push(attr_ints("strides", &[2, 2]));
    n
}

fn dim(d: Result<i64, &str>) -> pb::tensor_shape_proto::Dimension {
    use pb::tensor_shape_proto::dimension::Value;
    pb::tensor_shape_proto::Dimension {
        value: Some(match d {
            Ok(v) => Value::DimValue(v),
            Err(p) => Value::DimParam(p.into()),
        }),
        ..Default::default()
    }
}

/// A 3×3 Conv padded by 1 (output named as the node), as every UNet conv is exported.
fn conv3x3(name: &str, inputs: &[&str]) -> pb::NodeProto {
    let mut n = node("Conv", name, inputs, name);
    n.attribute.push(attr_ints("kernel_shape", &[3, 3]));
    n.attribute.push(attr_ints("pads", &[1, 1, 1, 1]));
    n
}

/// [`value_info`] of a tensor at `h / 2^times × w / 2^times` (its own symbolic sizes).
fn level_value_info(name: &str, channels: usize, times: usize, nhwc: bool) -> pb::ValueInfoProto {
    let mut v = value_info(name, channels);
    if let Some(pb::type_proto::Value::TensorType(t)) =
        v.r#type.as_mut().and_then(|t| t.value.as_mut())
    {
        if let Some(shape) = t.shape.as_mut() {
            if times > 0 {
                shape.dim[2] = dim(Err(&format!("H_{times}")));
                shape.dim[3] = dim(Err(&format!("W_{times}")));
            }
            if nhwc {
                shape.dim[1..].rotate_left(1);
            }
        }
    }
    v
}

fn value_info(name: &str, channels: usize) -> pb::ValueInfoProto {
    pb::ValueInfoProto {
        name: name.into(),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: pb::tensor_proto::DataType::Float as i32,
                shape: Some(pb::TensorShapeProto {
                    dim: vec![
                        dim(Err("N")),
                        dim(Ok(channels as i64)),
                        dim(Err("H")),
                        dim(Err("W")),
                    ],
                }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

fn initializer(name: &str, t: &Tensor, precision: Precision) -> Result<pb::TensorProto> {
    let values: Vec<f32> = t.flatten_all()?.to_dtype(DType::F32)?.to_vec1()?;
    let (data_type, raw_data) = match precision {
        Precision::Fp32 | Precision::Int8 => (
            pb::tensor_proto::DataType::Float,
            values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ),
        Precision::Fp16 => (
            pb::tensor_proto::DataType::Float16,
            values
                .iter()
                .flat_map(|v| half::f16::from_f32(*v).to_le_bytes())
                .collect(),
        ),
    };
    Ok(pb::TensorProto {
        name: name.into(),
        dims: t.dims().iter().map(|&d| d as i64).collect(),
        data_type: data_type as i32,
        raw_data,
        ..Default::default()
    })
}

/// QuantizeLinear → DequantizeLinear of `input` over [lo, hi] (uint8), with its scale and zero
/// point initializers named after `key`; returns the dequantized tensor's name.
fn qdq_nodes(
    key: &str,
    input: &str,
    lo: f32,
    hi: f32,
    inits: &mut Vec<pb::TensorProto>,
    nodes: &mut Vec<pb::NodeProto>,
) -> String {
    let (scale, zp) = quant::act_qparams(lo, hi);
    let (sn, zn) = (format!("{key}.x_scale"), format!("{key}.x_zero_point"));
    inits.push(scalar_init(
        &sn,
        pb::tensor_proto::DataType::Float,
        scale.to_le_bytes().to_vec(),
    ));
    inits.push(scalar_init(
        &zn,
        pb::tensor_proto::DataType::Uint8,
        vec![zp],
    ));
    let (q, dq) = (format!("{key}.x_q"), format!("{key}.x_dq"));
    nodes.push(node("QuantizeLinear", &q, &[input, &sn, &zn], &q));
    nodes.push(node("DequantizeLinear", &dq, &[&q, &sn, &zn], &dq));
    dq
}

/// A scalar initializer of `data_type` from its little-endian bytes.
fn scalar_init(name: &str, data_type: pb::tensor_proto::DataType, raw: Vec<u8>) -> pb::TensorProto {
    pb::TensorProto {
        name: name.into(),
        dims: vec![],
        data_type: data_type as i32,
        raw_data: raw,
        ..Default::default()
    }
}

/// `{name}.weight` as int8 per output channel (on `axis`: 0 for a Conv's weights, 1 for a
/// ConvTranspose's) with its scales and zero points, and the DequantizeLinear node that makes
/// `{name}.weight_dq` (float) from them.
fn int8_weight(
    name: &str,
    w: &Tensor,
    bits: u8,
    axis: usize,
    inits: &mut Vec<pb::TensorProto>,
    nodes: &mut Vec<pb::NodeProto>,
) -> Result<()> {
    use pb::tensor_proto::DataType;
    let co = w.dim(axis)?;
    let values: Vec<f32> = w.flatten_all()?.to_dtype(DType::F32)?.to_vec1()?;
    let (q, scales) = quant::quantize_weights_on(&values, w.dims(), axis, bits);
    let (wn, sn, zn) = (
        format!("{name}.weight"),
        format!("{name}.weight_scale"),
        format!("{name}.weight_zero_point"),
    );
    inits.push(pb::TensorProto {
        name: wn.clone(),
        dims: w.dims().iter().map(|&d| d as i64).collect(),
        data_type: DataType::Int8 as i32,
        raw_data: q.iter().map(|&v| v as u8).collect(),
        ..Default::default()
    });
    inits.push(pb::TensorProto {
        name: sn.clone(),
        dims: vec![co as i64],
        data_type: DataType::Float as i32,
        raw_data: scales.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ..Default::default()
    });
    inits.push(pb::TensorProto {
        name: zn.clone(),
        dims: vec![co as i64],
        data_type: DataType::Int8 as i32,
        raw_data: vec![0; co],
        ..Default::default()
    });
    let dq = format!("{name}.weight_dq");
    let mut n = node("DequantizeLinear", &dq, &[&wn, &sn, &zn], &dq);
    n.attribute.push(attr_int("axis", axis as i64));
    nodes.push(n);
    Ok(())
}

fn const_node(
    name: &str,
    data_type: pb::tensor_proto::DataType,
    dims: &[i64],
    raw: Vec<u8>,
) -> pb::NodeProto {
    let mut n = node("Constant", name, &[], name);
    n.attribute.push(pb::AttributeProto {
        name: "value".into(),
        r#type: pb::attribute_proto::AttributeType::Tensor as i32,
        t: Some(pb::TensorProto {
            name: name.into(),
            dims: dims.to_vec(),
            data_type: data_type as i32,
            raw_data: raw,
            ..Default::default()
        }),
        ..Default::default()
    });
    n
}

fn const_i64(name: &str, v: &[i64]) -> pb::NodeProto {
    let raw = v.iter().flat_map(|x| x.to_le_bytes()).collect();
    const_node(
        name,
        pb::tensor_proto::DataType::Int64,
        &[v.len() as i64],
        raw,
    )
}

fn const_f32(name: &str, v: &[f32], dims: &[i64]) -> pb::NodeProto {
    let raw = v.iter().flat_map(|x| x.to_le_bytes()).collect();
    const_node(name, pb::tensor_proto::DataType::Float, dims, raw)
}

/// The kernel head (see `model::kernel_head`) after the logits `logits` (float32), making
/// `output`: the rgb channels of `input`, back to linear (`Exp`, `Sub 1`), edge-padded by the
/// kernel's reach; the softmax of the logits over the taps written out (`ReduceMax`, `Sub`,
/// `Exp`, `ReduceSum`, `Div`); per tap one `Slice` of the padded rgb (the shifted copy) times
/// that tap's weight plane, the products added by one `Sum`; then `Log(1 + s)`. Two scales
/// add the tent-blurred copy (`Pad` edge by 1, a depthwise 3×3 `Conv` with the 1-2-1 tent),
/// padded by its own reach, whose slices take the weight planes after the first k².
///
/// Why this form: the written-out softmax and the slices ran the head at about half the cost
/// of ONNX `Softmax` with one-hot filter Convs in onnxruntime and a tenth in tract (measured
/// in docs/runtimes.md, "Export"). Always float32 (fp16 files cast the logits back first):
/// the exp of demodulated radiance reaches 2.6e4, near float16's limit. The constants are
/// `Constant` nodes, so the graph check compares their values too.
/// The kernel head's logits as the graph has them: the 1×1 head's one output, or (the
/// in-memory OpenVINO graph of a pooled pyramid, see [`Layout::SplitSkipConcat`]) each scale's
/// logits already at its resolution and the blend logits, made by separate 1×1 Convs.
enum HeadLogits<'a> {
    One(&'a str),
    Blocks { scales: Vec<String>, blend: String },
}

fn kernel_head_nodes(
    cfg: &ModelConfig,
    logits: HeadLogits,
    detail_logit: Option<&str>,
    nodes: &mut Vec<pb::NodeProto>,
) {
    let rgb0 = cfg.radiance_channels()[0] as i64;
    let log = kernel_head::log_space(cfg.transform);
    nodes.push(const_i64("kernel.rgb_start", &[rgb0]));
    nodes.push(const_i64("kernel.rgb_end", &[rgb0 + 3]));
    nodes.push(const_i64("kernel.axis1", &[1]));
    let slice = [
        "input",
        "kernel.rgb_start",
        "kernel.rgb_end",
        "kernel.axis1",
    ];
    nodes.push(node("Slice", "kernel.rgb", &slice, "kernel.rgb"));
    let lin = if log {
        nodes.push(node("Exp", "kernel.exp", &["kernel.rgb"], "kernel.exp"));
        nodes.push(const_f32("kernel.one", &[1.0], &[]));
        nodes.push(node(
            "Sub",
            "kernel.lin",
            &["kernel.exp", "kernel.one"],
            "kernel.lin",
        ));
        "kernel.lin"
    } else {
        "kernel.rgb"
    };
    let logits = match logits {
        HeadLogits::One(l) if cfg.kernel_pyramid == Pyramid::Atrous => l,
        _ if cfg.albedo_detail => {
            // the albedo beside the frame: one filter, six channels (`model::detail`)
            let a0 = crate::model::detail::albedo_channel(cfg) as i64;
            slice_channels("detail.albedo_in", "input", a0, a0 + 3, nodes);
            nodes.push(node(
                "Relu",
                "detail.albedo",
                &["detail.albedo_in"],
                "detail.albedo",
            ));
            let mut n = node(
                "Concat",
                "kernel.lin6",
                &[lin, "detail.albedo"],
                "kernel.lin6",
            );
            n.attribute.push(attr_int("axis", 1));
            nodes.push(n);
            let logit = detail_logit.expect("an albedo-detail head has its logit");
            return kernel_pooled_nodes(cfg, logits, "kernel.lin6", log, Some(logit), nodes);
        }
        _ => return kernel_pooled_nodes(cfg, logits, lin, log, None, nodes),
    };
    // one edge-padded source per scale: the frame, then the levels of its tent pyramid (a
    // depthwise 3×3 Conv whose taps are `step` px apart, on the source edge-padded by `step`)
    let mut padded = vec![];
    let mut src = lin.to_string();
    for sc in 0..cfg.kernel_scales {
        if sc > 0 {
            let name = format!("kernel.tent{sc}");
            let inp = format!("{name}.in");
            let step = kernel_head::tent_step(sc) as i64;
            edge_pad_node(&inp, &format!("{inp}.pads"), &src, step, nodes);
            let t = [0.25f32, 0.5, 0.25];
            let w: Vec<f32> = (0..3)
                .flat_map(|_| (0..9).map(move |i| t[i / 3] * t[i % 3]))
                .collect();
            nodes.push(const_f32(&format!("{name}.w"), &w, &[3, 1, 3, 3]));
            let mut n = node(
                "Conv",
                &name,
                &[&format!("{name}.in"), &format!("{name}.w")],
                &name,
            );
            n.attribute.push(attr_int("group", 3));
            n.attribute.push(attr_ints("kernel_shape", &[3, 3]));
            if step > 1 {
                n.attribute.push(attr_ints("dilations", &[step, step]));
            }
            nodes.push(n);
            src = name;
        }
        let rs = kernel_head::reach_of(cfg, sc) as i64;
        // (scale 0 keeps the names of the files exported before two scales existed, so that
        // those files still pass the graph check)
        let (name, pads) = if sc == 0 {
            ("kernel.padded".to_string(), "kernel.pads".to_string())
        } else {
            (
                format!("kernel.padded{sc}"),
                format!("kernel.padded{sc}.pads"),
            )
        };
        edge_pad_node(&name, &pads, &src, rs, nodes);
        padded.push((name, rs));
    }
    // softmax over the taps (axis 1)
    softmax_nodes("kernel", "kernel.weights", logits, nodes);
    nodes.push(const_i64("kernel.axes23", &[2, 3]));
    let mut prods = vec![];
    let taps = kernel_head::all_taps(cfg.kernel_size, cfg.kernel_dilation, cfg.kernel_scales);
    for (j, (sc, dy, dx)) in taps.into_iter().enumerate() {
        let (src, r) = (&padded[sc].0, padded[sc].1);
        let t = format!("kernel.t{j}");
        prods.push(tap_product(
            &t,
            src,
            r,
            (dy, dx),
            "kernel.weights",
            j,
            nodes,
        ));
    }
    sum_to_output(&prods, log, nodes);
}

/// One tap of a kernel: the shifted copy (rows `dy + r ..`, columns `dx + r ..` of `src`, padded
/// by `r`; each end counts from the far edge) times plane `j` of `weights`, named `{t}.prod`.
fn tap_product(
    t: &str,
    src: &str,
    r: i64,
    (dy, dx): (isize, isize),
    weights: &str,
    j: usize,
    nodes: &mut Vec<pb::NodeProto>,
) -> String {
    let (oy, ox) = (dy as i64 + r, dx as i64 + r);
    let end = |o: i64| if o == 2 * r { i64::MAX } else { o - 2 * r };
    let (st, en) = (format!("{t}.start"), format!("{t}.end"));
    nodes.push(const_i64(&st, &[oy, ox]));
    nodes.push(const_i64(&en, &[end(oy), end(ox)]));
    let shift = format!("{t}.shift");
    nodes.push(node(
        "Slice",
        &shift,
        &[src, &st, &en, "kernel.axes23"],
        &shift,
    ));
    let (ws, we) = (format!("{t}.w_start"), format!("{t}.w_end"));
    nodes.push(const_i64(&ws, &[j as i64]));
    nodes.push(const_i64(&we, &[j as i64 + 1]));
    let wt = format!("{t}.weight");
    nodes.push(node(
        "Slice",
        &wt,
        &[weights, &ws, &we, "kernel.axis1"],
        &wt,
    ));
    let prod = format!("{t}.prod");
    nodes.push(node("Mul", &prod, &[&shift, &wt], &prod));
    prod
}

/// The head's terms added by one `Sum` into `output` (`kernel.sum`, then `Log(1 + s)` when
/// the output is log-transformed).
fn sum_to_output(terms: &[String], log: bool, nodes: &mut Vec<pb::NodeProto>) {
    let sum_out = if log { "kernel.sum" } else { "output" };
    let refs: Vec<&str> = terms.iter().map(|s| s.as_str()).collect();
    nodes.push(node("Sum", "kernel.sum", &refs, sum_out));
    if log {
        nodes.push(node(
            "Add",
            "kernel.sum_plus1",
            &["kernel.sum", "kernel.one"],
            "kernel.sum_plus1",
        ));
        nodes.push(node("Log", "kernel.log", &["kernel.sum_plus1"], "output"));
    }
}

fn attr_str(name: &str, v: &str) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::String as i32,
        s: v.as_bytes().to_vec(),
        ..Default::default()
    }
}

/// A recurrent model's blend (see `model::recurrent`) after the head: the head's `output` is
/// renamed `head.out`, and `output` becomes `s + σ(logit) · mask · (p − s)` in linear space
/// (`Exp`, `Sub 1` before, `Relu`, `Add 1`, `Log` after for a log-space transform), `p` and
/// the mask sliced from the input's last four channels. Always float32.
fn blend_nodes(cfg: &ModelConfig, logit: &str, nodes: &mut Vec<pb::NodeProto>) {
    for n in nodes.iter_mut() {
        for o in n.output.iter_mut().filter(|o| *o == "output") {
            *o = "head.out".into();
        }
    }
    let log = kernel_head::log_space(cfg.transform);
    let p0 = crate::model::recurrent::prev_channel(cfg) as i64;
    for (name, v) in [
        ("blend.c_axis", 1),
        ("blend.p0", p0),
        ("blend.p3", p0 + 3),
        ("blend.p4", p0 + 4),
    ] {
        nodes.push(const_i64(name, &[v]));
    }
    nodes.push(const_f32("blend.one", &[1.0], &[]));
    let ax = "blend.c_axis";
    nodes.push(node(
        "Slice",
        "blend.prev",
        &["input", "blend.p0", "blend.p3", ax],
        "blend.prev",
    ));
    nodes.push(node(
        "Slice",
        "blend.mask",
        &["input", "blend.p3", "blend.p4", ax],
        "blend.mask",
    ));
    let (s, p) = if log {
        for (src, name) in [("head.out", "blend.s"), ("blend.prev", "blend.p")] {
            let e = format!("{name}_exp");
            nodes.push(node("Exp", &e, &[src], &e));
            nodes.push(node("Sub", name, &[&e, "blend.one"], name));
        }
        ("blend.s", "blend.p")
    } else {
        ("head.out", "blend.prev")
    };
    nodes.push(node("Sigmoid", "blend.sig", &[logit], "blend.sig"));
    nodes.push(node(
        "Mul",
        "blend.a",
        &["blend.sig", "blend.mask"],
        "blend.a",
    ));
    nodes.push(node("Sub", "blend.d", &[p, s], "blend.d"));
    nodes.push(node("Mul", "blend.ad", &["blend.d", "blend.a"], "blend.ad"));
    let o = if log { "blend.o" } else { "output" };
    nodes.push(node("Add", o, &[s, "blend.ad"], o));
    if log {
        nodes.push(node("Relu", "blend.o_relu", &["blend.o"], "blend.o_relu"));
        nodes.push(node(
            "Add",
            "blend.o_plus1",
            &["blend.o_relu", "blend.one"],
            "blend.o_plus1",
        ));
        nodes.push(node("Log", "blend.log", &["blend.o_plus1"], "output"));
    }
}

/// `input` edge-padded by `r` on both spatial axes, as `name` (its pads constant `pads`).
fn edge_pad_node(name: &str, pads: &str, input: &str, r: i64, nodes: &mut Vec<pb::NodeProto>) {
    nodes.push(const_i64(pads, &[0, 0, r, r, 0, 0, r, r]));
    let mut n = node("Pad", name, &[input, pads], name);
    n.attribute.push(attr_str("mode", "edge"));
    nodes.push(n);
}

/// Channels `start..end` of `input` (axis 1) as `name`.
fn slice_channels(name: &str, input: &str, start: i64, end: i64, nodes: &mut Vec<pb::NodeProto>) {
    let (st, en) = (format!("{name}.start"), format!("{name}.end"));
    nodes.push(const_i64(&st, &[start]));
    nodes.push(const_i64(&en, &[end]));
    nodes.push(node(
        "Slice",
        name,
        &[input, &st, &en, "kernel.axis1"],
        name,
    ));
}

/// The softmax of `input` over axis 1, written out (`ReduceMax`, `Sub`, `Exp`, `ReduceSum`,
/// `Div`), as `name`; the steps named `{prefix}.max`, `.centred`, `.e`, `.esum`.
fn softmax_nodes(prefix: &str, name: &str, input: &str, nodes: &mut Vec<pb::NodeProto>) {
    let (mx, c, e, es) = (
        format!("{prefix}.max"),
        format!("{prefix}.centred"),
        format!("{prefix}.e"),
        format!("{prefix}.esum"),
    );
    let mut n = node("ReduceMax", &mx, &[input], &mx);
    n.attribute.push(attr_ints("axes", &[1]));
    n.attribute.push(attr_int("keepdims", 1));
    nodes.push(n);
    nodes.push(node("Sub", &c, &[input, &mx], &c));
    nodes.push(node("Exp", &e, &[&c], &e));
    let mut n = node("ReduceSum", &es, &[&e, "kernel.axis1"], &es);
    n.attribute.push(attr_int("keepdims", 1));
    nodes.push(n);
    nodes.push(node("Div", name, &[&e, &es], name));
}

/// `input` average-pooled by `f × f` (stride `f`) as `name`.
fn average_pool(name: &str, input: &str, f: i64, nodes: &mut Vec<pb::NodeProto>) {
    let mut n = node("AveragePool", name, &[input], name);
    n.attribute.push(attr_ints("kernel_shape", &[f, f]));
    n.attribute.push(attr_ints("strides", &[f, f]));
    nodes.push(n);
}

/// The pooled pyramid's head (`model::kernel_head`, [`Pyramid::Pooled`]) after the linear rgb
/// `lin`: per scale s the frame `AveragePool`ed by 2^s and edge-padded, its k² logits sliced
/// out and pooled alike, their softmax written out, one `Slice` + `Mul` per tap summed by a
/// `Sum`, then s bilinear doublings (`Resize`, `linear`, `half_pixel`: edge pixels repeated, as
/// `kernel_head::up2`); the scales blended by the softmax of the last S logits; `Log(1 + s)`.
fn kernel_pooled_nodes(
    cfg: &ModelConfig,
    logits: HeadLogits,
    lin: &str,
    log: bool,
    detail_logit: Option<&str>,
    nodes: &mut Vec<pb::NodeProto>,
) {
    let (k2, ns) = (
        (cfg.kernel_size * cfg.kernel_size) as i64,
        cfg.kernel_scales as i64,
    );
    let r = kernel_head::reach_of(cfg, 0) as i64;
    nodes.push(const_i64("kernel.axes23", &[2, 3]));
    nodes.push(const_f32("kernel.up_scales", &[1.0, 1.0, 2.0, 2.0], &[4]));
    let blend = match &logits {
        HeadLogits::One(l) => {
            slice_channels("kernel.blend_logits", l, ns * k2, ns * k2 + ns, nodes);
            "kernel.blend_logits".to_string()
        }
        HeadLogits::Blocks { blend, .. } => blend.clone(),
    };
    softmax_nodes("kernel.blend", "kernel.blend", &blend, nodes);
    let mut blended = vec![];
    for sc in 0..ns {
        let p = format!("kernel.s{sc}");
        let src = if sc == 0 {
            lin.to_string()
        } else {
            average_pool(&format!("{p}.frame"), lin, 1 << sc, nodes);
            format!("{p}.frame")
        };
        let padded = format!("{p}.padded");
        edge_pad_node(&padded, &format!("{padded}.pads"), &src, r, nodes);
        let l = match &logits {
            HeadLogits::One(all) => {
                let mut l = format!("{p}.logits");
                slice_channels(&l, all, sc * k2, (sc + 1) * k2, nodes);
                if sc > 0 {
                    average_pool(&format!("{l}_pooled"), &l, 1 << sc, nodes);
                    l = format!("{l}_pooled");
                }
                l
            }
            HeadLogits::Blocks { scales, .. } => scales[sc as usize].clone(),
        };
        let wts = format!("{p}.weights");
        softmax_nodes(&wts, &wts, &l, nodes);
        let mut prods = vec![];
        for (j, (dy, dx)) in kernel_head::taps(cfg.kernel_size, cfg.kernel_dilation)
            .into_iter()
            .enumerate()
        {
            let t = format!("{p}.t{j}");
            prods.push(tap_product(&t, &padded, r, (dy, dx), &wts, j, nodes));
        }
        let mut f = format!("{p}.filtered");
        let refs: Vec<&str> = prods.iter().map(|s| s.as_str()).collect();
        nodes.push(node("Sum", &f, &refs, &f));
        for u in 0..sc {
            let up = format!("{p}.up{u}");
            let mut n = node("Resize", &up, &[&f, "", "kernel.up_scales"], &up);
            n.attribute.push(attr_str("mode", "linear"));
            n.attribute
                .push(attr_str("coordinate_transformation_mode", "half_pixel"));
            nodes.push(n);
            f = up;
        }
        let b = format!("{p}.beta");
        slice_channels(&b, "kernel.blend", sc, sc + 1, nodes);
        let out = format!("{p}.blended");
        nodes.push(node("Mul", &out, &[&f, &b], &out));
        blended.push(out);
    }
    match detail_logit {
        Some(logit) => {
            let refs: Vec<&str> = blended.iter().map(|s| s.as_str()).collect();
            nodes.push(node("Sum", "kernel.sum6", &refs, "kernel.sum6"));
            detail_nodes(log, logit, nodes);
        }
        None => sum_to_output(&blended, log, nodes),
    }
}

/// The albedo detail (`model::detail`) after the pooled head's six-channel sum
/// `kernel.sum6` (the frame's three in linear radiance, then the albedo's):
/// `o = s · (1 + σ(logit) · ((a + ε) / (t + ε) − 1))`, `Log(1 + o)` when `log`, as `output`.
fn detail_nodes(log: bool, logit: &str, nodes: &mut Vec<pb::NodeProto>) {
    slice_channels("detail.s", "kernel.sum6", 0, 3, nodes);
    slice_channels("detail.t", "kernel.sum6", 3, 6, nodes);
    let eps = crate::model::detail::DETAIL_EPS;
    nodes.push(const_f32("detail.eps", &[eps], &[]));
    nodes.push(const_f32("detail.one", &[1.0], &[]));
    for (src, name) in [
        ("detail.albedo", "detail.a_eps"),
        ("detail.t", "detail.t_eps"),
    ] {
        nodes.push(node("Add", name, &[src, "detail.eps"], name));
    }
    nodes.push(node(
        "Div",
        "detail.r",
        &["detail.a_eps", "detail.t_eps"],
        "detail.r",
    ));
    nodes.push(node(
        "Sub",
        "detail.r1",
        &["detail.r", "detail.one"],
        "detail.r1",
    ));
    nodes.push(node("Sigmoid", "detail.g", &[logit], "detail.g"));
    nodes.push(node(
        "Mul",
        "detail.gr",
        &["detail.r1", "detail.g"],
        "detail.gr",
    ));
    nodes.push(node(
        "Add",
        "detail.m",
        &["detail.gr", "detail.one"],
        "detail.m",
    ));
    let o = if log { "detail.o" } else { "output" };
    nodes.push(node("Mul", o, &["detail.s", "detail.m"], o));
    if log {
        nodes.push(node(
            "Relu",
            "detail.o_relu",
            &["detail.o"],
            "detail.o_relu",
        ));
        nodes.push(node(
            "Add",
            "detail.o_plus1",
            &["detail.o_relu", "detail.one"],
            "detail.o_plus1",
        ));
        nodes.push(node("Log", "detail.log", &["detail.o_plus1"], "output"));
    }
}

/// The ONNX model of `model` in `meta.precision`.
pub fn build(model: &FoldedUNet, meta: &Metadata) -> Result<pb::ModelProto> {
    build_with(model, meta, Layout::Canonical)
}

/// How [`build_with`] lays a decoder conv out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// The graph `export-onnx` writes and the graph check expects: `Conv(Concat(up, skip))`.
    Canonical,
    /// The same sum without the Concat: `Conv_up(up) + Conv_skip(skip)`, the decoder conv's
    /// weights split along their input channels (bias on the first). Built only in memory,
    /// for OpenVINO, whose CPU plugin runs that Concat in its slow reference kernel; 3–7 %
    /// faster through lightspeed's whole OpenVINO path (measured in docs/runtimes.md,
    /// "Export"). Never written to a file: the graph check keeps one canonical graph per config.
    SplitSkipConcat,
    /// [`Layout::SplitSkipConcat`] without the pooled pyramid's filter: the graph ends at the
    /// head's logits (each scale's k² at its resolution, `head.s0` …, the blend's `head.blend`
    /// and a detail model's `head.detail`, float32), which the runtime turns into the output
    /// with `model::pooled_head::pooled_frame`. Built only in memory, for OpenVINO, whose
    /// kernels for the filter's Slice, Resize and reorders take 45–50 % of the model's time,
    /// and for tract and ONNX Runtime, on which the default's files ran 1.39–1.73× and
    /// 1.09–1.26× faster so (docs/runtimes.md, "The pooled head outside OpenVINO"). A kernel
    /// head with the pooled pyramid only, not a recurrent one.
    SplitHeadLogits,
}

/// The graph being built, one layer at a time: each [`LayerKind`] is one method, and the
/// precision enters in two places only — how a weight is stored ([`Graph::weight`]) and where
/// an int8 file quantizes an activation ([`Graph::quantize`]).
struct Graph<'a> {
    cfg: &'a ModelConfig,
    precision: Precision,
    calib: Option<&'a quant::Calibration>,
    table: &'a [crate::model::arch::Layer],
    nodes: Vec<pb::NodeProto>,
    inits: Vec<pb::TensorProto>,
    /// Tensors that are already the output of a QuantizeLinear → DequantizeLinear pair.
    quantized: HashSet<String>,
    /// A recurrent model's blend logit (N×1×H×W, float32), once the head made it.
    blend_logit: Option<String>,
    /// [`Layout::SplitHeadLogits`]: the graph ends at the head's logits.
    logits_out: bool,
    /// The graph's outputs other than `output`: (name, channels, times halved, NHWC), set by
    /// [`Layout::SplitHeadLogits`].
    logit_outputs: Vec<(String, usize, usize, bool)>,
}

impl Graph<'_> {
    /// 2×2 max-pool after encoder level `i`.
    fn pool(&mut self, layer: &crate::model::arch::Layer, input: &str) -> String {
        let i = layer.skip_then_pool.expect("pooled after an encoder level");
        let pool = format!("enc{i}.pool");
        self.nodes
            .push(node_2x2_s2("MaxPool", &pool, &[input], &pool));
        pool
    }

    /// A layer's weight as the precision stores it; the name the layer's node reads. int8:
    /// every convolution's weights quantized per output channel (a DequantizeLinear feeds
    /// the Conv or ConvTranspose; a transposed one's input is a quantized ReLU output, so the
    /// pair is the pattern OpenVINO runs in int8).
    fn weight(&mut self, layer: &crate::model::arch::Layer, w: &Tensor) -> Result<String> {
        let name = &layer.name;
        match self.calib {
            Some(c) => {
                let axis = usize::from(layer.kind.is_up());
                int8_weight(
                    name,
                    w,
                    c.weight_bits,
                    axis,
                    &mut self.inits,
                    &mut self.nodes,
                )?;
                Ok(format!("{name}.weight_dq"))
            }
            None => {
                let wn = format!("{name}.weight");
                self.inits.push(initializer(&wn, w, self.precision)?);
                Ok(wn)
            }
        }
    }

    /// int8: `input` through QuantizeLinear → DequantizeLinear with the calibrated range of
    /// `key` (once: a tensor quantized where it was made is returned as it is). Float files:
    /// `input` itself.
    fn quantize(&mut self, key: &str, input: String) -> Result<String> {
        let Some(c) = self.calib else {
            return Ok(input);
        };
        if self.quantized.contains(&input) {
            return Ok(input);
        }
        let &(lo, hi) = c
            .ranges
            .get(key)
            .with_context(|| format!("the calibration has no range for {key}"))?;
        let dq = qdq_nodes(key, &input, lo, hi, &mut self.inits, &mut self.nodes);
        self.quantized.insert(dq.clone());
        Ok(dq)
    }

    /// Conv 3×3 → ReLU, on the concatenation [up, skip] in a decoder; int8: the ReLU's output
    /// quantized too, so that each Conv is DQ → Conv → Relu → Q, the unit ONNX Runtime fuses
    /// into one QLinearConv.
    fn conv3x3(
        &mut self,
        layer: &crate::model::arch::Layer,
        wn: &str,
        bn: &str,
        cur: String,
        skip: Option<String>,
    ) -> Result<String> {
        let name = &layer.name;
        let input = if let (Some(i), Some(skip)) = (layer.cat_skip, &skip) {
            let cat = format!("dec{i}.cat");
            let mut n = node("Concat", &cat, &[&cur, skip], &cat);
            n.attribute.push(attr_int("axis", 1));
            self.nodes.push(n);
            cat
        } else {
            cur
        };
        let input = self.quantize(name, input)?;
        self.nodes.push(conv3x3(name, &[&input, wn, bn]));
        let relu = format!("{name}.relu");
        self.nodes.push(node("Relu", &relu, &[name], &relu));
        self.quantize(&format!("{name}.out"), relu)
    }

    /// A decoder's Conv 3×3 → ReLU as two Convs (on `up` and on `skip`, the weights split
    /// along input channels) and an Add, instead of a Concat: the same sums (float files, for
    /// OpenVINO; see [`Layout`]).
    fn conv3x3_split(
        &mut self,
        layer: &crate::model::arch::Layer,
        w: &Tensor,
        bn: &str,
        cur: &str,
        skip: Option<String>,
    ) -> Result<String> {
        let name = &layer.name;
        let skip = skip.as_deref().context("a decoder conv without its skip")?;
        let i = layer.cat_skip.expect("split only where there is a skip");
        let c_skip = self
            .table
            .iter()
            .find(|l| l.skip_then_pool == Some(i))
            .map(|l| l.cout)
            .context("no encoder level for a skip")?;
        let c_up = layer.cin - c_skip;
        let mut parts = vec![];
        for (part, src, from, n) in [("up", cur, 0, c_up), ("skip", skip, c_up, c_skip)] {
            let pw = format!("{name}.weight_{part}");
            let t = w.narrow(1, from, n)?.contiguous()?;
            self.inits.push(initializer(&pw, &t, self.precision)?);
            let out = format!("{name}.{part}");
            let ins: Vec<&str> = if part == "up" {
                vec![src, &pw, bn]
            } else {
                vec![src, &pw]
            };
            self.nodes.push(conv3x3(&out, &ins));
            parts.push(out);
        }
        self.nodes
            .push(node("Add", name, &[&parts[0], &parts[1]], name));
        let relu = format!("{name}.relu");
        self.nodes.push(node("Relu", &relu, &[name], &relu));
        Ok(relu)
    }

    /// ConvTranspose 2×2, stride 2.
    fn up2x2(&mut self, name: &str, wn: &str, bn: &str, cur: &str) -> String {
        self.nodes
            .push(node_2x2_s2("ConvTranspose", name, &[cur, wn, bn], name));
        name.to_string()
    }

    /// The stem: Conv 2×2, stride 2, no activation; int8: its input (the features) quantized
    /// as a 3×3 conv's is.
    fn stem(&mut self, name: &str, wn: &str, bn: &str, cur: String) -> Result<String> {
        let input = self.quantize(name, cur)?;
        self.nodes
            .push(node_2x2_s2("Conv", name, &[&input, wn, bn], name));
        Ok(name.to_string())
    }

    /// The head: the output (direct head) or the kernel head's logits and its filter; a 1×1
    /// Conv, or for a stem model a ConvTranspose 2×2 stride 2 (float, its input not quantized
    /// again, as a decoder's); fp16 files cast back to float32 here.
    fn head(
        &mut self,
        layer: &crate::model::arch::Layer,
        wn: &str,
        bn: &str,
        cur: String,
    ) -> Result<String> {
        let name = &layer.name;
        let (cfg, p) = (self.cfg, self.precision);
        let f32_out = match cfg.head {
            Head::Direct => "output",
            Head::Kernel if cfg.recurrent || cfg.albedo_detail => "head.logits_all",
            Head::Kernel => "head.logits",
        };
        let out = match (cfg.head, p) {
            (_, Precision::Fp32 | Precision::Int8) => f32_out,
            (Head::Direct, Precision::Fp16) => "output_f16",
            (Head::Kernel, Precision::Fp16) => "head.logits_f16",
        };
        let n = if layer.kind == LayerKind::HeadUp2x2 {
            node_2x2_s2("ConvTranspose", "head", &[&cur, wn, bn], out)
        } else {
            let input = self.quantize(name, cur)?;
            let mut n = node("Conv", "head", &[&input, wn, bn], out);
            n.attribute.push(attr_ints("kernel_shape", &[1, 1]));
            n
        };
        self.nodes.push(n);
        if p == Precision::Fp16 {
            let mut n = node("Cast", "cast_out", &[out], f32_out);
            n.attribute
                .push(attr_int("to", pb::tensor_proto::DataType::Float as i64));
            self.nodes.push(n);
        }
        if cfg.head == Head::Kernel {
            let logits = if cfg.recurrent || cfg.albedo_detail {
                // the last channel is the blend's (or the detail's) logit, the others the
                // kernel head's
                let l = cfg.head_channels() as i64 - 1;
                self.nodes.push(const_i64("blend.axis1", &[1]));
                self.nodes.push(const_i64("blend.l0", &[0]));
                self.nodes.push(const_i64("blend.l", &[l]));
                self.nodes.push(const_i64("blend.l1", &[l + 1]));
                let ax = "blend.axis1";
                self.nodes.push(node(
                    "Slice",
                    "head.logits",
                    &[f32_out, "blend.l0", "blend.l", ax],
                    "head.logits",
                ));
                self.nodes.push(node(
                    "Slice",
                    "blend.logit",
                    &[f32_out, "blend.l", "blend.l1", ax],
                    "blend.logit",
                ));
                "head.logits"
            } else {
                f32_out
            };
            let detail = cfg.albedo_detail.then_some("blend.logit");
            if cfg.recurrent {
                self.blend_logit = Some("blend.logit".into());
            }
            kernel_head_nodes(cfg, HeadLogits::One(logits), detail, &mut self.nodes);
        }
        Ok(f32_out.to_string())
    }

    /// The pooled pyramid's 1×1 head as separate Convs (graphs built in memory for the
    /// runtimes only, see [`Layout::SplitSkipConcat`]; int8 ones too, its input quantized as
    /// the file's is): scale 0's and the blend's logits at full resolution,
    /// scale s's on the head's input average-pooled by 2^s — the same numbers, since a 1×1
    /// convolution commutes with average pooling — so no channel of the logits is split
    /// (OpenVINO's CPU plugin splits channels of a convolution's output in its slow reference
    /// kernel: 1.2–2.0 of 5.1–5.3 ms per frame of a depth-3 width-16 model, docs/runtimes.md).
    fn head_pooled_split(
        &mut self,
        layer: &crate::model::arch::Layer,
        w: &Tensor,
        b: &Tensor,
        cur: String,
    ) -> Result<String> {
        let (cfg, p) = (self.cfg, self.precision);
        let name = &layer.name;
        let (k2, ns) = (cfg.kernel_size * cfg.kernel_size, cfg.kernel_scales);
        // a stem model's head is a 2x2 transposed convolution from level 1: its full-resolution
        // parts stay transposed convolutions (float, as a decoder's), and scale s >= 1's
        // logits, averaged over 2^s x 2^s pixels, are a 1x1 convolution with the weights
        // averaged over the 4 taps, on the input average-pooled by 2^(s-1)
        let up = layer.kind == LayerKind::HeadUp2x2;
        // and where the graph ends at the logits, its full-resolution parts end before their
        // depth-to-space: a 1x1 Conv to 4x the channels at level 1 (channel c*4 + ky*2 + kx),
        // which lightspeed's head rearranges (`model::pooled_head::pooled_batch`); OpenVINO
        // runs those ConvTransposes, 9, 4 and 1 channels wide, in f32 with reorders beside
        // them, and the graph as a whole 1.24x faster without them (bf16, batch 32;
        // docs/experiments.md, "A stem")
        let sub_pixel = up && self.logits_out;
        let cur = if up { cur } else { self.quantize(name, cur)? };
        let conv = |g: &mut Self,
                    part: &str,
                    input: &str,
                    from: usize,
                    n: usize,
                    transposed: bool|
         -> Result<String> {
            let (wn, bn) = (
                format!("{name}.weight_{part}"),
                format!("{name}.bias_{part}"),
            );
            let wp = match (up, transposed) {
                (false, _) => w.narrow(0, from, n)?.contiguous()?,
                // [ci, n, 2, 2] -> [n, 2, 2, ci] -> [4n, ci, 1, 1]: row c*4 + ky*2 + kx
                (true, true) if sub_pixel => {
                    let ci = w.dim(0)?;
                    w.narrow(1, from, n)?
                        .permute((1, 2, 3, 0))?
                        .reshape((4 * n, ci, 1, 1))?
                        .contiguous()?
                }
                (true, true) => w.narrow(1, from, n)?.contiguous()?,
                // [ci, n, 2, 2] -> mean over the taps -> [n, ci, 1, 1]
                (true, false) => {
                    let ci = w.dim(0)?;
                    w.narrow(1, from, n)?
                        .mean_keepdim(3)?
                        .mean_keepdim(2)?
                        .reshape((ci, n))?
                        .t()?
                        .reshape((n, ci, 1, 1))?
                        .contiguous()?
                }
            };
            // int8: quantized per output channel, so each part's weights are the file's; a
            // stem model's parts are made from its transposed head's weights (averaged over
            // the taps, or one row per sub-pixel) and get their own scales, one per row
            let conv_node = !transposed || sub_pixel;
            let wn = match g.calib {
                Some(c) => {
                    let q = format!("{name}_{part}");
                    let axis = usize::from(!conv_node);
                    int8_weight(&q, &wp, c.weight_bits, axis, &mut g.inits, &mut g.nodes)?;
                    format!("{q}.weight_dq")
                }
                None => {
                    g.inits.push(initializer(&wn, &wp, p)?);
                    wn
                }
            };
            let bias = b.narrow(0, from, n)?.contiguous()?;
            let bias = if transposed && sub_pixel {
                // each channel's bias on its four sub-pixel rows
                bias.unsqueeze(1)?.repeat((1, 4))?.flatten_all()?
            } else {
                bias
            };
            g.inits.push(initializer(&bn, &bias, p)?);
            let out = format!("{name}.{part}");
            let mut c = if transposed && !sub_pixel {
                node_2x2_s2("ConvTranspose", &out, &[input, &wn, &bn], &out)
            } else {
                node("Conv", &out, &[input, &wn, &bn], &out)
            };
            if !transposed || sub_pixel {
                c.attribute.push(attr_ints("kernel_shape", &[1, 1]));
            }
            g.nodes.push(c);
            let out = if p == Precision::Fp16 {
                let f = format!("{out}_f32");
                let mut n = node("Cast", &f, &[&out], &f);
                n.attribute
                    .push(attr_int("to", pb::tensor_proto::DataType::Float as i64));
                g.nodes.push(n);
                f
            } else {
                out
            };
            // sub-pixel parts, and where the graph ends at the logits those of 16 channels or
            // more, leave in NHWC, the layout OpenVINO's Conv makes: its reorder of such an f32
            // output back to NCHW is a generic kernel (`pooled_head::leaves_nhwc`)
            let nhwc = (transposed && sub_pixel)
                || (g.logits_out && crate::model::pooled_head::leaves_nhwc(n));
            if !nhwc {
                return Ok(out);
            }
            let t = format!("{out}_nhwc");
            let mut n = node("Transpose", &t, &[&out], &t);
            n.attribute.push(attr_ints("perm", &[0, 2, 3, 1]));
            g.nodes.push(n);
            Ok(t)
        };
        let mut scales = vec![conv(self, "s0", &cur, 0, k2, up)?];
        for sc in 1..ns {
            // the input's own halvings to scale sc's resolution
            let f = 1 << (sc - usize::from(up));
            let pooled = if f == 1 {
                cur.clone()
            } else {
                let pooled = format!("{name}.in_pooled{sc}");
                average_pool(&pooled, &cur, f as i64, &mut self.nodes);
                pooled
            };
            scales.push(conv(self, &format!("s{sc}"), &pooled, sc * k2, k2, false)?);
        }
        let blend = conv(self, "blend", &cur, ns * k2, ns, up)?;
        if cfg.recurrent {
            self.blend_logit = Some(conv(self, "recurrent", &cur, ns * k2 + ns, 1, up)?);
        }
        let detail = if cfg.albedo_detail {
            Some(conv(self, "detail", &cur, ns * k2 + ns, 1, up)?)
        } else {
            None
        };
        if self.logits_out {
            // (a stem model's full-resolution parts: 4x the channels at half the resolution,
            // NHWC)
            let nhwc = crate::model::pooled_head::leaves_nhwc;
            let full = |l: String, c: usize| match sub_pixel {
                true => (l, 4 * c, 1, true),
                false => (l, c, 0, nhwc(c)),
            };
            let mut outs: Vec<(String, usize, usize, bool)> = scales
                .into_iter()
                .enumerate()
                .map(|(sc, l)| match sc {
                    0 => full(l, k2),
                    _ => (l, k2, sc, nhwc(k2)),
                })
                .collect();
            outs.push(full(blend, ns));
            outs.extend(detail.map(|d| full(d, 1)));
            self.logit_outputs = outs;
            return Ok(String::new());
        }
        let blocks = HeadLogits::Blocks { scales, blend };
        kernel_head_nodes(cfg, blocks, detail.as_deref(), &mut self.nodes);
        Ok("output".into())
    }
}

/// [`build`] with a choice of decoder layout (see [`Layout`]).
pub fn build_with(model: &FoldedUNet, meta: &Metadata, layout: Layout) -> Result<pb::ModelProto> {
    let cfg = &model.config;
    let p = meta.precision;
    let calib = match (p, &meta.calibration) {
        (Precision::Int8, Some(c)) => Some(c),
        (Precision::Int8, None) => anyhow::bail!("an int8 export needs a calibration"),
        _ => None,
    };
    let table = crate::model::arch::layers(cfg);
    let mut g = Graph {
        cfg,
        precision: p,
        calib,
        table: &table,
        nodes: vec![],
        inits: vec![],
        quantized: HashSet::new(),
        blend_logit: None,
        logits_out: layout == Layout::SplitHeadLogits,
        logit_outputs: vec![],
    };
    if layout == Layout::SplitHeadLogits
        && (cfg.head != Head::Kernel || cfg.kernel_pyramid != Pyramid::Pooled || cfg.recurrent)
    {
        anyhow::bail!("a graph that ends at the logits is a pooled kernel head's, not recurrent");
    }
    let mut cur = "input".to_string();
    if p == Precision::Fp16 {
        let mut n = node("Cast", "cast_in", &["input"], "input_f16");
        n.attribute
            .push(attr_int("to", pb::tensor_proto::DataType::Float16 as i64));
        g.nodes.push(n);
        cur = "input_f16".into();
    }
    crate::model::arch::walk(&table, cur, |step| -> Result<String> {
        let (layer, cur, skip) = match step {
            crate::model::arch::Step::Pool { layer, input } => return Ok(g.pool(layer, &input)),
            crate::model::arch::Step::Layer {
                layer, input, skip, ..
            } => (layer, input, skip),
        };
        let (w, b) = &model.params[&layer.name];
        // the split layout's decoder convs get their weights in two parts (float files only:
        // an int8 file keeps the canonical graph)
        let split = layout != Layout::Canonical
            && layer.kind == LayerKind::Conv3x3Relu
            && layer.cat_skip.is_some()
            && calib.is_none();
        // and the pooled pyramid's head its weights in one part per scale and the blend
        let head_split = layout != Layout::Canonical
            && layer.kind.is_head()
            && cfg.head == Head::Kernel
            && cfg.kernel_pyramid == Pyramid::Pooled;
        if head_split {
            return g.head_pooled_split(layer, w, b, cur);
        }
        let wn = if split {
            String::new()
        } else {
            g.weight(layer, w)?
        };
        let bn = format!("{}.bias", layer.name);
        g.inits.push(initializer(&bn, b, p)?);
        match layer.kind {
            LayerKind::Conv3x3Relu if split => g.conv3x3_split(layer, w, &bn, &cur, skip),
            LayerKind::Conv3x3Relu => g.conv3x3(layer, &wn, &bn, cur, skip),
            LayerKind::Up2x2 => Ok(g.up2x2(&layer.name, &wn, &bn, &cur)),
            LayerKind::Head | LayerKind::HeadUp2x2 => g.head(layer, &wn, &bn, cur),
            LayerKind::Stem2x2 => g.stem(&layer.name, &wn, &bn, cur),
        }
    })?;
    let Graph {
        mut nodes,
        inits,
        blend_logit,
        logit_outputs,
        ..
    } = g;
    let output = if logit_outputs.is_empty() {
        vec![value_info("output", 3)]
    } else {
        logit_outputs
            .iter()
            .map(|(name, c, sc, nhwc)| level_value_info(name, *c, *sc, *nhwc))
            .collect()
    };
    if let Some(logit) = blend_logit {
        blend_nodes(cfg, &logit, &mut nodes);
    }
    let kv = |k: &str, v: String| pb::StringStringEntryProto {
        key: k.into(),
        value: v,
    };
    let mut props = vec![
        kv(KEY_CONFIG, serde_json::to_string(cfg)?),
        kv(KEY_PRECISION, p.name().into()),
        kv("lightspeed.features", cfg.features.to_string()),
        kv(
            "lightspeed.transform",
            serde_json::to_value(cfg.transform)?
                .as_str()
                .unwrap_or_default()
                .into(),
        ),
        kv("lightspeed.depth", cfg.depth.to_string()),
        kv("lightspeed.width", cfg.width.to_string()),
        kv(KEY_TRAINING, meta.training_data.clone()),
    ];
    if !cfg.widths.is_empty() {
        props.push(kv("lightspeed.widths", cfg.widths_label()));
    }
    if cfg.head == Head::Kernel {
        props.push(kv("lightspeed.head", cfg.head_label()));
    }
    if let Some(psnr) = meta.test_psnr_db {
        props.push(kv(KEY_PSNR, format!("{psnr:.3}")));
    }
    if let Some(c) = calib {
        props.push(kv(KEY_CALIBRATION, serde_json::to_string(c)?));
    }
    Ok(pb::ModelProto {
        ir_version: IR_VERSION,
        opset_import: vec![pb::OperatorSetIdProto {
            domain: String::new(),
            version: OPSET,
        }],
        producer_name: "lightspeed".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        doc_string: format!(
            "lightspeed UNet denoiser (depth {}, {}, {}); input: features after the '{}' \
             transform; output: transformed radiance",
            cfg.depth,
            if cfg.widths.is_empty() {
                format!("width {}", cfg.width)
            } else {
                format!("widths {}", cfg.widths_label())
            },
            p.name(),
            serde_json::to_value(cfg.transform)?
                .as_str()
                .unwrap_or_default()
        ),
        graph: Some(pb::GraphProto {
            name: "lightspeed_unet".into(),
            node: nodes,
            initializer: inits,
            input: vec![value_info("input", cfg.in_channels())],
            output,
            ..Default::default()
        }),
        metadata_props: props,
        ..Default::default()
    })
}

/// Serialised ONNX bytes of `model` in `meta.precision`, read back into an [`OnnxModel`].
pub fn export(model: &FoldedUNet, meta: &Metadata) -> Result<OnnxModel> {
    let bytes = build(model, meta)?.encode_to_vec();
    parse(bytes, Path::new("<in memory>"))
}

/// Metadata of a training folder: its config, and from `report.json` / `train_config.json`
/// the training data summary and test PSNR when present.
pub fn training_metadata(dir: &Path, precision: Precision) -> Result<Metadata> {
    let config = crate::checkpoint::read_config(dir)?;
    let report = crate::checkpoint::read_report(dir);
    let data = crate::checkpoint::training_data_dir(dir);
    let mut training_data = String::new();
    if let Some(d) = &data {
        let name = Path::new(d)
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or(d);
        training_data.push_str(&format!("dataset {name}"));
    }
    if let Some(r) = &report {
        let g = |k: &str| r.views.get(k).copied().unwrap_or(0);
        training_data.push_str(&format!(
            "; views: {} train (used {}), {} val, {} test; {} epochs",
            g("train"),
            g("train_used"),
            g("val"),
            g("test"),
            r.epochs_run
        ));
    }
    Ok(Metadata {
        config,
        precision,
        training_data: training_data.trim_start_matches("; ").to_string(),
        test_psnr_db: report.and_then(|r| r.test_psnr_model),
        calibration: None,
    })
}

/// Export a training folder to ONNX bytes.
pub fn export_training_dir(dir: &Path, precision: Precision) -> Result<OnnxModel> {
    let meta = training_metadata(dir, precision)?;
    let unet = crate::checkpoint::load_model(dir, &Device::Cpu)?;
    let folded = unet.fold().context("folding batch norm")?;
    export(&folded, &meta)
}

/// The int8 export of the training folder `dir`, its activations calibrated on up to
/// `frames` views (spread evenly) of the dataset `data` — its train split where it has one, so
/// that calibration never sees a test frame — and its weights quantized to `weight_bits`.
pub fn export_calibrated(
    dir: &std::path::Path,
    data: &std::path::Path,
    frames: usize,
    weight_bits: u8,
) -> Result<OnnxModel> {
    use crate::data::{Dataset, Split};
    let f32m = export_training_dir(dir, Precision::Fp32)?;
    let cfg = &f32m.meta.config;
    let ds = Dataset::open(data)?;
    let split = ds
        .split_counts()
        .get(&Split::Train)
        .is_some_and(|c| c.views > 0)
        .then_some(Split::Train);
    let f = crate::data::load_frames(&ds, split, &cfg.features, frames, 1)?;
    if f.is_empty() {
        return Err(crate::error::UsageError(format!(
            "{}: no frames to calibrate with",
            data.display()
        ))
        .into());
    }
    let (n, c, h, w) = (f.len(), cfg.in_channels(), f.h, f.w);
    let mut x = f.inputs;
    crate::model::transform_input(cfg, &mut x, n, h * w);
    let x = candle_core::Tensor::from_vec(x, (n, c, h, w), &candle_core::Device::Cpu)?;
    let calib =
        super::quant::calibrate(&f32m.folded, &x, &data.display().to_string(), weight_bits)?;
    let meta = super::Metadata {
        precision: Precision::Int8,
        calibration: Some(calib),
        ..f32m.meta.clone()
    };
    export(&f32m.folded, &meta)
}

/// The int8 export of training folder `dir` with the activation ranges and weight bits that
/// `int8_file` (an int8 export of the same model, perhaps by an earlier exporter) records:
/// a re-export without its calibration frames. The file's graph is not read, only its
/// metadata; one of another config is refused.
pub fn export_with_calibration_of(
    dir: &std::path::Path,
    int8_file: &std::path::Path,
) -> Result<OnnxModel> {
    let f32m = export_training_dir(dir, Precision::Fp32)?;
    let old = super::import::read_metadata(int8_file)?;
    let bad = |what: String| crate::error::UsageError(format!("{}: {what}", int8_file.display()));
    let calib = match (old.precision, &old.calibration) {
        (Precision::Int8, Some(c)) => c.reused(),
        (p, _) => {
            return Err(bad(format!(
                "is an {} file; --calibration-from takes an int8 file, whose calibration it reuses",
                p.name()
            ))
            .into())
        }
    };
    if old.config != f32m.meta.config {
        return Err(bad(format!(
            "is a model of another config than {}'s (features {}, widths {}, head {} against \
             {}, {}, {}); calibrate with --calibrate DIR",
            dir.display(),
            old.config.features,
            old.config.widths_label(),
            old.config.head_label(),
            f32m.meta.config.features,
            f32m.meta.config.widths_label(),
            f32m.meta.config.head_label()
        ))
        .into());
    }
    let meta = super::Metadata {
        precision: Precision::Int8,
        calibration: Some(calib),
        ..f32m.meta.clone()
    };
    export(&f32m.folded, &meta)
}
