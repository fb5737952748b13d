//! Inference runtimes behind one trait: tract (pure Rust, the default), ONNX Runtime through
//! `ort`, candle (native, with lightspeed's kernels) and OpenVINO (Intel's runtime, bf16 on
//! AMX). All four run the same folded model, from an ONNX file written by `export-onnx` or from
//! a training folder (exported in memory).

pub mod candle;
pub mod openvino;
pub mod ort;
pub mod tract;

use std::path::{Path, PathBuf};

use anyhow::Result;

use crate::model::ModelConfig;
use crate::onnx::{OnnxModel, Precision};

/// A model that denoises batches of frames.
pub trait Denoiser {
    /// The model's config: which features it wants, in which order, and its transform.
    fn config(&self) -> &ModelConfig;
    /// `input`: N×C×H×W features *before* the model's input transform (as
    /// `data::features::assemble` returns them); returns N×3×H×W linear RGB.
    fn run(&self, input: &[f32], n: usize, h: usize, w: usize) -> Result<Vec<f32>>;
}

/// What each runtime provides: the network itself, on inputs already transformed.
pub trait Network {
    fn config(&self) -> &ModelConfig;
    /// `x`: N×C×H×W features *after* the model's input transform, H and W multiples of
    /// 2^depth; returns N×3×H×W in the transformed space.
    fn forward(&self, x: &[f32], n: usize, h: usize, w: usize) -> Result<Vec<f32>>;
    /// The whole run on the *untransformed* batch (already checked by [`check_input`]), for
    /// a runtime that copies every frame into buffers of its own anyway: it applies
    /// [`transform_input_frame`] and [`transform_output_frame`] in those copies instead of in
    /// two extra passes over the batch. `None` (the default): [`Prepared`] transforms, then
    /// calls [`Network::forward`].
    fn run_fused(
        &self,
        _input: &[f32],
        _n: usize,
        _h: usize,
        _w: usize,
    ) -> Option<Result<Vec<f32>>> {
        None
    }
}

/// The one wrapper every runtime runs in: checks the batch's size ([`check_input`]), applies
/// the input transform, runs the network and turns its output into linear RGB
/// ([`transform_output`]), or hands the checked batch to [`Network::run_fused`], which applies
/// the same per-frame transforms — so no runtime can apply the transforms differently.
pub struct Prepared<N>(pub N);

impl<N: Network> Denoiser for Prepared<N> {
    fn config(&self) -> &ModelConfig {
        self.0.config()
    }
    fn run(&self, input: &[f32], n: usize, h: usize, w: usize) -> Result<Vec<f32>> {
        let cfg = self.0.config();
        check_input(cfg, input, n, h, w)?;
        if let Some(out) = self.0.run_fused(input, n, h, w) {
            return out;
        }
        // checked above; prepare_input would check again
        let mut x = input.to_vec();
        transform_input(cfg, &mut x, n, h * w);
        let mut out = self.0.forward(&x, n, h, w)?;
        transform_output(cfg, &mut out, input, h * w);
        Ok(out)
    }
}

/// Which runtime runs the model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum RuntimeKind {
    /// tract-onnx: pure Rust, needs nothing but cargo (the default).
    Tract,
    /// ONNX Runtime via `ort`, loaded from the PyPI onnxruntime wheel's library.
    Ort,
    /// candle with lightspeed's matmul kernels (fp32) or candle's own ops (fp16).
    Candle,
    /// OpenVINO, loaded from the PyPI openvino wheel's library; the only runtime with bf16.
    Openvino,
}

impl RuntimeKind {
    pub fn name(self) -> &'static str {
        match self {
            RuntimeKind::Tract => "tract",
            RuntimeKind::Ort => "ort",
            RuntimeKind::Candle => "candle",
            RuntimeKind::Openvino => "openvino",
        }
    }

    /// Whether this runtime computes in `p` (bf16 is OpenVINO's alone; candle has no int8:
    /// it would run the dequantized weights without the activations' quantization).
    pub fn supports(self, p: ComputePrecision) -> bool {
        match p {
            ComputePrecision::Bf16 => self == RuntimeKind::Openvino,
            ComputePrecision::Int8 => self != RuntimeKind::Candle,
            _ => true,
        }
    }
}

