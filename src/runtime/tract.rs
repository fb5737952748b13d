//! The tract runtime (`tract-onnx`, pure Rust): the default, because it needs nothing but cargo.
//!
//! A plan per (batch, height, width), cached; one frame per call, a batch's frames split over
//! `threads` single-threaded workers (tract's own multithreaded matrix products are kept for
//! `frame_parallel = false`). fp16 runs, slowly, on a scalar kernel on x86
//! ([`super::caveat`]). Chosen by measurement: docs/runtimes.md ("tract"). A pooled kernel
//! head's graph ends at its logits (`onnx::Layout::SplitHeadLogits`) and the head runs here
//! (`model::pooled_head`), as in the OpenVINO runtime.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use anyhow::{Context, Result};
use tract_linalg::multithread::{multithread_tract_scope, Executor};
use tract_onnx::prelude::*;

use crate::model::ModelConfig;
use crate::onnx::{Layout, OnnxModel};

type Plan = Arc<TypedRunnableModel>;

pub struct TractDenoiser {
    config: ModelConfig,
    bytes: Vec<u8>,
    plans: Mutex<HashMap<(usize, usize, usize), Plan>>,
    executor: Executor,
    threads: usize,
    /// Frames per run (one plan per chunk size).
    pub chunk: usize,
    /// Split a batch's frames over `threads` single-threaded workers (true), or run one
    /// chunk at a time with tract's own multithreaded matrix products (false).
    pub frame_parallel: bool,
    /// The graph ends at a pooled kernel head's logits; the head runs after it, per frame.
    logits: bool,
}

impl TractDenoiser {
    /// A plan cache for the graph tract runs best (see the module's comment).
    pub fn new(model: &OnnxModel, threads: usize) -> Result<Self> {
        Self::with_layout(model, threads, Layout::SplitHeadLogits)
    }

    /// [`Self::new`] with the graph chosen: `Canonical` is the file's own; `SplitHeadLogits`
    /// ends a pooled kernel head's graph at its logits (any other model's stays the file's).
    pub fn with_layout(model: &OnnxModel, threads: usize, layout: Layout) -> Result<Self> {
        use prost::Message;
        let logits = layout == Layout::SplitHeadLogits
            && crate::model::pooled_head::runs_here(&model.meta.config);
        Ok(TractDenoiser {
            config: model.meta.config.clone(),
            bytes: if logits {
                crate::onnx::build_with(&model.folded, &model.meta, layout)?.encode_to_vec()
            } else {
                model.bytes.clone()
            },
            logits,
            plans: Mutex::new(HashMap::new()),
            executor: if threads > 1 {
                Executor::multithread(threads)
            } else {
                Executor::SingleThread
            },
            threads,
            chunk: 1,
            frame_parallel: true,
        })
    }

    fn plan(&self, n: usize, h: usize, w: usize) -> Result<Plan> {
        let mut plans = self.plans.lock().expect("tract plan cache");
        if let Some(p) = plans.get(&(n, h, w)) {
            return Ok(p.clone());
        }
        let c = self.config.in_channels();
        let plan = tract_onnx::onnx()
            .model_for_read(&mut self.bytes.as_slice())
            .context("tract: reading the model")?
            .with_input_fact(0, f32::fact([n, c, h, w]).into())?
            .into_optimized()
            .context("tract: optimising the model")?
            .into_runnable()?;
        plans.insert((n, h, w), plan.clone());
        Ok(plan)
    }
}

impl super::Network for TractDenoiser {
    fn config(&self) -> &ModelConfig {
        &self.config
    }

    fn forward(&self, x: &[f32], n: usize, h: usize, w: usize) -> Result<Vec<f32>> {
        let c = self.config.in_channels();
        let (per_in, per_out) = (c * h * w, 3 * h * w);
        let mut out = vec![0.0f32; n * per_out];
        // frames [s, e) of the batch into their slot of `out`
        let run_range = |s: usize, e: usize, dst: &mut [f32], exec: Executor| -> Result<()> {
            for (off, b) in super::chunks(e - s, self.chunk) {
                let start = s + off;
                let plan = self.plan(b, h, w)?;
                let t =
                    Tensor::from_shape(&[b, c, h, w], &x[start * per_in..(start + b) * per_in])?;
                let y = multithread_tract_scope(exec.clone(), || plan.run(tvec!(t.into())))
                    .context("tract: running the model")?;
                let o = (start - s) * per_out;
                let dst = &mut dst[o..o + b * per_out];
                if self.logits {
                    let data = y
                        .iter()
                        .map(|t| t.try_as_plain_ram()?.as_slice::<f32>())
                        .collect::<TractResult<Vec<_>>>()?;
                    let xs = &x[start * per_in..(start + b) * per_in];
                    crate::model::pooled_head::pooled_batch(
                        &self.config,
                        "tract",
                        &data,
                        xs,
                        b,
                        h,
                        w,
                        dst,
                    )?;
                    continue;
                }
                let view = y[0].to_plain_array_view::<f32>()?;
                for (d, v) in dst.iter_mut().zip(view.iter()) {
                    *d = *v;
                }
            }
            Ok(())
        };
        let workers = if self.frame_parallel {
            self.threads.clamp(1, n.max(1))
        } else {
            1
        };
        if workers <= 1 {
            let exec = if self.frame_parallel {
                Executor::SingleThread
            } else {
                self.executor.clone()
            };
            run_range(0, n, &mut out, exec)?;
        } else {
            let per = n.div_ceil(workers);
            std::thread::scope(|sc| -> Result<()> {
                let handles: Vec<_> = out
                    .chunks_mut(per * per_out)
                    .enumerate()
                    .map(|(k, dst)| {
                        let (s, e) = (k * per, ((k + 1) * per).min(n));
                        let run_range = &run_range;
                        sc.spawn(move || run_range(s, e, dst, Executor::SingleThread))
                    })
                    .collect();
                for h in handles {
                    h.join()
                        .map_err(|_| anyhow::anyhow!("tract: a worker panicked"))??;
                }
                Ok(())
            })?;
        }
        Ok(out)
    }
}
