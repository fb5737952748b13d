//! Reading a model: an ONNX file, a training folder (exported in memory), or the default
//! model's copy built into the binary.

use std::path::{Path, PathBuf};

use anyhow::Result;

use crate::onnx::{OnnxModel, Precision};

/// Read a model: an ONNX file from `export-onnx`, or a training folder (config.json +
/// model.safetensors), exported in memory. With a `precision` other than the file's, the
/// weights are re-exported in memory at that precision (from fp16 weights, fp32 is exact
/// widening of the float16 values); int8 needs a calibrated file, which the shipped tiers
/// have beside their fp32 files.
pub fn load_model(path: &Path, precision: Option<Precision>) -> Result<OnnxModel> {
    if path.is_dir() {
        crate::checkpoint::check_training_dir(path)?;
        if precision == Some(Precision::Int8) {
            return Err(int8_needs_a_file(path).into());
        }
        return crate::onnx::export_training_dir(path, precision.unwrap_or(Precision::Fp32));
    }
    let m = match builtin_bytes(path) {
        Some(b) => crate::onnx::parse(b.to_vec(), path)?,
        None => crate::onnx::load(path)?,
    };
    match precision {
        Some(Precision::Int8) if m.meta.precision != Precision::Int8 => match shipped_int8_of(path)
        {
            Some(int8) => load_model(&int8, precision),
            None => Err(int8_needs_a_file(path).into()),
        },
        Some(p) if p != m.meta.precision => {
            let meta = crate::onnx::Metadata {
                precision: p,
                ..m.meta.clone()
            };
            crate::onnx::export(&m.folded, &meta)
        }
        _ => Ok(m),
    }
}

/// The calibrated int8 file shipped beside `path` when `path` is a shipped tier's fp32 file
/// (the checkout's or the built-in copy), the one place int8 finds it, so that every command
/// and API that runs a tier at int8 runs it: the file next to it, else the built-in copy.
fn shipped_int8_of(path: &Path) -> Option<PathBuf> {
    let int8 = [
        (DEFAULT_MODEL, DEFAULT_MODEL_INT8),
        (HIGH_MODEL, HIGH_MODEL_INT8),
    ]
    .into_iter()
    .find(|(f, _)| path.ends_with(f))?
    .1;
    let beside = path.with_file_name(Path::new(int8).file_name()?);
    if beside.is_file() || builtin_bytes(&beside).is_some() {
        Some(beside)
    } else {
        builtin_path(int8)
    }
}

fn int8_needs_a_file(path: &Path) -> crate::error::UsageError {
    crate::error::UsageError(format!(
        "{}: int8 runs a calibrated int8 file; make one with `lightspeed export-onnx \
         --checkpoint DIR --precision int8 --calibrate DATA --out FILE` and pass it as --model",
        path.display()
    ))
}

/// The default model's name: the one place it is written (its files, built-in copy, the fast
/// tier and the CLI's default all follow it). It is the fastest shipped model at or above OIDN
/// high's PSNR and ꟻLIP on the held-out scenes of both families.
macro_rules! default_model {
    () => {
        "rs-d3w16-k3s4-pooled-detail"
    };
}

/// The high tier's model's name (its files and built-in copy follow it).
macro_rules! high_model {
    () => {
        "rs-d3w16-k5s4-pooled-detail"
    };
}

/// The default model: depth 3, widths 16, 32, 64, 128, a 3×3 kernel head at four scales of a
/// pooled pyramid (scale s filtered at 1/2^s resolution) and the albedo detail after it,
/// trained on the random and the structured family with 1-spp aux (models/README.md has its
/// card); also built into the binary.
pub const DEFAULT_MODEL: &str = concat!("models/", default_model!(), ".onnx");
/// The same model exported in fp16.
pub const DEFAULT_MODEL_FP16: &str = concat!("models/", default_model!(), ".fp16.onnx");

/// The default's int8 file (`export-onnx --precision int8 --calibrate data/calib-mix`: 64
/// training frames of both families, 7-bit weights), what int8 runs for the default
/// ([`load_model`]; OpenVINO int8 is the default's fastest row on the Zen 5 EPYC;
/// models/README.md); also built into the binary.
pub const DEFAULT_MODEL_INT8: &str = concat!("models/", default_model!(), ".int8.onnx");

/// The high tier's model: the default's design with 5×5 taps (the default until the night of
/// 2026-12-24), 0.10–0.15 dB above it on the held-out scenes and slower (models/README.md has
/// its card); also built into the binary.
pub const HIGH_MODEL: &str = concat!("models/", high_model!(), ".onnx");
/// The high tier's int8 file, calibrated as the default's.
pub const HIGH_MODEL_INT8: &str = concat!("models/", high_model!(), ".int8.onnx");

