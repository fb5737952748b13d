//! lightspeed: real-time denoising of low-resolution path-traced images with a tiny UNet.
//!
//! Stages, one module each (see README "Architecture"): [`data`] reads Blender's multilayer EXR
//! passes and assembles features; [`metrics`] holds PSNR; [`io`] the write-then-rename rule.

pub mod cli;
pub mod data;
pub mod denoise;
pub mod io;
pub mod metrics;
pub mod model;
pub mod runtime;
pub mod train;

/// An error caused by the user's input (a bad file, flag or folder): the CLI exits with code 2.
/// Anything else is an internal failure (exit code 1).
pub fn is_user_error(e: &anyhow::Error) -> bool {
    e.chain()
        .any(|c| c.is::<data::DataError>() || c.is::<cli::UsageError>())
}
