//! The ONNX Runtime runtime, through `ort` with `load-dynamic`: nothing is downloaded at build
//! time; the `libonnxruntime.so.*` that the PyPI `onnxruntime` wheel ships in
//! `onnxruntime/capi/` is loaded at run time, from `ORT_DYLIB_PATH` or found through Python.
//!
//! Fed in chunks of [`OrtDenoiser::chunk`] = 8 frames (measured in docs/runtimes.md, "ONNX
//! Runtime"). A pooled kernel head's graph ends at its logits (`onnx::Layout::SplitHeadLogits`)
//! and the head runs here (`model::pooled_head`), as in the OpenVINO runtime
//! (docs/runtimes.md, "The pooled head outside OpenVINO").

use std::path::PathBuf;
use std::sync::{Mutex, OnceLock};

use anyhow::Result;
use ort::session::Session;
use ort::value::TensorRef;

use crate::error::UsageError;
use crate::model::ModelConfig;
use crate::onnx::{Layout, OnnxModel};

/// The one pip command that installs the library this runtime loads.
pub const INSTALL_HINT: &str = "python3 -m pip install onnxruntime==1.31.1";

/// Where `libonnxruntime.so.*` is: `ORT_DYLIB_PATH`, else next to Python's `onnxruntime`
/// package.
const LIBRARY: super::wheel::WheelLibrary = super::wheel::WheelLibrary {
    runtime: "ort",
    what: "ONNX Runtime library",
    env_var: "ORT_DYLIB_PATH",
    package: "onnxruntime",
    subdir: "capi",
    prefix: "libonnxruntime.so",
    install_hint: INSTALL_HINT,
};

/// Find `libonnxruntime.so.*` (see [`LIBRARY`]).
pub fn find_library() -> Result<PathBuf, UsageError> {
    super::wheel::find_wheel_library(&LIBRARY)
}

type Env = (ort::environment::Environment, PathBuf);
static ENV: OnceLock<Result<Env, String>> = OnceLock::new();

/// Load ONNX Runtime once per process; the environment and the library's path.
pub fn init() -> Result<(&'static ort::environment::Environment, PathBuf)> {
    let (env, path) = super::wheel::load_once(&ENV, &LIBRARY, |path| {
        let env = ort::init_from(path)
            .map_err(|e| e.to_string())?
            .with_name("lightspeed")
            .build()
            .map_err(|e| e.to_string())?;
        Ok((env, path.to_path_buf()))
    })?;
    Ok((env, path.clone()))
}

pub struct OrtDenoiser {
    config: ModelConfig,
    session: Mutex<Session>,
    /// Frames per `run` call.
    pub chunk: usize,
    /// The graph ends at a pooled kernel head's logits; the head runs on `pool`.
    logits: bool,
    /// `threads` threads for the head's frames.
    pool: rayon::ThreadPool,
}

impl OrtDenoiser {
    /// A session on the graph ORT runs best (see the module's comment).
    pub fn new(model: &OnnxModel, threads: usize) -> Result<Self> {
        Self::with_layout(model, threads, Layout::SplitHeadLogits)
    }

    /// [`Self::new`] with the graph chosen: `Canonical` is the file's own; `SplitHeadLogits`
    /// ends a pooled kernel head's graph at its logits (any other model's stays the file's).
    pub fn with_layout(model: &OnnxModel, threads: usize, layout: Layout) -> Result<Self> {
        use prost::Message;
        let logits = layout == Layout::SplitHeadLogits
            && crate::model::pooled_head::runs_here(&model.meta.config);
        let split;
        let bytes = if logits {
            split = crate::onnx::build_with(&model.folded, &model.meta, layout)?.encode_to_vec();
            &split
        } else {
            &model.bytes
        };
        let (env, _) = init()?;
        let session = Session::builder(env)
            .map_err(|e| anyhow::anyhow!("ort: {e}"))?
            .with_intra_threads(threads.max(1))
            .map_err(|e| anyhow::anyhow!("ort: {e}"))?
            .with_inter_threads(1)
            .map_err(|e| anyhow::anyhow!("ort: {e}"))?
            .commit_from_memory(bytes)
            .map_err(|e| anyhow::anyhow!("ort: loading the model: {e}"))?;
        Ok(OrtDenoiser {
            config: model.meta.config.clone(),
            session: Mutex::new(session),
            chunk: 8,
            logits,
            pool: rayon::ThreadPoolBuilder::new()
                .num_threads(threads.max(1))
                .build()?,
        })
    }
}

impl super::Network for OrtDenoiser {
    fn config(&self) -> &ModelConfig {
        &self.config
    }

    fn forward(&self, x: &[f32], n: usize, h: usize, w: usize) -> Result<Vec<f32>> {
        let c = self.config.in_channels();
        let mut out = Vec::with_capacity(n * 3 * h * w);
        let mut session = self.session.lock().expect("ort session lock");
        for (start, b) in super::chunks(n, self.chunk) {
            let xs = &x[start * c * h * w..(start + b) * c * h * w];
            let t = TensorRef::from_array_view(([b, c, h, w], xs))?;
            let outputs = session.run(ort::inputs!["input" => t])?;
            if self.logits {
                let cfg = &self.config;
                let n_out = crate::model::pooled_head::logit_planes(cfg, h, w).len();
                anyhow::ensure!(
                    outputs.len() == n_out,
                    "ort: the graph has {} outputs",
                    outputs.len()
                );
                let data = (0..n_out)
                    .map(|i| Ok(outputs[i].try_extract_tensor::<f32>()?.1))
                    .collect::<Result<Vec<_>>>()?;
                let at = out.len();
                out.resize(at + b * 3 * h * w, 0.0);
                let head = || {
                    crate::model::pooled_head::pooled_batch(
                        cfg,
                        "ort",
                        &data,
                        xs,
                        b,
                        h,
                        w,
                        &mut out[at..],
                    )
                };
                self.pool.install(head)?;
                continue;
            }
            let (_, y) = outputs["output"].try_extract_tensor::<f32>()?;
            anyhow::ensure!(
                y.len() == b * 3 * h * w,
                "ort: output has {} values",
                y.len()
            );
            out.extend_from_slice(y);
        }
        drop(session);
        Ok(out)
    }
}