/// The default until 2026-12-24, `mixed-k9s2-w32` (431 MFLOP per frame, one level at full
/// resolution): behind the default on the held-out random sample and structured test scenes
/// (level on 12 more random ones) and slower, 0.03 dB ahead of it on the plaza scene it
/// trained on. Kept for `--model`, as the clean-aux model's
/// parent and as the start of the fine-tuning measurements (docs/training.md); not built in.
pub const PREVIOUS_DEFAULT_MODEL: &str = "models/mixed-k9s2-w32.onnx";

/// The model for clean aux buffers (a G-buffer's, or `render_cycles.py --clean-aux N`'s):
/// [`PREVIOUS_DEFAULT_MODEL`] fine-tuned on clean aux with the albedo in its filter's path
/// (`demod`); what `--aux clean` runs when no `--model` is given (models/README.md has its
/// card). Fed 1-spp aux it is about 2 dB worse than either default, so it is never picked for
/// them.
pub const CLEAN_AUX_MODEL: &str = "models/mixed-k9s2-w32-demod-clean.onnx";
/// The same model exported in fp16.
pub const CLEAN_AUX_MODEL_FP16: &str = "models/mixed-k9s2-w32-demod-clean.fp16.onnx";

/// The shipped model for `aux` buffers at `precision` (fp16 picks the fp16 file): the
/// default for 1-spp aux, [`CLEAN_AUX_MODEL`] for clean ones.
pub fn shipped_for(aux: crate::data::AuxSource, fp16: bool) -> &'static str {
    match (aux, fp16) {
        (crate::data::AuxSource::Noisy, false) => DEFAULT_MODEL,
        (crate::data::AuxSource::Noisy, true) => DEFAULT_MODEL_FP16,
        (crate::data::AuxSource::Clean, false) => CLEAN_AUX_MODEL,
        (crate::data::AuxSource::Clean, true) => CLEAN_AUX_MODEL_FP16,
    }
}

/// A quality tier, as OIDN users know them (`--quality fast|high`): each is a shipped model in
/// `models/`, named by what it is; [`Quality::model`] is the one place a tier's file is named.
/// Both are the same trunk (depth 3, widths 16..128) and differ in the kernel head's taps:
/// 3×3 (fast, the default) or 5×5 (high). A wider trunk of the same design is no `high` of
/// its own: widths 20..160 run at 0.97× OIDN fast on the Zen 5 (docs/experiments.md, "The
/// albedo-detail front"), under the tier's 1.5× floor, for +0.2 dB at a short schedule.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Quality {
    /// The fastest shipped model at OIDN high's PSNR and ꟻLIP on the held-out scenes of both
    /// families: the default model (models/rs-d3w16-k3s4-pooled-detail.onnx), a multi-scale
    /// UNet with a pooled 3×3 kernel pyramid and the albedo detail (docs/experiments.md, "The
    /// albedo's detail after the kernel head"). It misses the tier's 8×-OIDN-fast target; the
    /// card says by how much. Trained on 1-spp aux only, so `--aux clean` has no fast model.
    Fast,
    /// The best shipped model at OIDN fast's frames/s or above: the same design with 5×5 taps
    /// (models/rs-d3w16-k5s4-pooled-detail.onnx); with `--aux clean`, the clean-aux model.
    High,
}

/// The fast tier's model: the default (a tier is resolved to its fp32 file; other precisions
/// are exported from it in memory).
pub const FAST_MODEL: &str = DEFAULT_MODEL;

/// The recurrent model's name (a widened fast tier of an earlier day, so not derived from
/// `default_model!`).
macro_rules! recurrent_model {
    () => {
        "rs-d3w16-k5s4-pooled-rec"
    };
}

/// The recurrent model for camera paths: the fast tier widened by the warped previous output
/// and its mask (`model::recurrent`) and fine-tuned on random-family paths with the temporal
/// term (models/README.md has its card). What `denoise --sequence` runs without `--model`,
/// `--quality` or `--aux clean`; built into the binary.
pub const RECURRENT_MODEL: &str = concat!("models/", recurrent_model!(), ".onnx");

/// Why `--quality fast --aux clean` has no model.
const NO_CLEAN_FAST_TIER: &str = "no fast model is trained on clean aux buffers; use --quality \
     high (or no --quality) with --aux clean, or --model";