/// The precision a runtime computes in. fp32 and fp16 are also the precisions of the ONNX
/// file's weights; bf16 runs the fp32 file with bfloat16 compute (OpenVINO's inference
/// precision hint, on AMX or AVX512-BF16 units).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ComputePrecision {
    /// float32 weights and compute.
    Fp32,
    /// float16 weights (and float16 compute where the runtime has it).
    Fp16,
    /// float32 weights, bfloat16 compute (--runtime openvino only).
    Bf16,
    /// int8 QDQ file (from `export-onnx --precision int8`): ort, openvino, tract.
    Int8,
}

impl ComputePrecision {
    pub fn name(self) -> &'static str {
        match self {
            ComputePrecision::Fp32 => "fp32",
            ComputePrecision::Fp16 => "fp16",
            ComputePrecision::Bf16 => "bf16",
            ComputePrecision::Int8 => "int8",
        }
    }

    /// The precision of the ONNX file this compute precision runs.
    pub fn file_precision(self) -> Precision {
        match self {
            ComputePrecision::Fp16 => Precision::Fp16,
            ComputePrecision::Fp32 | ComputePrecision::Bf16 => Precision::Fp32,
            ComputePrecision::Int8 => Precision::Int8,
        }
    }

    /// The compute precision of a file's own precision.
    pub fn of_file(p: Precision) -> Self {
        match p {
            Precision::Fp32 => ComputePrecision::Fp32,
            Precision::Fp16 => ComputePrecision::Fp16,
            Precision::Int8 => ComputePrecision::Int8,
        }
    }
}

/// How to run a model.
#[derive(Debug, Clone, Copy)]
pub struct RunOptions {
    pub runtime: RuntimeKind,
    /// None: the model file's own precision (fp32 for a training folder).
    pub precision: Option<ComputePrecision>,
    /// Threads (0 = all cores).
    pub threads: usize,
}

/// Threads to use for `requested` (0 = every core).
pub fn thread_count(requested: usize) -> usize {
    if requested > 0 {
        requested
    } else {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    }
}

/// Read a model: an ONNX file from `export-onnx`, or a training folder (config.json +
/// model.safetensors), exported in memory. With a `precision` other than the file's, the
/// weights are re-exported in memory at that precision (from fp16 weights, fp32 is exact
/// widening of the float16 values).
pub fn load_model(path: &Path, precision: Option<Precision>) -> Result<OnnxModel> {
    if path.is_dir() {
        crate::checkpoint::check_training_dir(path)?;
        if precision == Some(Precision::Int8) {
            return Err(int8_needs_a_file(path).into());
        }
        return crate::onnx::export_training_dir(path, precision.unwrap_or(Precision::Fp32));
    }
    let m = match builtin_bytes(path) {
        Some(b) => crate::onnx::parse(b.to_vec(), path)?,
        None => crate::onnx::load(path)?,
    };
    match precision {
        Some(Precision::Int8) if m.meta.precision != Precision::Int8 => {
            Err(int8_needs_a_file(path).into())
        }
        Some(p) if p != m.meta.precision => {
            let meta = crate::onnx::Metadata {
                precision: p,
                ..m.meta.clone()
            };
            crate::onnx::export(&m.folded, &meta)
        }
        _ => Ok(m),
    }
}

fn int8_needs_a_file(path: &Path) -> crate::error::UsageError {
    crate::error::UsageError(format!(
        "{}: int8 runs a calibrated int8 file; make one with `lightspeed export-onnx \
         --checkpoint DIR --precision int8 --calibrate DATA --out FILE` and pass it as --model",
        path.display()
    ))
}

