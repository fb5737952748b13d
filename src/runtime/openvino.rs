//! The OpenVINO runtime (Intel's, through the `openvino` crate with `runtime-linking`): nothing
//! is linked or downloaded at build time; the `libopenvino_c.so.*` that the PyPI `openvino`
//! wheel ships in `openvino/libs/` is loaded at run time, from `LIGHTSPEED_OPENVINO_LIB` or
//! found through Python, as the ort runtime finds ONNX Runtime.
//!
//! It reads our ONNX files directly (from memory) and compiles them for the CPU once per
//! (mode, batch, height, width), with static shapes. Compute precision is OpenVINO's inference
//! precision hint (`f32`, `bf16`, `f16`); a precision the CPU lacks is refused
//! ([`super::unsupported`]), never silently run in f32. A batch runs as chunks on `threads`
//! streams, one that fits a chunk as one request on every thread; the chunk is 32 frames for a
//! direct head and 4 for a kernel head — measured in docs/runtimes.md ("OpenVINO").
//!
//! A pooled kernel head (the shipped tiers) is not given to OpenVINO: its graph ends at the
//! head's logits ([`Layout::SplitHeadLogits`]) and `model::pooled_head::pooled_frame` turns
//! them into the output here, the frames in parallel on `threads` threads, as it reads each
//! request's outputs; such a model runs in chunks of 32, as a direct head does. Measured in
//! docs/runtimes.md ("The pooled head outside OpenVINO").

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::{Mutex, OnceLock};

use anyhow::{Context, Result};
use openvino::{
    CompiledModel, Core, DeviceType, ElementType, InferRequest, PartialShape, PropertyKey,
    RwPropertyKey, Shape, Tensor,
};

use super::ComputePrecision;
use crate::error::UsageError;
use crate::model::{Head, ModelConfig};
use crate::onnx::{Layout, OnnxModel};

/// The one pip command that installs the library this runtime loads.
pub const INSTALL_HINT: &str = "python3 -m pip install openvino==2026.5.0";

/// Where `libopenvino_c.so.*` is: `LIGHTSPEED_OPENVINO_LIB`, else in Python's `openvino/libs`.
const LIBRARY: super::wheel::WheelLibrary = super::wheel::WheelLibrary {
    runtime: "openvino",
    what: "OpenVINO C library",
    env_var: "LIGHTSPEED_OPENVINO_LIB",
    package: "openvino",
    subdir: "libs",
    prefix: "libopenvino_c.so",
    install_hint: INSTALL_HINT,
};

/// Find `libopenvino_c.so.*` (see [`LIBRARY`]).
pub fn find_library() -> Result<PathBuf, UsageError> {
    super::wheel::find_wheel_library(&LIBRARY)
}

static LIB: OnceLock<Result<PathBuf, String>> = OnceLock::new();

/// Load the OpenVINO C library once per process; its path.
pub fn init() -> Result<PathBuf> {
    super::wheel::load_once(&LIB, &LIBRARY, |path| {
        openvino_sys::library::load_from(path.to_path_buf()).map_err(|e| e.to_string())?;
        Ok(path.to_path_buf())
    })
    .cloned()
}

/// OpenVINO's name for a compute precision (the inference precision hint) and the CPU
/// capability it needs.
fn hint(p: ComputePrecision) -> (&'static str, &'static str) {
    match p {
        ComputePrecision::Fp32 => ("f32", "FP32"),
        ComputePrecision::Fp16 => ("f16", "FP16"),
        ComputePrecision::Bf16 => ("bf16", "BF16"),
        // a QDQ file: OpenVINO fuses its int8 convolutions whatever the hint
        ComputePrecision::Int8 => ("f32", "INT8"),
    }
}

/// The CPU's capabilities as OpenVINO reports them ("FP32 BF16 FP16 INT8 ...").
fn capabilities(core: &Core) -> Result<String> {
    core.get_property(&DeviceType::CPU, &PropertyKey::DeviceCapabilities)
        .map_err(ov("reading the CPU's capabilities"))
}

