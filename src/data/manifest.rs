//! `manifest.csv`: one row per rendered view, written by `dataset/render_cycles.py`.

use std::collections::{BTreeMap, HashSet};
use std::fmt;
use std::path::Path;
use std::str::FromStr;

use super::features::Mat4;
use super::DataError;

/// The three splits; assigned by key point in the manifest.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Val,
    Test,
}

impl Split {
    pub const ALL: [Split; 3] = [Split::Train, Split::Val, Split::Test];
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }
}

impl fmt::Display for Split {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Split {
    type Err = DataError;
    fn from_str(s: &str) -> Result<Self, DataError> {
        match s {
            "train" => Ok(Split::Train),
            "val" | "validation" => Ok(Split::Val),
            "test" => Ok(Split::Test),
            other => Err(DataError::UnknownSplit(other.to_string())),
        }
    }
}

/// One manifest row. Column names are those of the render script's `MANIFEST_COLUMNS`.
#[derive(Debug, Clone, serde::Deserialize, serde::Serialize)]
pub struct Record {
    pub view: u32,
    /// The scene id within its family (0 for the plaza and for a user's .blend; manifests
    /// written before scenes existed have no column and read as 0).
    #[serde(default)]
    pub scene: u32,
    /// `plaza`, `random` or `blend` (absent in older manifests: `plaza`).
    #[serde(default = "default_family")]
    pub family: String,
    /// Key point id, unique within the family (the random family numbers them globally).
    pub point: u32,
    pub height_index: u32,
    pub angle_index: u32,
    pub height_m: f32,
    pub yaw_deg: f32,
    pub pitch_deg: f32,
    pub split: String,
    pub m00: f32,
    pub m01: f32,
    pub m02: f32,
    pub m03: f32,
    pub m10: f32,
    pub m11: f32,
    pub m12: f32,
    pub m13: f32,
    pub m20: f32,
    pub m21: f32,
    pub m22: f32,
    pub m23: f32,
    pub m30: f32,
    pub m31: f32,
    pub m32: f32,
    pub m33: f32,
    pub spp_noisy: u32,
    pub spp_ref: u32,
    /// Samples per pixel of the clean aux layer in the noisy file (`--clean-aux N`; 0 or
    /// absent in older manifests: none).
    #[serde(default)]
    pub spp_aux: u32,
    pub seconds_noisy: f64,
    pub seconds_ref: f64,
    pub noisy_file: String,
    pub ref_file: String,
    /// A camera path's id (`render_cycles.py --sequence`; absent for the views of a sweep).
    #[serde(default)]
    pub path: Option<u32>,
    /// The frame's index along its path.
    #[serde(default)]
    pub frame: Option<u32>,
    /// The camera's horizontal field of view, degrees (written with sequences, whose
    /// reprojection needs it).
    #[serde(default)]
    pub fov_deg: Option<f32>,
}

/// Columns a folder may lack (read as absent): a camera path's, which only sequence folders
/// have, so that `dataset merge` takes a sequence folder beside a frames folder (their rows
/// get these cells empty).
pub const OPTIONAL_COLUMNS: [&str; 3] = ["path", "frame", "fov_deg"];

/// Whether a family of the manifest's `family` column is split by scene (a family of many
/// scenes: `random`, `structured`) rather than by key point (`plaza`, a user's `blend`).
pub fn split_by_scene(family: &str) -> bool {
    SCENE_FAMILIES.contains(&family)
}

/// The families of many scenes that `render_cycles.py` renders, split by scene.
pub const SCENE_FAMILIES: [&str; 2] = ["random", "structured"];

fn default_family() -> String {
    "plaza".to_string()
}

impl Record {
    /// The camera-to-world matrix, row-major.
    pub fn camera(&self) -> Mat4 {
        [
            [self.m00, self.m01, self.m02, self.m03],
            [self.m10, self.m11, self.m12, self.m13],
            [self.m20, self.m21, self.m22, self.m23],
            [self.m30, self.m31, self.m32, self.m33],
        ]
    }
}

/// Read and check a manifest: parseable rows, known splits, unique view ids, every key point
/// in exactly one split, and every scene of the random family too.
pub fn read(path: &Path) -> Result<Vec<(Record, Split)>, DataError> {
    let err = |msg: String| DataError::Manifest {
        path: path.to_path_buf(),
        msg,
    };
    let mut rdr = csv::Reader::from_path(path).map_err(|e| err(e.to_string()))?;
    let mut rows = Vec::new();
    for (i, row) in rdr.deserialize::<Record>().enumerate() {
        rows.push(row.map_err(|e| err(format!("row {}: {e}", i + 2)))?);
    }
    check(path, rows)
}

/// The integrity rules of [`read`] on rows already parsed (row numbers count from 2, as in
/// the file); `path` names the manifest in the errors.
pub fn check(path: &Path, rows: Vec<Record>) -> Result<Vec<(Record, Split)>, DataError> {
    let err = |msg: String| DataError::Manifest {
        path: path.to_path_buf(),
        msg,
    };
    let mut out = Vec::new();
    let mut ids = HashSet::new();
    let mut point_split: BTreeMap<(String, u32), Split> = BTreeMap::new();
    let mut scene_split: BTreeMap<(String, u32), Split> = BTreeMap::new();
    for (i, rec) in rows.into_iter().enumerate() {
        let line = i + 2;
        let split: Split = rec
            .split
            .parse()
            .map_err(|_| err(format!("row {line}: unknown split '{}'", rec.split)))?;
        if !ids.insert(rec.view) {
            return Err(err(format!("row {line}: view {} listed twice", rec.view)));
        }
        // the random and structured families are split by scene; the plaza and a user's
        // .blend are one scene each, split by key point
        if split_by_scene(&rec.family) {
            if let Some(prev) = scene_split.insert((rec.family.clone(), rec.scene), split) {
                if prev != split {
                    return Err(err(format!(
                        "row {line}: scene {} ({}) is in both the {prev} and the {split} split",
                        rec.scene, rec.family
                    )));
                }
            }
        }
        if let Some(prev) = point_split.insert((rec.family.clone(), rec.point), split) {
            if prev != split {
                return Err(err(format!(
                    "row {line}: key point {} is in both the {prev} and the {split} split",
                    rec.point
                )));
            }
        }
        out.push((rec, split));
    }
    Ok(out)
}