/// Open `model` on a runtime, computing in the model's own precision.
pub fn open(model: &OnnxModel, runtime: RuntimeKind, threads: usize) -> Result<Box<dyn Denoiser>> {
    open_as(model, runtime, threads, None)
}

/// Open `model` on a runtime computing in `compute` (None: the model's own precision). The
/// model must already be in `compute`'s file precision ([`load_model`] with
/// [`ComputePrecision::file_precision`]).
pub fn open_as(
    model: &OnnxModel,
    runtime: RuntimeKind,
    threads: usize,
    compute: Option<ComputePrecision>,
) -> Result<Box<dyn Denoiser>> {
    let threads = thread_count(threads);
    let compute = compute.unwrap_or(ComputePrecision::of_file(model.meta.precision));
    if !runtime.supports(compute) {
        return Err(crate::error::UsageError(format!(
            "runtime {}: no {} compute (bf16 runs on --runtime openvino, int8 on ort, openvino \
             and tract)",
            runtime.name(),
            compute.name()
        ))
        .into());
    }
    anyhow::ensure!(
        compute.file_precision() == model.meta.precision,
        "{} compute needs a {} model, got {}",
        compute.name(),
        compute.file_precision().name(),
        model.meta.precision.name()
    );
    if let Some(w) = int8_saturation_warning(model, runtime, compute, x86_int8_dot_product()) {
        eprintln!("{w}");
    }
    Ok(match runtime {
        RuntimeKind::Tract => Box::new(Prepared(tract::TractDenoiser::new(model, threads)?)),
        RuntimeKind::Ort => Box::new(Prepared(ort::OrtDenoiser::new(model, threads)?)),
        RuntimeKind::Candle => Box::new(Prepared(candle::CandleDenoiser::new(model, threads)?)),
        RuntimeKind::Openvino => Box::new(Prepared(openvino::OpenvinoDenoiser::new(
            model, threads, compute,
        )?)),
    })
}

/// Whether this x86 CPU has an int8 dot-product unit that sums in int32 (AVX512-VNNI,
/// AVX-VNNI or AMX-INT8, from /proc/cpuinfo's flags); true off x86, where none of this applies.
pub fn x86_int8_dot_product() -> bool {
    if !cfg!(target_arch = "x86_64") {
        return true;
    }
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let Some(flags) = cpuinfo.lines().find(|l| l.starts_with("flags")) else {
        return true; // unknown: do not warn
    };
    flags
        .split_whitespace()
        .any(|f| matches!(f, "avx512_vnni" | "avx_vnni" | "amx_int8"))
}

/// The warning for an int8 file with 8-bit weights run by ONNX Runtime or OpenVINO on an x86
/// CPU without an int8 dot product (`has_dot`): their VPMADDUBSW path adds two u8 × s8
/// products into a saturating int16, which 8-bit weights can overflow (measured: 19 % of the
/// output range off on the default model's file with random features; see
/// `onnx::quant`). None when nothing is at risk.
pub fn int8_saturation_warning(
    model: &OnnxModel,
    runtime: RuntimeKind,
    compute: ComputePrecision,
    has_dot: bool,
) -> Option<String> {
    let bits = model.meta.calibration.as_ref()?.weight_bits;
    let at_risk = compute == ComputePrecision::Int8
        && matches!(runtime, RuntimeKind::Ort | RuntimeKind::Openvino)
        && bits > 7
        && !has_dot;
    at_risk.then(|| {
        format!(
            "lightspeed: warning: this int8 model has {bits}-bit weights and this CPU no VNNI or \
             AMX, where {}'s int8 convolutions can saturate; re-export it with `export-onnx \
             --precision int8 --weight-bits 7` (the default) or use --runtime tract",
            runtime.name()
        )
    })
}