/// Why OpenVINO's CPU plugin cannot compute in `p` on this machine, in its own report's
/// words (None: it can); see [`super::unsupported`].
pub fn cpu_refusal(p: ComputePrecision) -> Result<Option<String>> {
    init()?;
    let core = Core::new().map_err(ov("creating the core"))?;
    refusal(&core, p)
}

fn refusal(core: &Core, p: ComputePrecision) -> Result<Option<String>> {
    let caps = capabilities(core)?;
    let ok = caps.split_whitespace().any(|c| c == hint(p).1);
    Ok((!ok).then(|| {
        format!(
            "this CPU has no {} compute (OpenVINO reports: {caps})",
            p.name()
        )
    }))
}

fn ov<E: std::fmt::Display>(what: &str) -> impl Fn(E) -> anyhow::Error + '_ {
    move |e| anyhow::anyhow!("openvino: {what}: {e}")
}

/// How a compiled model runs: one inference at a time on every thread (for a batch that fits
/// one chunk), or one stream per thread with a request in flight on each (for larger batches).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Mode {
    Latency,
    Throughput,
}

struct Plan {
    // the requests borrow nothing from the compiled model in the C API, but keep it alive
    _compiled: CompiledModel,
    /// One request (and its input tensor) per stream.
    requests: Vec<(InferRequest, Tensor)>,
}

struct State {
    core: Core,
    plans: HashMap<(Mode, usize, usize, usize), Plan>,
}

pub struct OpenvinoDenoiser {
    config: ModelConfig,
    bytes: Vec<u8>,
    compute: ComputePrecision,
    threads: usize,
    state: Mutex<State>,
    /// Frames per inference request (one compiled model per chunk size). A batch of at most
    /// this many frames is one request on every thread; a larger one is split into chunks
    /// run `threads` at a time, one stream of one thread each.
    pub chunk: usize,
    /// The graph ends at a pooled kernel head's logits ([`Layout::SplitHeadLogits`]); the
    /// head runs here, frame by frame, in the copy out of OpenVINO's tensors, on `pool`.
    logits: bool,
    /// `threads` threads for the head's frames.
    pool: rayon::ThreadPool,
}

impl OpenvinoDenoiser {
    pub fn new(model: &OnnxModel, threads: usize, compute: ComputePrecision) -> Result<Self> {
        Self::with_layout(model, threads, compute, Layout::SplitHeadLogits)
    }

    /// [`Self::new`] with the graph OpenVINO reads chosen: `Canonical` is the file's own graph,
    /// `SplitSkipConcat` the whole graph without the decoder Concat (what
    /// `examples/ov_overhead.rs` compares the default against); `SplitHeadLogits`, the
    /// default, is `SplitSkipConcat` for every model but a pooled kernel head's, whose graph
    /// ends at its logits.
    pub fn with_layout(
        model: &OnnxModel,
        threads: usize,
        compute: ComputePrecision,
        layout: Layout,
    ) -> Result<Self> {
        init()?;
        let core = Core::new().map_err(ov("creating the core"))?;
        if let Some(why) = refusal(&core, compute)? {
            return Err(
                UsageError(format!("runtime openvino: {why}; use --precision fp32")).into(),
            );
        }
        let cfg = &model.meta.config;
        let logits = layout == Layout::SplitHeadLogits && crate::model::pooled_head::runs_here(cfg);
        let layout = match layout {
            Layout::SplitHeadLogits if !logits => Layout::SplitSkipConcat,
            l => l,
        };
        Ok(OpenvinoDenoiser {
            config: model.meta.config.clone(),
            bytes: openvino_graph(model, layout)?,
            logits,
            pool: rayon::ThreadPoolBuilder::new()
                .num_threads(threads.max(1))
                .build()?,
            compute,
            threads: threads.max(1),
            state: Mutex::new(State {
                core,
                plans: HashMap::new(),
            }),
            chunk: match model.meta.config.head {
                Head::Kernel if !logits => 4,
                _ => 32,
            },
        })
    }

