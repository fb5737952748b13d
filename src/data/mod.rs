//! Data stage: Blender multilayer EXR passes → features → dataset views and splits.
//!
//! - [`exr`]: read both Blender layouts into named passes;
//! - [`features`]: the feature table, sanitising rules, tensor assembly;
//! - [`manifest`]: `manifest.csv` written by `dataset/render_cycles.py`;
//! - [`dataset`]: a folder of views, its splits, loading, and the `dataset info` summary;
//! - [`frames`]: the one frame loader (bench, eval, calibration, training);
//! - [`preview`]: contact sheets;
//! - [`summary`]: what `dataset info` reports;
//! - [`spread_evenly`]: the one way a `--limit` picks views.

pub mod dataset;
pub mod exr;
pub mod features;
pub mod frames;
pub mod manifest;
pub mod merge;
pub mod preview;
pub mod summary;

use std::path::PathBuf;

pub use dataset::{Dataset, Sample, Split, SplitCount, View};
pub use exr::{read_passes, PassImage};
pub use features::AuxSource;
pub use features::{Feature, FeatureList, SanitizeStats};
pub use frames::{load_frames, Frames};

/// At most `n` of `items` (all when `n` is 0 or covers them), spread evenly from first to
/// last: view ids are point-major (and scene-major), so the first `n` would be a few key
/// points or scenes. Every `--limit`, `--count`, `--max-train-views` and `--calib-frames` picks
/// views this way.
pub fn spread_evenly<T: Clone>(items: &[T], n: usize) -> Vec<T> {
    if n == 0 || n >= items.len() {
        return items.to_vec();
    }
    (0..n).map(|i| items[i * items.len() / n].clone()).collect()
}

/// Everything that can be wrong with a dataset; every variant names the file at fault and is
/// a user-input error (the CLI exits with code 2).
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: not a readable EXR file: {msg}", path.display())]
    BadExr { path: PathBuf, msg: String },
    #[error("{}: missing pass '{pass}' (passes in this file: {})", path.display(), found.join(", "))]
    MissingPass {
        path: PathBuf,
        pass: String,
        found: Vec<String>,
    },
    #[error("{}: pass '{pass}' has no channel '{channel}' (channels: {})", path.display(), found.join(", "))]
    MissingChannel {
        path: PathBuf,
        pass: String,
        channel: String,
        found: Vec<String>,
    },
    #[error("{}: resolution {got_w}x{got_h} differs from the dataset's {want_w}x{want_h}", path.display())]
    Resolution {
        path: PathBuf,
        got_w: usize,
        got_h: usize,
        want_w: usize,
        want_h: usize,
    },
    #[error("{}: {w}x{h} is not a multiple of {multiple} (2^depth)", path.display())]
    Multiple {
        path: PathBuf,
        w: usize,
        h: usize,
        multiple: usize,
    },
    #[error("{}: {msg}", path.display())]
    Manifest { path: PathBuf, msg: String },
    #[error("{}: no views in the '{split}' split", dir.display())]
    EmptySplit { dir: PathBuf, split: String },
    #[error("{}: no EXR views found (expected *.noisy.exr / *.ref.exr, or any Blender multilayer *.exr)", dir.display())]
    NoViews { dir: PathBuf },
    #[error("{}: no reference render for this view (expected {})", path.display(), expected.display())]
    NoReference { path: PathBuf, expected: PathBuf },
    #[error("{}: feature 'relnormal' needs the camera matrix from manifest.csv, and this view has none", .0.display())]
    NoCamera(PathBuf),
    #[error("{}: no clean aux passes (view layer '{}'; render them with render_cycles.py --clean-aux N, or read this file's own 1-spp aux with --aux noisy)", .0.display(), exr::CLEAN_AUX_LAYER)]
    NoCleanAux(PathBuf),
    #[error("{}: pass '{pass}' holds {count} NaN values: an aux buffer must be finite (the renderer or engine wrote a broken pass; NaN in the colour is set to 0)", .path.display())]
    NanInAux {
        path: PathBuf,
        pass: String,
        count: usize,
    },
    #[error("unknown aux source '{0}' (known: noisy, clean)")]
    UnknownAux(String),
    #[error("unknown feature '{0}' (known: rgb, albedo, roughness, roughness_aov, normal, relnormal, depth)")]
    UnknownFeature(String),
    #[error("feature '{0}' is listed twice")]
    DuplicateFeature(String),
    #[error("unknown split '{0}' (known: train, val, test, all)")]
    UnknownSplit(String),
}