/// Why `runtime` cannot compute in `p` on this machine (None: it can). For `bench` and `eval`,
/// which skip such a pair of their lists with a note instead of failing.
pub fn unsupported(runtime: RuntimeKind, p: ComputePrecision) -> Result<Option<String>> {
    if !runtime.supports(p) {
        return Ok(Some(format!(
            "{} has no {} compute",
            runtime.name(),
            p.name()
        )));
    }
    if runtime == RuntimeKind::Openvino && !openvino::cpu_supports(p)? {
        return Ok(Some(format!("this CPU has no {} units", p.name())));
    }
    Ok(None)
}

/// Load a model from `path` and open it as `opts` say.
pub fn open_path(path: &Path, opts: &RunOptions) -> Result<Box<dyn Denoiser>> {
    let m = load_model(path, opts.precision.map(ComputePrecision::file_precision))?;
    open_as(&m, opts.runtime, opts.threads, opts.precision)
}

/// Where a runtime's native library comes from: a PyPI wheel's package folder.
pub(crate) struct WheelLibrary {
    /// The runtime's name, for messages.
    pub runtime: &'static str,
    /// What the library is, for messages.
    pub what: &'static str,
    /// An environment variable that names the library file (checked first).
    pub env_var: &'static str,
    /// The Python package that ships it, and the folder inside the package.
    pub package: &'static str,
    pub subdir: &'static str,
    /// The start of the library's file name (`libonnxruntime.so`).
    pub prefix: &'static str,
    /// The one pip command that installs it.
    pub install_hint: &'static str,
}

/// A file of the repository (`rel`, e.g. `samples/plaza48`) found from where lightspeed runs:
/// the working directory, then the executable's folder and its parents (a binary in
/// `target/release/` or `target/debug/deps/` finds the checkout it was built in, wherever it
/// is run from; nothing of the build machine's path is baked into the binary).
pub fn find_shipped(rel: &str) -> Option<PathBuf> {
    let here = PathBuf::from(".").join(rel);
    if here.exists() {
        return Some(here);
    }
    let exe = std::env::current_exe().ok()?;
    exe.ancestors()
        .skip(1)
        .take(5)
        .map(|d| d.join(rel))
        .find(|p| p.exists())
}

/// Python interpreters asked where a package lives, in order: `LIGHTSPEED_PYTHON`, `python3`,
/// and the checks' virtual environment (python_check/.venv, see [`find_shipped`]).
fn pythons() -> Vec<PathBuf> {
    let mut v = vec![];
    if let Ok(p) = std::env::var("LIGHTSPEED_PYTHON") {
        v.push(PathBuf::from(p));
    }
    v.push("python3".into());
    if let Some(p) = find_shipped("python_check/.venv/bin/python") {
        v.push(p);
    }
    v
}

/// The shipped default model, built into the binary (an installed `lightspeed` has no
/// `models/` folder beside it): its name, as `BUILTIN/models/...`, and bytes.
pub const BUILTIN: &str = "<built-in>";
const BUILTIN_MODELS: [(&str, &[u8]); 2] = [
    (
        "models/mixed-k9s2-w32.onnx",
        include_bytes!("../../models/mixed-k9s2-w32.onnx"),
    ),
    (
        "models/mixed-k9s2-w32.fp16.onnx",
        include_bytes!("../../models/mixed-k9s2-w32.fp16.onnx"),
    ),
];

/// The built-in copy of `rel` (one of the default model's files), as a path that
/// [`load_model`] reads from the binary.
pub fn builtin_path(rel: &str) -> Option<PathBuf> {
    BUILTIN_MODELS
        .iter()
        .any(|(n, _)| *n == rel)
        .then(|| Path::new(BUILTIN).join(rel))
}

fn builtin_bytes(path: &Path) -> Option<&'static [u8]> {
    let rel = path.strip_prefix(BUILTIN).ok()?;
    BUILTIN_MODELS
        .iter()
        .find(|(n, _)| Path::new(n) == rel)
        .map(|(_, b)| *b)
}

