//! The candle runtime: the folded UNet run natively. fp32 uses the trainer's matmul kernels
//! (`kernels`); fp16 runs candle's own f16 conv ops (the kernels have no fp16 path).
//!
//! Fed in chunks of 4 frames, one after another, each chunk's matmuls split over the pool
//! (measured in docs/runtimes.md, "candle").

use anyhow::Result;
use candle_core::{Device, Tensor};

use crate::model::folded::FoldedUNet;
use crate::model::ModelConfig;
use crate::onnx::OnnxModel;

pub struct CandleDenoiser {
    model: FoldedUNet,
    pool: rayon::ThreadPool,
    /// Frames per forward pass (bounds the im2col buffers: 16 frames of width 16 need ~40 MB).
    pub chunk: usize,
    /// Run a batch's chunks concurrently on the pool (each chunk's matmuls may split further).
    pub frame_parallel: bool,
}

impl CandleDenoiser {
    /// The model's weights at its precision (fp16 files run in f16).
    pub fn new(model: &OnnxModel, threads: usize) -> Result<Self> {
        Self::from_folded(
            model.folded.to_dtype(model.meta.precision.dtype())?,
            threads,
        )
    }

    pub fn from_folded(model: FoldedUNet, threads: usize) -> Result<Self> {
        Ok(CandleDenoiser {
            model,
            pool: rayon::ThreadPoolBuilder::new()
                .num_threads(threads.max(1))
                .build()?,
            chunk: 4,
            frame_parallel: false,
        })
    }
}

impl super::Network for CandleDenoiser {
    fn config(&self) -> &ModelConfig {
        &self.model.config
    }

    fn forward(&self, x: &[f32], n: usize, h: usize, w: usize) -> Result<Vec<f32>> {
        let cfg = &self.model.config;
        let c = cfg.in_channels();
        let dtype = self.model.dtype();
        let forward = |(start, b): (usize, usize)| -> Result<Vec<f32>> {
            let xs = Tensor::from_slice(
                &x[start * c * h * w..(start + b) * c * h * w],
                (b, c, h, w),
                &Device::Cpu,
            )?
            .to_dtype(dtype)?;
            let y = self.model.forward(&xs)?.to_dtype(candle_core::DType::F32)?;
            Ok(y.flatten_all()?.to_vec1::<f32>()?)
        };
        let starts: Vec<(usize, usize)> = super::chunks(n, self.chunk).collect();
        let parts: Vec<Vec<f32>> = if self.frame_parallel {
            use rayon::prelude::*;
            self.pool.install(|| {
                starts
                    .par_iter()
                    .map(|&s| forward(s))
                    .collect::<Result<_>>()
            })?
        } else {
            self.pool
                .install(|| starts.iter().map(|&s| forward(s)).collect::<Result<_>>())?
        };
        let out: Vec<f32> = parts.into_iter().flatten().collect();
        Ok(out)
    }
}