    fn compile(&self, core: &mut Core, mode: Mode, n: usize, h: usize, w: usize) -> Result<Plan> {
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
        let (streams, perf) = match mode {
            Mode::Latency => (1, "LATENCY"),
            Mode::Throughput => (self.threads, "THROUGHPUT"),
        };
        let streams_s = streams.to_string();
        core.set_properties(
            &cpu,
            [
                (RwPropertyKey::HintInferencePrecision, hint(self.compute).0),
                (RwPropertyKey::InferenceNumThreads, threads.as_str()),
                (RwPropertyKey::NumStreams, streams_s.as_str()),
                (RwPropertyKey::HintPerformanceMode, perf),
            ],
        )
        .map_err(ov("setting CPU properties"))?;
        let mut compiled = core
            .compile_model(&model, cpu)
            .map_err(ov("compiling the model"))?;
        let mut requests = vec![];
        for _ in 0..streams {
            let request = compiled
                .create_infer_request()
                .map_err(ov("creating an infer request"))?;
            let input = Tensor::new(ElementType::F32, &Shape::new(&dims).map_err(ov("shape"))?)
                .map_err(ov("allocating the input"))?;
            requests.push((request, input));
        }
        Ok(Plan {
            _compiled: compiled,
            requests,
        })
    }
}

/// The ONNX bytes OpenVINO reads: for [`Layout::SplitSkipConcat`] (the default) the file's
/// graph rebuilt from its weights with the decoder Concat split away (the same sums, which
/// OpenVINO runs faster) and a pooled kernel pyramid's head in one Conv per scale; the file's
/// own bytes for `Canonical` and for an int8 file (its QDQ graph is kept as written) — but an
/// int8 file with a pooled pyramid, rebuilt with its head split alone (its weights re-quantized
/// per output channel from their dequantized values, which gives back the file's integers but
/// for the scale's float rounding; checked against Python onnxruntime in tests/runtimes.rs).
fn openvino_graph(model: &OnnxModel, layout: Layout) -> Result<Vec<u8>> {
    use prost::Message;
    let cfg = &model.meta.config;
    let pooled = cfg.head == Head::Kernel && cfg.kernel_pyramid == crate::model::Pyramid::Pooled;
    if layout == Layout::Canonical || (model.meta.calibration.is_some() && !pooled) {
        return Ok(model.bytes.clone());
    }
    let g = crate::onnx::build_with(&model.folded, &model.meta, layout)?;
    Ok(g.encode_to_vec())
}

/// A pooled kernel head's output (`[b, 3, h, w]`, transformed, into `dst`) from the logits a
/// [`Layout::SplitHeadLogits`] graph leaves in `req`'s outputs and the `b` frames `x` it was
/// given (transformed): `model::pooled_head::pooled_batch`.
fn pooled_head(
    cfg: &ModelConfig,
    req: &InferRequest,
    x: &[f32],
    b: usize,
    h: usize,
    w: usize,
    dst: &mut [f32],
) -> Result<()> {
    let n_out = crate::model::pooled_head::logit_planes(cfg, h, w).len();
    let tensors = (0..n_out)
        .map(|i| req.get_output_tensor_by_index(i))
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(ov("reading the logits"))?;
    let data = tensors
        .iter()
        .map(|t| t.get_data::<f32>())
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(ov("logits buffer"))?;
    crate::model::pooled_head::pooled_batch(cfg, "openvino", &data, x, b, h, w, dst)
}

/// Longest wait for one inference request, ms (a 64×64 frame takes about a millisecond).
const WAIT_MS: i64 = 600_000;

impl super::Network for OpenvinoDenoiser {
    fn config(&self) -> &ModelConfig {
        &self.config
    }

    fn forward(&self, x: &[f32], n: usize, h: usize, w: usize) -> Result<Vec<f32>> {
        self.infer(x, n, h, w, false)
    }

    fn run_fused(&self, input: &[f32], n: usize, h: usize, w: usize) -> Option<Result<Vec<f32>>> {
        Some(self.infer(input, n, h, w, true))
    }
}