/// Find a wheel's native library: the environment variable, else the newest file named
/// `prefix*` in the package's folder, asking each of [`pythons`] where the package is.
pub(crate) fn find_wheel_library(lib: &WheelLibrary) -> Result<PathBuf, crate::error::UsageError> {
    use crate::error::UsageError;
    if let Ok(p) = std::env::var(lib.env_var) {
        let p = PathBuf::from(p);
        if p.is_file() {
            return Ok(p);
        }
        return Err(UsageError(format!(
            "{}={}: no such file (install the library with `{}`)",
            lib.env_var,
            p.display(),
            lib.install_hint
        )));
    }
    let script = format!(
        "import {0}, os; print(os.path.join(os.path.dirname({0}.__file__), '{1}'))",
        lib.package, lib.subdir
    );
    for py in pythons() {
        let Ok(out) = std::process::Command::new(&py)
            .args(["-c", &script])
            .output()
        else {
            continue;
        };
        if !out.status.success() {
            continue;
        }
        let dir = PathBuf::from(String::from_utf8_lossy(&out.stdout).trim());
        if let Ok(rd) = std::fs::read_dir(&dir) {
            let mut libs: Vec<PathBuf> = rd
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| {
                    p.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.starts_with(lib.prefix))
                })
                .collect();
            libs.sort();
            if let Some(l) = libs.pop() {
                return Ok(l);
            }
        }
    }
    Err(UsageError(format!(
        "runtime {}: {} not found (set {} to a {}, or install it with `{}`)",
        lib.runtime, lib.what, lib.env_var, lib.prefix, lib.install_hint
    )))
}

/// Apply the model's input transform to the radiance channels of an N×C×H×W batch in place
/// (frames in parallel: at ~0.7 ms per frame in ONNX Runtime, a serial log1p pass would cost
/// a tenth of the time).
pub fn transform_input(config: &ModelConfig, x: &mut [f32], n: usize, hw: usize) {
    use rayon::prelude::*;
    let c = config.in_channels();
    if config.transform == crate::model::Transform::None || n == 0 {
        return;
    }
    x[..n * c * hw]
        .par_chunks_mut(c * hw)
        .for_each(|frame| transform_input_frame(config, frame, hw));
}

/// [`transform_input`] on one C×H×W frame, in place, on the calling thread. Compiled twice
/// and picked at run time: with AVX-512 the polynomial of `fast_ln_1p` runs 16 lanes wide
/// instead of the x86-64 baseline's 4 (SSE2). Measured on one thread, one 64×64 frame of
/// the plaza model with its copy (`cargo run --release --example ov_overhead`, a training
/// run beside it): 0.013–0.015 ms against the baseline's 0.022–0.026; the output transform
/// 0.027–0.031 against 0.073.
pub fn transform_input_frame(config: &ModelConfig, frame: &mut [f32], hw: usize) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has AVX-512F, checked on the line above
        return unsafe { transform_input_frame_avx512(config, frame, hw) };
    }
    transform_input_frame_any(config, frame, hw)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn transform_input_frame_avx512(config: &ModelConfig, frame: &mut [f32], hw: usize) {
    transform_input_frame_any(config, frame, hw)
}

#[inline(always)]
fn transform_input_frame_any(config: &ModelConfig, frame: &mut [f32], hw: usize) {
    use crate::model::Transform;
    let t = config.transform;
    // demodulation reads the albedo channel of the same colour (rgb channel k ↔ albedo k)
    let alb = config.albedo_channel();
    for (k, &ch) in config.radiance_channels().iter().enumerate() {
        match (t, alb) {
            (Transform::None, _) => {}
            (Transform::Demod, Some(a)) => {
                let (lo, hi) = frame.split_at_mut(ch.max(a + k) * hw);
                let (v, al) = if ch < a + k {
                    (&mut lo[ch * hw..(ch + 1) * hw], &hi[..hw])
                } else {
                    (&mut hi[..hw], &lo[(a + k) * hw..(a + k + 1) * hw])
                };
                for (v, &al) in v.iter_mut().zip(al) {
                    *v = crate::model::transform_in(Transform::Demod, *v, al);
                }
            }
            (t, _) => {
                for v in &mut frame[ch * hw..(ch + 1) * hw] {
                    *v = crate::model::transform_in(t, *v, 0.0);
                }
            }
        }
    }
}

