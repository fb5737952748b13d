//! Errors every layer can return, at the bottom of the house: nothing here imports another
//! module of the crate, so `data`, `model`, `onnx`, `runtime`, `train` and `bench` depend on
//! it without depending on the CLI.

/// Bad input — a bad flag value or combination, a file that is not what it should be (exit
/// code 2, one line). Anything else that fails is a bug (exit code 1).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct UsageError(pub String);
