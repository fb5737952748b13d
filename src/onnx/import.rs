//! ONNX import: a file's weights and metadata read back, its graph checked against the one
//! [`super::build`] writes for that config.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Result;
use candle_core::{Device, Tensor};
use prost::Message;
use tract_onnx::pb;

use super::{
    build, quant, Metadata, OnnxModel, Precision, KEY_CALIBRATION, KEY_CONFIG, KEY_PRECISION,
    KEY_PSNR, KEY_TRAINING,
};
use crate::error::UsageError;
use crate::model::folded::{layers, FoldedUNet};
use crate::model::ModelConfig;

fn tensor_values(t: &pb::TensorProto) -> Option<Vec<f32>> {
    use pb::tensor_proto::DataType;
    let n: usize = t.dims.iter().map(|&d| d.max(0) as usize).product();
    let v: Vec<f32> = if t.data_type == DataType::Float as i32 {
        if !t.raw_data.is_empty() {
            t.raw_data
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect()
        } else {
            t.float_data.clone()
        }
    } else if t.data_type == DataType::Float16 as i32 {
        if !t.raw_data.is_empty() {
            t.raw_data
                .chunks_exact(2)
                .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
                .collect()
        } else {
            // float16 in int32_data is not produced by us; not supported
            return None;
        }
    } else {
        return None;
    };
    (v.len() == n).then_some(v)
}

/// A lightspeed ONNX file's metadata (config, precision, calibration), its graph not read or
/// checked: what an int8 file written by an earlier exporter still gives a re-export
/// (`export-onnx --calibration-from`).
pub fn read_metadata(path: &Path) -> Result<Metadata> {
    let bytes = std::fs::read(path).map_err(|e| UsageError(format!("{}: {e}", path.display())))?;
    let proto = pb::ModelProto::decode(bytes.as_slice())
        .map_err(|e| UsageError(format!("{}: not an ONNX model ({e})", path.display())))?;
    metadata(&proto, path)
}

fn metadata(proto: &pb::ModelProto, path: &Path) -> Result<Metadata> {
    let bad = |what: String| UsageError(format!("{}: {what}", path.display()));
    let prop = |k: &str| {
        proto
            .metadata_props
            .iter()
            .find(|p| p.key == k)
            .map(|p| p.value.clone())
    };
    let cfg_text = prop(KEY_CONFIG).ok_or_else(|| {
        bad(format!(
            "ONNX model without lightspeed metadata (no '{KEY_CONFIG}' in metadata_props); \
             export one with `lightspeed export-onnx`"
        ))
    })?;
    let config: ModelConfig = serde_json::from_str(&cfg_text)
        .map_err(|e| bad(format!("bad '{KEY_CONFIG}' metadata: {e}")))?;
    config
        .validate()
        .map_err(|e| bad(format!("bad '{KEY_CONFIG}' metadata: {e}")))?;
    let precision = match prop(KEY_PRECISION) {
        None => Precision::Fp32,
        Some(p) => Precision::from_name(&p).ok_or_else(|| {
            bad(format!(
                "unknown '{KEY_PRECISION}' metadata '{p}' (expected fp32, fp16 or int8)"
            ))
        })?,
    };
    let calibration = match prop(KEY_CALIBRATION) {
        Some(t) => Some(
            serde_json::from_str::<quant::Calibration>(&t)
                .map_err(|e| bad(format!("bad '{KEY_CALIBRATION}' metadata: {e}")))?,
        ),
        None if precision == Precision::Int8 => {
            return Err(bad(format!(
                "an int8 model without '{KEY_CALIBRATION}' metadata"
            ))
            .into())
        }
        None => None,
    };
    Ok(Metadata {
        config,
        precision,
        training_data: prop(KEY_TRAINING).unwrap_or_default(),
        test_psnr_db: prop(KEY_PSNR).and_then(|s| s.parse().ok()),
        calibration,
    })
}