/// Network output (transformed radiance, N×3×H×W) → linear radiance, in place (clamped at 0).
/// `input` is the batch the network was given (N×C×H×W, before or after [`transform_input`]:
/// the albedo channels are the same), read by the demodulating transform.
pub fn transform_output(config: &ModelConfig, y: &mut [f32], input: &[f32], hw: usize) {
    use rayon::prelude::*;
    if config.transform == crate::model::Transform::Demod {
        let c = config.in_channels();
        y.par_chunks_mut(3 * hw)
            .zip(input.par_chunks(c * hw))
            .for_each(|(out, inp)| transform_output_frame(config, out, inp, hw));
        return;
    }
    // 64 Ki values (~5 frames) per task: one frame is done inline, without waking the pool
    y.par_chunks_mut(1 << 16)
        .for_each(|chunk| transform_output_frame(config, chunk, &[], hw));
}

/// [`transform_output`] on the calling thread: `out` is one 3×H×W frame and `input` its
/// C×H×W network input (read for the albedo under `demod`; any other transform reads
/// nothing, and `out` may then be any run of values). Compiled for AVX-512 too, as
/// [`transform_input_frame`].
pub fn transform_output_frame(config: &ModelConfig, out: &mut [f32], input: &[f32], hw: usize) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has AVX-512F, checked on the line above
        return unsafe { transform_output_frame_avx512(config, out, input, hw) };
    }
    transform_output_frame_any(config, out, input, hw)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn transform_output_frame_avx512(
    config: &ModelConfig,
    out: &mut [f32],
    input: &[f32],
    hw: usize,
) {
    transform_output_frame_any(config, out, input, hw)
}

#[inline(always)]
fn transform_output_frame_any(config: &ModelConfig, out: &mut [f32], input: &[f32], hw: usize) {
    use crate::model::Transform;
    match (config.transform, config.albedo_channel()) {
        (Transform::Demod, Some(a)) => {
            for (k, ch) in out.chunks_mut(hw).enumerate() {
                let al = &input[(a + k) * hw..(a + k + 1) * hw];
                for (v, &al) in ch.iter_mut().zip(al) {
                    *v = crate::model::transform_out_value(Transform::Demod, *v, al);
                }
            }
        }
        (Transform::Log1p, _) => {
            for v in out {
                *v = crate::model::transform_out_value(Transform::Log1p, *v, 0.0);
            }
        }
        (t, _) => {
            for v in out {
                *v = crate::model::transform_out_value(t, *v, 0.0);
            }
        }
    }
}

/// Check a batch's size (N×C×H×W values, H and W multiples of 2^depth) and the model's
/// transform against the model.
pub fn check_input(
    config: &ModelConfig,
    input: &[f32],
    n: usize,
    h: usize,
    w: usize,
) -> Result<()> {
    let c = config.in_channels();
    config.check_transform().map_err(anyhow::Error::msg)?;
    anyhow::ensure!(
        input.len() == n * c * h * w,
        "input has {} values, expected {n}x{c}x{h}x{w}",
        input.len()
    );
    let m = config.multiple();
    anyhow::ensure!(
        h.is_multiple_of(m) && w.is_multiple_of(m),
        "{h}x{w} is not a multiple of {m} (pad first)"
    );
    Ok(())
}

/// Check a batch ([`check_input`]) and return it with the input transform applied: what
/// every runtime feeds its engine.
pub fn prepare_input(
    config: &ModelConfig,
    input: &[f32],
    n: usize,
    h: usize,
    w: usize,
) -> Result<Vec<f32>> {
    check_input(config, input, n, h, w)?;
    let mut x = input.to_vec();
    transform_input(config, &mut x, n, h * w);
    Ok(x)
}
