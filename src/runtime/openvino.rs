//! The OpenVINO runtime (Intel's, through the `openvino` crate with `runtime-linking`): nothing
//! is linked or downloaded at build time; the `libopenvino_c.so.*` that the PyPI `openvino`
//! wheel ships in `openvino/libs/` is loaded at run time, from `LIGHTSPEED_OPENVINO_LIB` or
//! found through Python, as the ort runtime finds ONNX Runtime.
//!
//! It reads our ONNX files directly (from memory) and compiles them for the CPU once per
//! (batch, height, width), with static shapes. Compute precision is OpenVINO's inference
//! precision hint: `f32`, `bf16` (AMX or AVX512-BF16 units; the only runtime of ours that
//! uses them) or `f16` (AVX512-FP16). The CPU plugin reports which it has in
//! `OPTIMIZATION_CAPABILITIES`; a precision the CPU lacks is refused rather than silently run
//! in f32.
//!
//! Fed in chunks of [`OpenvinoDenoiser::chunk`] frames, chosen by
//! `cargo run --release --example feed 2 MODEL openvino` (ms per frame at batch 256, best of 3,
//! render paused, two runs each; this machine was noisy, ±20 %): in f32 the largest chunk was
//! fastest for both shipped models (plaza-w16 0.80–0.85 ms at 256 against 1.0 at 1;
//! random-k9-w32 3.5–3.6 against 4.3–4.4), in bf16 small chunks were (random-k9-w32 1.6 ms at
//! 1–2 against 2.3–2.5 at 256; plaza-w16 0.42–0.62 with no clear order). So f32 and f16 run
//! 256 frames per call and bf16 runs 2.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::{Mutex, OnceLock};

use anyhow::{Context, Result};
use openvino::{
    CompiledModel, Core, DeviceType, ElementType, InferRequest, PartialShape, PropertyKey,
    RwPropertyKey, Shape, Tensor,
};

use super::{ComputePrecision, Denoiser};
use crate::cli::UsageError;
use crate::model::ModelConfig;
use crate::onnx::OnnxModel;

/// The one pip command that installs the library this runtime loads.
pub const INSTALL_HINT: &str = "python3 -m pip install openvino==2026.5.0";

/// Find `libopenvino_c.so.*`: `LIGHTSPEED_OPENVINO_LIB`, else in Python's `openvino/libs`.
pub fn find_library() -> Result<PathBuf, UsageError> {
    super::find_wheel_library(&super::WheelLibrary {
        runtime: "openvino",
        what: "OpenVINO C library",
        env_var: "LIGHTSPEED_OPENVINO_LIB",
        package: "openvino",
        subdir: "libs",
        prefix: "libopenvino_c.so",
        install_hint: INSTALL_HINT,
    })
}

static LIB: OnceLock<Result<PathBuf, String>> = OnceLock::new();

/// Load the OpenVINO C library once per process; its path.
pub fn init() -> Result<PathBuf> {
    let r = LIB.get_or_init(|| {
        let path = find_library().map_err(|e| e.0)?;
        openvino_sys::library::load_from(path.clone())
            .map_err(|e| format!("runtime openvino: {e} (reinstall with `{INSTALL_HINT}`)"))?;
        Ok(path)
    });
    match r {
        Ok(p) => Ok(p.clone()),
        Err(e) => Err(UsageError(e.clone()).into()),
    }
}

/// OpenVINO's name for a compute precision (the inference precision hint) and the CPU
/// capability it needs.
fn hint(p: ComputePrecision) -> (&'static str, &'static str) {
    match p {
        ComputePrecision::Fp32 => ("f32", "FP32"),
        ComputePrecision::Fp16 => ("f16", "FP16"),
        ComputePrecision::Bf16 => ("bf16", "BF16"),
    }
}

/// The CPU's capabilities as OpenVINO reports them ("FP32 BF16 FP16 INT8 ...").
fn capabilities(core: &Core) -> Result<String> {
    core.get_property(&DeviceType::CPU, &PropertyKey::DeviceCapabilities)
        .map_err(ov("reading the CPU's capabilities"))
}

/// Whether OpenVINO's CPU plugin computes in `p` on this machine.
pub fn cpu_supports(p: ComputePrecision) -> Result<bool> {
    init()?;
    let core = Core::new().map_err(ov("creating the core"))?;
    let caps = capabilities(&core)?;
    Ok(caps.split_whitespace().any(|c| c == hint(p).1))
}

fn ov<E: std::fmt::Display>(what: &str) -> impl Fn(E) -> anyhow::Error + '_ {
    move |e| anyhow::anyhow!("openvino: {what}: {e}")
}

