//! A training folder's files, read and written in one place: `train` writes them, and
//! `onnx` (export), `runtime` (a folder given as `--model`), `study` and the CLI read them
//! through this module, so running a model never depends on the trainer (as OIDN's
//! `training/result.py` owns checkpoint I/O for both its `train.py` and `export.py`).
//!
//! Files (each written to a temporary file and renamed, [`crate::io::write_atomic`]):
//! - [`CONFIG`]: the [`ModelConfig`] (read back by export and inference);
//! - [`TRAIN_CONFIG`]: the full training configuration (`train::TrainConfig`);
//! - [`WEIGHTS`]: the weights (batch-norm running statistics included);
//! - [`CHECKPOINT`]: weights + Adam moments + epoch/step, one file so that it is always
//!   consistent; `train --resume` continues from it exactly;
//! - [`STATE`], [`LOG`]: per-epoch history; `val_psnr.png`, `train_loss.png`;
//! - [`REPORT`]: the final [`Report`] (test split PSNR of the noisy input and of the model).

use std::collections::HashMap;
use std::path::Path;

use anyhow::Result;
use candle_core::{DType, Device, Tensor};

use crate::error::UsageError;
use crate::model::{self, ModelConfig, UNet};

pub const CONFIG: &str = "config.json";
pub const TRAIN_CONFIG: &str = "train_config.json";
pub const WEIGHTS: &str = "model.safetensors";
pub const CHECKPOINT: &str = "checkpoint.safetensors";
pub const STATE: &str = "train_state.json";
pub const LOG: &str = "train_log.csv";
pub const REPORT: &str = "report.json";

/// The files a training folder owns: no export or other output may be written over them.
pub const OWN_FILES: [&str; 7] = [
    CONFIG,
    TRAIN_CONFIG,
    WEIGHTS,
    CHECKPOINT,
    STATE,
    LOG,
    REPORT,
];

/// The final report of a training run ([`REPORT`]).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Report {
    pub views: HashMap<String, usize>,
    pub test_psnr_noisy: Option<f64>,
    pub test_psnr_model: Option<f64>,
    pub best_val_psnr: f64,
    pub epochs_run: usize,
    pub wall_seconds: f64,
    pub train_images_per_s: f64,
}

/// A folder holds a trained model: [`CONFIG`] and [`WEIGHTS`].
pub fn is_training_dir(dir: &Path) -> bool {
    dir.join(CONFIG).is_file() && dir.join(WEIGHTS).is_file()
}

/// [`is_training_dir`], or one line saying what is missing.
pub fn check_training_dir(dir: &Path) -> Result<(), UsageError> {
    if is_training_dir(dir) {
        Ok(())
    } else {
        Err(UsageError(format!(
            "{}: not a training folder (needs {CONFIG} and {WEIGHTS})",
            dir.display()
        )))
    }
}

/// The folder's [`ModelConfig`], every field range-checked.
pub fn read_config(dir: &Path) -> Result<ModelConfig, UsageError> {
    let p = dir.join(CONFIG);
    let bad = |e: String| UsageError(format!("{}: {e}", p.display()));
    let text = std::fs::read_to_string(&p).map_err(|e| bad(e.to_string()))?;
    let config: ModelConfig = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
    config.validate().map_err(bad)?;
    Ok(config)
}

/// The final report, when the run finished and wrote one.
pub fn read_report(dir: &Path) -> Option<Report> {
    let text = std::fs::read_to_string(dir.join(REPORT)).ok()?;
    serde_json::from_str(&text).ok()
}

/// The final report of a finished run; a missing or unreadable one is bad input.
pub fn require_report(dir: &Path) -> Result<Report, UsageError> {
    let p = dir.join(REPORT);
    let text =
        std::fs::read_to_string(&p).map_err(|e| UsageError(format!("{}: {e}", p.display())))?;
    serde_json::from_str(&text).map_err(|e| UsageError(format!("{}: {e}", p.display())))
}

/// The dataset folder the model was trained on (`data` of [`TRAIN_CONFIG`]), when recorded.
pub fn training_data_dir(dir: &Path) -> Option<String> {
    let text = std::fs::read_to_string(dir.join(TRAIN_CONFIG)).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    v.get("data")?.as_str().map(String::from)
}

/// The trained UNet of a folder: [`CONFIG`] + [`WEIGHTS`] (inference needs nothing else).
pub fn load_model(dir: &Path, dev: &Device) -> Result<UNet> {
    let config = read_config(dir)?;
    let (model, mut varmap) = model::build(&config, 0, DType::F32, dev)?;
    let w = dir.join(WEIGHTS);
    varmap
        .load(&w)
        .map_err(|e| UsageError(format!("{}: {e}", w.display())))?;
    check_finite(&varmap, &w)?;
    Ok(model)
}

/// Every loaded tensor finite: a NaN weight is a damaged file, said at load time rather than
/// as a black image later.
pub fn check_finite(varmap: &candle_nn::VarMap, path: &Path) -> Result<()> {
    let data = varmap.data().lock().expect("varmap lock");
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let v = data[name].as_tensor().flatten_all()?.to_vec1::<f32>()?;
        if let Some(x) = v.iter().find(|x| !x.is_finite()) {
            return Err(UsageError(format!(
                "{}: tensor '{name}' holds a non-finite value ({x})",
                path.display()
            ))
            .into());
        }
    }
    Ok(())
}

/// Write `v` as pretty JSON, atomically.
pub fn save_json<T: serde::Serialize>(path: &Path, v: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(v)?;
    crate::io::write_atomic(path, |tmp| std::fs::write(tmp, text.as_bytes()))
}

/// Write named tensors as safetensors, atomically.
pub fn save_tensors(path: &Path, map: &HashMap<String, Tensor>) -> Result<()> {
    crate::io::write_atomic(path, |tmp| candle_core::safetensors::save(map, tmp))
}
