//! The candle runtime: the trained UNet run natively from `config.json` + `model.safetensors`,
//! with the same kernels as the trainer.

use std::path::Path;

use anyhow::Result;
use candle_core::{Device, Tensor};

use super::Denoiser;
use crate::model::{transform_out, ModelConfig, UNet};

pub struct CandleDenoiser {
    model: UNet,
    /// Frames per forward pass (bounds the im2col buffers: 16 frames of width 16 need ~40 MB).
    pub chunk: usize,
}

impl CandleDenoiser {
    /// Load a training folder (`config.json`, `model.safetensors`).
    pub fn load(dir: &Path) -> Result<Self> {
        Ok(CandleDenoiser {
            model: crate::train::load_model(dir, &Device::Cpu)?,
            chunk: 16,
        })
    }
}

impl Denoiser for CandleDenoiser {
    fn config(&self) -> &ModelConfig {
        &self.model.config
    }

    fn run(&self, input: &[f32], n: usize, h: usize, w: usize) -> Result<Vec<f32>> {
        let c = self.model.config.in_channels();
        anyhow::ensure!(
            input.len() == n * c * h * w,
            "input has {} values, expected {n}x{c}x{h}x{w}",
            input.len()
        );
        let mut x = input.to_vec();
        super::transform_input(&self.model.config, &mut x, n, h * w);
        let mut out = Vec::with_capacity(n * 3 * h * w);
        for start in (0..n).step_by(self.chunk.max(1)) {
            let b = self.chunk.min(n - start);
            let xs = Tensor::from_slice(
                &x[start * c * h * w..(start + b) * c * h * w],
                (b, c, h, w),
                &Device::Cpu,
            )?;
            let y = transform_out(
                self.model.config.transform,
                &self.model.forward_t(&xs, false)?,
            )?;
            out.extend(y.flatten_all()?.to_vec1::<f32>()?);
        }
        Ok(out)
    }
}