struct Plan {
    // the request borrows nothing from the compiled model in the C API, but keep it alive
    _compiled: CompiledModel,
    request: InferRequest,
    input: Tensor,
}

struct State {
    core: Core,
    plans: HashMap<(usize, usize, usize), Plan>,
}

pub struct OpenvinoDenoiser {
    config: ModelConfig,
    bytes: Vec<u8>,
    compute: ComputePrecision,
    threads: usize,
    state: Mutex<State>,
    /// Frames per inference call (one compiled model per chunk size).
    pub chunk: usize,
}

impl OpenvinoDenoiser {
    pub fn new(model: &OnnxModel, threads: usize, compute: ComputePrecision) -> Result<Self> {
        init()?;
        let core = Core::new().map_err(ov("creating the core"))?;
        let caps = capabilities(&core)?;
        let (_, cap) = hint(compute);
        if !caps.split_whitespace().any(|c| c == cap) {
            return Err(UsageError(format!(
                "runtime openvino: this CPU has no {} compute (OpenVINO reports: {caps}); \
                 use --precision fp32",
                compute.name()
            ))
            .into());
        }
        Ok(OpenvinoDenoiser {
            config: model.meta.config.clone(),
            bytes: model.bytes.clone(),
            compute,
            threads: threads.max(1),
            state: Mutex::new(State {
                core,
                plans: HashMap::new(),
            }),
            chunk: if compute == ComputePrecision::Bf16 {
                2
            } else {
                256
            },
        })
    }

    fn compile(&self, core: &mut Core, n: usize, h: usize, w: usize) -> Result<Plan> {
        let c = self.config.in_channels();
        let mut model = core
            .read_model_from_buffer(&self.bytes, None)
            .map_err(ov("reading the model"))?;
        let dims = [n, c, h, w].map(|d| d as i64);
        let shape = PartialShape::new_static(4, &dims).map_err(ov("input shape"))?;
        model
            .reshape_single_input(&shape)
            .map_err(ov("reshaping the model"))?;
        let cpu = DeviceType::CPU;
        let threads = self.threads.to_string();
        core.set_properties(
            &cpu,
            [
                (RwPropertyKey::HintInferencePrecision, hint(self.compute).0),
                (RwPropertyKey::InferenceNumThreads, threads.as_str()),
                (RwPropertyKey::NumStreams, "1"),
                (RwPropertyKey::HintPerformanceMode, "LATENCY"),
            ],
        )
        .map_err(ov("setting CPU properties"))?;
        let mut compiled = core
            .compile_model(&model, cpu)
            .map_err(ov("compiling the model"))?;
        let request = compiled
            .create_infer_request()
            .map_err(ov("creating an infer request"))?;
        let input = Tensor::new(ElementType::F32, &Shape::new(&dims).map_err(ov("shape"))?)
            .map_err(ov("allocating the input"))?;
        Ok(Plan {
            _compiled: compiled,
            request,
            input,
        })
    }
}

impl Denoiser for OpenvinoDenoiser {
    fn config(&self) -> &ModelConfig {
        &self.config
    }

    fn run(&self, input: &[f32], n: usize, h: usize, w: usize) -> Result<Vec<f32>> {
        let x = super::prepare_input(&self.config, input, n, h, w)?;
        let c = self.config.in_channels();
        let mut out = Vec::with_capacity(n * 3 * h * w);
        let mut guard = self.state.lock().expect("openvino state lock");
        let state = &mut *guard;
        for start in (0..n).step_by(self.chunk.max(1)) {
            let b = self.chunk.min(n - start);
            if !state.plans.contains_key(&(b, h, w)) {
                let plan = self
                    .compile(&mut state.core, b, h, w)
                    .with_context(|| format!("openvino: a plan for {b}x{c}x{h}x{w}"))?;
                state.plans.insert((b, h, w), plan);
            }
            let plan = state.plans.get_mut(&(b, h, w)).expect("plan just made");
            plan.input
                .get_data_mut::<f32>()
                .map_err(ov("input buffer"))?
                .copy_from_slice(&x[start * c * h * w..(start + b) * c * h * w]);
            plan.request
                .set_input_tensor(&plan.input)
                .map_err(ov("setting the input"))?;
            plan.request.infer().map_err(ov("inference"))?;
            let y = plan
                .request
                .get_output_tensor()
                .map_err(ov("reading the output"))?;
            let y = y.get_data::<f32>().map_err(ov("output buffer"))?;
            anyhow::ensure!(
                y.len() == b * 3 * h * w,
                "openvino: output has {} values, expected {b}x3x{h}x{w}",
                y.len()
            );
            out.extend_from_slice(y);
        }
        drop(guard);
        super::transform_output(&self.config, &mut out, input, h * w);
        Ok(out)
    }
}