impl Quality {
    /// The tier's shipped ONNX file (relative to the checkout) for 1-spp aux, or why there is
    /// none.
    pub fn model(self) -> std::result::Result<&'static str, &'static str> {
        self.model_for(crate::data::AuxSource::Noisy)
    }
    /// The tier's shipped ONNX file for `aux` buffers, or why there is none.
    pub fn model_for(
        self,
        aux: crate::data::AuxSource,
    ) -> std::result::Result<&'static str, &'static str> {
        match (self, aux) {
            (Quality::Fast, crate::data::AuxSource::Noisy) => Ok(FAST_MODEL),
            (Quality::Fast, crate::data::AuxSource::Clean) => Err(NO_CLEAN_FAST_TIER),
            (Quality::High, crate::data::AuxSource::Noisy) => Ok(HIGH_MODEL),
            (Quality::High, crate::data::AuxSource::Clean) => Ok(CLEAN_AUX_MODEL),
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Quality::Fast => "fast",
            Quality::High => "high",
        }
    }
}

/// The file of `quality`: the checkout's (the working directory's, or the checkout this
/// binary sits in), else the copy built into the binary; a tier without a model, or whose file
/// is missing, is a usage error that says so.
pub fn tier_path(quality: Quality) -> Result<PathBuf> {
    tier_path_for(quality, crate::data::AuxSource::Noisy)
}

/// [`tier_path`] for `aux` buffers: the tier's model trained on that kind.
pub fn tier_path_for(quality: Quality, aux: crate::data::AuxSource) -> Result<PathBuf> {
    let q = quality.name();
    let name = quality
        .model_for(aux)
        .map_err(|why| crate::error::UsageError(format!("--quality {q}: {why}")))?;
    shipped_path(name).ok_or_else(|| {
        crate::error::UsageError(format!(
            "--quality {q}: its model {name} is missing (a checkout without it, or a \
                 binary built without it); pass --model"
        ))
        .into()
    })
}

/// Where the shipped model `name` (relative to the checkout) is: the checkout's file (the
/// working directory's, or the checkout this binary sits in), else the copy built into the
/// binary, else none.
pub fn shipped_path(name: &str) -> Option<PathBuf> {
    crate::runtime::find_shipped(name)
        .filter(|p| p.is_file())
        .or_else(|| builtin_path(name))
}

/// The shipped default models (1-spp aux, which the fast tier runs, and clean aux), the high
/// tier's, both tiers' int8 files and the recurrent model, built into the binary (an
/// installed `lightspeed` has no `models/` folder beside it): its name, as
/// `BUILTIN/models/...`, and bytes.
pub const BUILTIN: &str = "<built-in>";
const BUILTIN_MODELS: [(&str, &[u8]); 8] = [
    (
        DEFAULT_MODEL,
        include_bytes!(concat!("../../models/", default_model!(), ".onnx")),
    ),
    (
        DEFAULT_MODEL_FP16,
        include_bytes!(concat!("../../models/", default_model!(), ".fp16.onnx")),
    ),
    (
        DEFAULT_MODEL_INT8,
        include_bytes!(concat!("../../models/", default_model!(), ".int8.onnx")),
    ),
    (
        HIGH_MODEL,
        include_bytes!(concat!("../../models/", high_model!(), ".onnx")),
    ),
    (
        HIGH_MODEL_INT8,
        include_bytes!(concat!("../../models/", high_model!(), ".int8.onnx")),
    ),
    (
        CLEAN_AUX_MODEL,
        include_bytes!("../../models/mixed-k9s2-w32-demod-clean.onnx"),
    ),
    (
        CLEAN_AUX_MODEL_FP16,
        include_bytes!("../../models/mixed-k9s2-w32-demod-clean.fp16.onnx"),
    ),
    (
        RECURRENT_MODEL,
        include_bytes!(concat!("../../models/", recurrent_model!(), ".onnx")),
    ),
];

/// The built-in copy of `rel` (one of the default model's files), as a path that
/// [`load_model`] reads from the binary.
pub fn builtin_path(rel: &str) -> Option<PathBuf> {
    BUILTIN_MODELS
        .iter()
        .any(|(n, _)| *n == rel)
        .then(|| Path::new(BUILTIN).join(rel))
}

fn builtin_bytes(path: &Path) -> Option<&'static [u8]> {
    let rel = path.strip_prefix(BUILTIN).ok()?;
    BUILTIN_MODELS
        .iter()
        .find(|(n, _)| Path::new(n) == rel)
        .map(|(_, b)| *b)
}
