//! lightspeed: real-time denoising of low-resolution path-traced images with a tiny UNet.
//!
//! Stages, one module each (see README "Architecture"): [`data`] reads Blender's multilayer EXR
//! passes and assembles features; [`metrics`] holds PSNR; [`io`] the write-then-rename rule.

pub mod bench;
pub mod checkpoint;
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
