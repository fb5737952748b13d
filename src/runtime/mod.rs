//! Inference runtimes behind one trait. Today: candle (native, from a training folder's
//! checkpoint, with lightspeed's kernels). tract and ONNX Runtime arrive with ONNX export.

pub mod candle;

use crate::model::ModelConfig;

/// A model that denoises batches of frames.
pub trait Denoiser {
    /// The model's config: which features it wants, in which order, and its transform.
    fn config(&self) -> &ModelConfig;
    /// `input`: N×C×H×W features *before* the model's input transform (as
    /// `data::features::assemble` returns them); returns N×3×H×W linear RGB.
    fn run(&self, input: &[f32], n: usize, h: usize, w: usize) -> anyhow::Result<Vec<f32>>;
}

/// Apply the model's input transform to the radiance channels of an N×C×H×W batch in place.
pub fn transform_input(config: &ModelConfig, x: &mut [f32], n: usize, hw: usize) {
    let c = config.in_channels();
    for ch in config.radiance_channels() {
        for i in 0..n {
            for v in &mut x[(i * c + ch) * hw..(i * c + ch + 1) * hw] {
                *v = crate::model::transform_in(config.transform, *v);
            }
        }
    }
}