impl OpenvinoDenoiser {
    /// Run `n` frames of `x`; with `fused`, `x` is untransformed and the model's transforms
    /// are applied frame by frame in the copies into and out of OpenVINO's tensors (the
    /// copies happen anyway; `examples/ov_overhead.rs` measures what this saves).
    fn infer(&self, x: &[f32], n: usize, h: usize, w: usize, fused: bool) -> Result<Vec<f32>> {
        let c = self.config.in_channels();
        let cfg = &self.config;
        let hw = h * w;
        let (fin, fout) = (c * h * w, 3 * h * w);
        let chunk = self.chunk.max(1);
        let mut out = vec![0f32; n * fout];
        let mut guard = self.state.lock().expect("openvino state lock");
        let state = &mut *guard;
        // (first frame, frames) of each request; full chunks in throughput mode when there
        // are several, the rest (or a batch that fits one chunk) in latency mode
        let jobs: Vec<(Mode, usize, usize)> = super::chunks(n, chunk)
            .map(|(s, b)| {
                let mode = if n > chunk && b == chunk {
                    Mode::Throughput
                } else {
                    Mode::Latency
                };
                (mode, s, b)
            })
            .collect();
        for &(mode, _, b) in &jobs {
            if !state.plans.contains_key(&(mode, b, h, w)) {
                let plan = self
                    .compile(&mut state.core, mode, b, h, w)
                    .with_context(|| format!("openvino: a plan for {b}x{c}x{h}x{w}"))?;
                state.plans.insert((mode, b, h, w), plan);
            }
        }
        // jobs of one plan in a pipeline: each request is refilled as soon as it is read
        let mut i = 0;
        while i < jobs.len() {
            let (mode, _, b) = jobs[i];
            let plan = state
                .plans
                .get_mut(&(mode, b, h, w))
                .expect("plan just made");
            let group: Vec<usize> = jobs[i..]
                .iter()
                .take_while(|j| j.0 == mode && j.2 == b)
                .map(|j| j.1)
                .collect();
            let slots = plan.requests.len();
            let submit = |(req, tensor): &mut (InferRequest, Tensor), start: usize| -> Result<()> {
                let dst = tensor.get_data_mut::<f32>().map_err(ov("input buffer"))?;
                dst.copy_from_slice(&x[start * fin..(start + b) * fin]);
                if fused {
                    for frame in dst.chunks_mut(fin) {
                        super::transform_input_frame(cfg, frame, hw);
                    }
                }
                req.set_input_tensor(tensor)
                    .map_err(ov("setting the input"))?;
                req.infer_async().map_err(ov("starting inference"))
            };
            for (k, &start) in group.iter().enumerate().take(slots) {
                submit(&mut plan.requests[k], start)?;
            }
            for (k, &start) in group.iter().enumerate() {
                let slot = &mut plan.requests[k % slots];
                slot.0.wait(WAIT_MS).map_err(ov("inference"))?;
                {
                    let dst = &mut out[start * fout..(start + b) * fout];
                    if self.logits {
                        // the head on the logits and the frames OpenVINO was given
                        let xin = slot.1.get_data::<f32>().map_err(ov("input buffer"))?;
                        let head = || pooled_head(cfg, &slot.0, xin, b, h, w, dst);
                        self.pool.install(head)?;
                    } else {
                        let y = slot
                            .0
                            .get_output_tensor()
                            .map_err(ov("reading the output"))?;
                        let y = y.get_data::<f32>().map_err(ov("output buffer"))?;
                        anyhow::ensure!(
                            y.len() == b * fout,
                            "openvino: output has {} values, expected {b}x3x{h}x{w}",
                            y.len()
                        );
                        dst.copy_from_slice(y);
                    }
                    if fused {
                        let inp = &x[start * fin..(start + b) * fin];
                        for (o, i) in dst.chunks_mut(fout).zip(inp.chunks(fin)) {
                            super::transform_output_frame(cfg, o, i, hw);
                        }
                    }
                }
                if let Some(&next) = group.get(k + slots) {
                    submit(slot, next)?;
                }
            }
            i += group.len();
        }
        drop(guard);
        Ok(out)
    }
}