/// Decode ONNX bytes and check they are a lightspeed model: config metadata and every layer.
pub fn parse(bytes: Vec<u8>, path: &Path) -> Result<OnnxModel> {
    let bad = |what: String| UsageError(format!("{}: {what}", path.display()));
    let proto = pb::ModelProto::decode(bytes.as_slice())
        .map_err(|e| bad(format!("not an ONNX model ({e})")))?;
    let meta = metadata(&proto, path)?;
    let config = meta.config.clone();
    let graph = proto
        .graph
        .as_ref()
        .ok_or_else(|| bad("ONNX model without a graph".into()))?;
    let inits: BTreeMap<&str, &pb::TensorProto> = graph
        .initializer
        .iter()
        .map(|t| (t.name.as_str(), t))
        .collect();
    let mut params = BTreeMap::new();
    for (name, kind) in layers(&config) {
        // a transposed convolution's weights are [ci, co, kh, kw]: their channels on axis 1
        let axis = usize::from(kind.is_up());
        let get = |suffix: &str| -> Result<Tensor> {
            let key = format!("{name}.{suffix}");
            let t = inits
                .get(key.as_str())
                .ok_or_else(|| bad(format!("initializer '{key}' is missing")))?;
            let dims: Vec<usize> = t.dims.iter().map(|&d| d as usize).collect();
            let v = if t.data_type == pb::tensor_proto::DataType::Int8 as i32 {
                // per-channel int8 weights: dequantized with their scales
                let skey = format!("{key}_scale");
                let scales = inits
                    .get(skey.as_str())
                    .and_then(|s| tensor_values(s))
                    .ok_or_else(|| bad(format!("int8 initializer '{key}' without '{skey}'")))?;
                let n: usize = dims.iter().product();
                if dims.len() != 4 || t.raw_data.len() != n || scales.len() != dims[axis] {
                    return Err(bad(format!("int8 initializer '{key}' has the wrong size")).into());
                }
                let q: Vec<i8> = t.raw_data.iter().map(|&b| b as i8).collect();
                quant::dequantize_weights_on(&q, &scales, &dims, axis)
            } else {
                tensor_values(t).ok_or_else(|| {
                    bad(format!("initializer '{key}' is not float32/float16 data"))
                })?
            };
            Ok(Tensor::from_vec(v, dims, &Device::Cpu)?)
        };
        let w = get("weight")?;
        let b = get("bias")?;
        params.insert(name, (w, b));
    }
    let folded = FoldedUNet::new(config, params).map_err(|e| bad(e.to_string()))?;
    check_canonical(&proto, &folded, &meta).map_err(bad)?;
    Ok(OnnxModel {
        bytes,
        meta,
        folded,
    })
}

/// The file's graph must be the one `export-onnx` writes for its config and precision: the
/// same nodes (ops, attributes, wiring), inputs, outputs and initializer names, types and
/// shapes (the weights are the file's own). The runtimes run the file's graph, and tract-onnx
/// 0.23 panics on some malformed ones instead of returning an error — a graph output that no
/// node makes, a Conv whose pads list is too short (both found by the fuzzer, kept in
/// `tests/fuzz_corpus/`) — so any other graph is refused here, for every runtime.
fn check_canonical(
    proto: &pb::ModelProto,
    folded: &FoldedUNet,
    meta: &Metadata,
) -> std::result::Result<(), String> {
    let g = proto.graph.as_ref().ok_or("the model has no graph")?;
    let want = build(folded, meta).map_err(|e| e.to_string())?;
    let w = want.graph.as_ref().ok_or("no graph")?;
    let shape = |t: &[pb::TensorProto]| -> Vec<(String, Vec<i64>, i32)> {
        t.iter()
            .map(|t| (t.name.clone(), t.dims.clone(), t.data_type))
            .collect()
    };
    if g.node != w.node {
        let at = g
            .node
            .iter()
            .zip(&w.node)
            .position(|(a, b)| a != b)
            .unwrap_or(g.node.len().min(w.node.len()));
        // an int8 file of an earlier exporter keeps its calibration: the re-export can reuse it
        let how = match meta.precision {
            Precision::Int8 => {
                " (`--precision int8 --calibration-from` this file reuses its calibration)"
            }
            _ => "",
        };
        return Err(format!(
            "the graph differs from the one lightspeed writes for this config at node {at} \
             ('{}'); re-export it with `lightspeed export-onnx`{how}",
            g.node.get(at).map(|n| n.name.as_str()).unwrap_or("missing")
        ));
    }
    if g.input != w.input || g.output != w.output {
        return Err("the graph's inputs or outputs differ from the ones lightspeed writes".into());
    }
    if shape(&g.initializer) != shape(&w.initializer) {
        return Err(
            "the graph's initializers (names, types or shapes) differ from the ones \
                    lightspeed writes for this config"
                .into(),
        );
    }
    Ok(())
}

/// Read an ONNX file written by `export-onnx`.
pub fn load(path: &Path) -> Result<OnnxModel> {
    let bytes = std::fs::read(path).map_err(|e| UsageError(format!("{}: {e}", path.display())))?;
    parse(bytes, path)
}
