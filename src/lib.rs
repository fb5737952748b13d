//! lightspeed: real-time denoising of low-resolution path-traced images with a tiny UNet.
//!
//! The library's modules, from the ground floor up (each imports only those below it;
//! `tests/architecture.rs` checks it):
//!
//! - [`error`], [`io`] (write to a temporary file, then rename), [`cpu`] (what this CPU can
//!   compute), [`kernels`] (the trainer's hand-written CPU kernels), [`metrics`] (PSNR, SSIM,
//!   ꟻLIP on clamped sRGB, and the one function that scores a set of views);
//! - [`data`]: Blender's multilayer EXR passes → features, datasets, splits, manifests;
//! - [`model`]: [`model::ModelConfig`] (the architecture's defaults), the layer table, the
//!   training tape, the HDR transforms;
//! - [`checkpoint`] (a training folder) and [`onnx`] (export, import, int8 calibration);
//! - [`runtime`]: tract, ONNX Runtime, candle and OpenVINO behind one trait;
//! - [`train`] (the schedule and recipe defaults, the training loop), [`denoise`] (files in,
//!   files out), [`fuzz`], [`temporal`] (reprojection along camera paths, temporal error),
//!   [`bench`] (speed, quality, OIDN rows, the timing helper) and [`study`] (several
//!   trainings in one table).
//!
//! The command-line interface (`src/cli/`) belongs to the binary, not to this library.

pub mod bench;
pub mod checkpoint;
pub mod cpu;
pub mod data;
pub mod denoise;
pub mod error;
pub mod fuzz;
pub mod io;
pub mod kernels;
pub mod metrics;
pub mod model;
pub mod onnx;
pub mod runtime;
pub mod study;
pub mod temporal;
pub mod train;

/// An error caused by the user's input (a bad file, flag or folder): the CLI exits with code 2.
/// Anything else is an internal failure (exit code 1).
pub fn is_user_error(e: &anyhow::Error) -> bool {
    e.chain()
        .any(|c| c.is::<data::DataError>() || c.is::<error::UsageError>())
}

/// The progress bar of every long job: message, bar, count, rate and ETA (drawn on stderr,
/// hidden when stderr is not a terminal).
pub fn progress_bar(len: u64, msg: &str) -> indicatif::ProgressBar {
    let pb = indicatif::ProgressBar::new(len);
    pb.set_style(
        indicatif::ProgressStyle::with_template(
            "{msg} [{bar:30}] {pos}/{len} ({per_sec}, ETA {eta})",
        )
        .expect("static template")
        .progress_chars("=> "),
    );
    pb.set_message(msg.to_string());
    pb
}
