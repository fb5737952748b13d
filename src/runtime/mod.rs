//! Inference runtimes behind one trait: tract (pure Rust, the default), ONNX Runtime through
//! `ort`, candle (native, with lightspeed's kernels) and OpenVINO (Intel's runtime, bf16 on
//! AMX). All four run the same folded model, from an ONNX file written by `export-onnx` or from
//! a training folder (exported in memory).

pub mod candle;
pub mod load;
pub mod openvino;
pub mod ort;
pub mod tract;
pub mod wheel;

use std::path::Path;

use anyhow::Result;

use crate::model::ModelConfig;
pub use load::{
    builtin_path, load_model, shipped_for, shipped_path, tier_path, tier_path_for, Quality,
    BUILTIN, CLEAN_AUX_MODEL, CLEAN_AUX_MODEL_FP16, DEFAULT_MODEL, DEFAULT_MODEL_FP16,
    DEFAULT_MODEL_INT8, FAST_MODEL, HIGH_MODEL, HIGH_MODEL_INT8, PREVIOUS_DEFAULT_MODEL,
    RECURRENT_MODEL,
};
pub use wheel::find_shipped;
// the batch transforms every runtime applies, defined beside the model whose config they read
pub use crate::model::transform::{
    transform_input, transform_input_frame, transform_output, transform_output_frame,
};
use crate::onnx::{OnnxModel, Precision};

/// A model that denoises batches of frames.
pub trait Denoiser: Send + Sync {
    /// The model's config: which features it wants, in which order, and its transform.
    fn config(&self) -> &ModelConfig;
    /// `input`: N×C×H×W features *before* the model's input transform (as
    /// `data::features::assemble` returns them); returns N×3×H×W linear RGB.
    fn run(&self, input: &[f32], n: usize, h: usize, w: usize) -> Result<Vec<f32>>;
}

/// What each runtime provides: the network itself, on inputs already transformed.
pub trait Network: Send + Sync {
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

/// `(first frame, frames)` of each chunk of at most `chunk` frames (0 counts as 1) of a batch
/// of `n`, in order: the one chunking arithmetic of every runtime (each chooses its own chunk
/// size, by measurement, and how its chunks run).
pub fn chunks(n: usize, chunk: usize) -> impl Iterator<Item = (usize, usize)> {
    let c = chunk.max(1);
    (0..n).step_by(c).map(move |s| (s, c.min(n - s)))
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
            "runtime {}: {} (bf16 runs on --runtime openvino, int8 on ort, openvino and tract)",
            runtime.name(),
            runtime_lacks(runtime, compute)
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
    let has_dot = crate::cpu::Capabilities::detect().int8_dot_product();
    if let Some(w) = int8_saturation_warning(model, runtime, compute, has_dot) {
        eprintln!("{w}");
    }
    if let Some(c) = caveat(runtime, compute) {
        eprintln!("lightspeed: warning: {c}; use --precision fp32 or --runtime ort for speed");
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

/// Why `runtime` cannot compute in `p` on this machine (None: it can): the one check that
/// `open`, `bench`, `eval` and the tests share, in one wording. A runtime without that
/// precision at all ([`RuntimeKind::supports`]): "ort has no bf16 compute"; OpenVINO on a CPU
/// without the units, as OpenVINO itself reports them: "this CPU has no bf16 compute
/// (OpenVINO reports: FP32 INT8 ...)" (which [`crate::cpu::Capabilities`] predicts from
/// /proc/cpuinfo; the tests check the two agree).
pub fn unsupported(runtime: RuntimeKind, p: ComputePrecision) -> Result<Option<String>> {
    if !runtime.supports(p) {
        return Ok(Some(runtime_lacks(runtime, p)));
    }
    if runtime == RuntimeKind::Openvino {
        return openvino::cpu_refusal(p);
    }
    Ok(None)
}

fn runtime_lacks(runtime: RuntimeKind, p: ComputePrecision) -> String {
    format!("{} has no {} compute", runtime.name(), p.name())
}

/// What a runtime × precision that works costs on this CPU beyond the usual, said once when it
/// opens and in `bench`'s note column: tract's float16 convolution falls back to a scalar
/// generic kernel on x86 (about 5 s per 64×64 frame, measured in `runtime::tract`).
pub fn caveat(runtime: RuntimeKind, p: ComputePrecision) -> Option<&'static str> {
    (runtime == RuntimeKind::Tract && p == ComputePrecision::Fp16 && cfg!(target_arch = "x86_64"))
        .then_some("tract runs fp16 convolutions with a scalar kernel on x86")
}

/// Load a model from `path` and open it as `opts` say.
pub fn open_path(path: &Path, opts: &RunOptions) -> Result<Box<dyn Denoiser>> {
    let m = load_model(path, opts.precision.map(ComputePrecision::file_precision))?;
    open_as(&m, opts.runtime, opts.threads, opts.precision)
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

#[cfg(test)]
mod tests {
    #[test]
    fn chunks_cover_the_batch_in_order_and_a_zero_chunk_counts_as_one() {
        let c: Vec<_> = super::chunks(10, 4).collect();
        assert_eq!(c, [(0, 4), (4, 4), (8, 2)]);
        assert_eq!(
            super::chunks(3, 0).collect::<Vec<_>>(),
            [(0, 1), (1, 1), (2, 1)]
        );
        assert_eq!(super::chunks(0, 8).count(), 0);
        assert_eq!(super::chunks(5, 32).collect::<Vec<_>>(), [(0, 5)]);
    }
}
