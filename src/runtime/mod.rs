//! Inference runtimes behind one trait: tract (pure Rust, the default), ONNX Runtime through
//! `ort`, and candle (native, with lightspeed's kernels). All three run the same folded model,
//! from an ONNX file written by `export-onnx` or from a training folder (exported in memory).

pub mod candle;
pub mod ort;
pub mod tract;

use std::path::Path;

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
}

impl RuntimeKind {
    pub fn name(self) -> &'static str {
        match self {
            RuntimeKind::Tract => "tract",
            RuntimeKind::Ort => "ort",
            RuntimeKind::Candle => "candle",
        }
    }
}

impl std::str::FromStr for RuntimeKind {
    type Err = crate::cli::UsageError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim() {
            "tract" => Ok(RuntimeKind::Tract),
            "ort" => Ok(RuntimeKind::Ort),
            "candle" => Ok(RuntimeKind::Candle),
            other => Err(crate::cli::UsageError(format!(
                "unknown runtime '{other}' (expected tract, ort or candle)"
            ))),
        }
    }
}

/// How to run a model.
#[derive(Debug, Clone, Copy)]
pub struct RunOptions {
    pub runtime: RuntimeKind,
    /// None: the model file's own precision (fp32 for a training folder).
    pub precision: Option<Precision>,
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
        if !path.join("config.json").is_file() || !path.join("model.safetensors").is_file() {
            return Err(crate::cli::UsageError(format!(
                "{}: not a trained model folder (needs config.json and model.safetensors) \
                 nor an ONNX file",
                path.display()
            ))
            .into());
        }
        return crate::onnx::export_training_dir(path, precision.unwrap_or(Precision::Fp32));
    }
    let m = crate::onnx::load(path)?;
    match precision {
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

/// Open `model` on a runtime.
pub fn open(model: &OnnxModel, runtime: RuntimeKind, threads: usize) -> Result<Box<dyn Denoiser>> {
    let threads = thread_count(threads);
    Ok(match runtime {
        RuntimeKind::Tract => Box::new(tract::TractDenoiser::new(model, threads)?),
        RuntimeKind::Ort => Box::new(ort::OrtDenoiser::new(model, threads)?),
        RuntimeKind::Candle => Box::new(candle::CandleDenoiser::new(model, threads)?),
    })
}

/// Load a model from `path` and open it as `opts` say.
pub fn open_path(path: &Path, opts: &RunOptions) -> Result<Box<dyn Denoiser>> {
    let m = load_model(path, opts.precision)?;
    open(&m, opts.runtime, opts.threads)
}

/// Apply the model's input transform to the radiance channels of an N×C×H×W batch in place
/// (frames in parallel: at ~0.7 ms per frame in ONNX Runtime, a serial log1p pass would cost
/// a tenth of the time).
pub fn transform_input(config: &ModelConfig, x: &mut [f32], n: usize, hw: usize) {
    use rayon::prelude::*;
    let c = config.in_channels();
    let rad = config.radiance_channels();
    let t = config.transform;
    if t == crate::model::Transform::None || n == 0 {
        return;
    }
    // demodulation reads the albedo channel of the same colour (rgb channel k ↔ albedo k)
    let alb = config.albedo_channel();
    x[..n * c * hw].par_chunks_mut(c * hw).for_each(|frame| {
        for (k, &ch) in rad.iter().enumerate() {
            match (t, alb) {
                (crate::model::Transform::Demod, Some(a)) => {
                    // a copy of one channel (16 KB at 64×64) keeps the borrows simple
                    let al = frame[(a + k) * hw..(a + k + 1) * hw].to_vec();
                    for (v, &al) in frame[ch * hw..(ch + 1) * hw].iter_mut().zip(&al) {
                        *v = crate::model::transform_in(t, *v, al);
                    }
                }
                _ => {
                    for v in &mut frame[ch * hw..(ch + 1) * hw] {
                        *v = crate::model::transform_in(t, *v, 0.0);
                    }
                }
            }
        }
    });
}

/// Network output (transformed radiance, N×3×H×W) → linear radiance, in place (clamped at 0).
/// `input` is the batch the network was given (N×C×H×W, before or after [`transform_input`]:
/// the albedo channels are the same), read by the demodulating transform.
pub fn transform_output(config: &ModelConfig, y: &mut [f32], input: &[f32], hw: usize) {
    use rayon::prelude::*;
    let t = config.transform;
    if let (crate::model::Transform::Demod, Some(a)) = (t, config.albedo_channel()) {
        let c = config.in_channels();
        y.par_chunks_mut(3 * hw)
            .zip(input.par_chunks(c * hw))
            .for_each(|(out, inp)| {
                for (k, ch) in out.chunks_mut(hw).enumerate() {
                    let al = &inp[(a + k) * hw..(a + k + 1) * hw];
                    for (v, &al) in ch.iter_mut().zip(al) {
                        *v = crate::model::transform_out_value(t, *v, al);
                    }
                }
            });
        return;
    }
    // 64 Ki values (~5 frames) per task: one frame is done inline, without waking the pool
    y.par_chunks_mut(1 << 16).for_each(|chunk| {
        for v in chunk {
            *v = crate::model::transform_out_value(t, *v, 0.0);
        }
    });
}

/// Check a batch's size against the model and return it with the input transform applied:
/// what every runtime feeds its engine.
pub(crate) fn prepare_input(
    config: &ModelConfig,
    input: &[f32],
    n: usize,
    h: usize,
    w: usize,
) -> Result<Vec<f32>> {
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
    let mut x = input.to_vec();
    transform_input(config, &mut x, n, h * w);
    Ok(x)
}
