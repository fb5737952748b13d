//! A dataset folder: its views (noisy render, reference, camera), splits and loading.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::exr::{read_passes, PassImage};
use super::features::{self, FeatureList, Mat4, SanitizeStats};
use super::manifest;
pub use super::manifest::Split;
use super::DataError;

/// How much of a dataset one split holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct SplitCount {
    pub views: usize,
    pub points: usize,
    pub scenes: usize,
}

/// One view of a dataset.
#[derive(Debug, Clone)]
pub struct View {
    /// The view id of the manifest, or the index in the folder listing without one.
    pub id: u32,
    pub point: Option<u32>,
    pub split: Option<Split>,
    pub noisy: PathBuf,
    pub reference: Option<PathBuf>,
    pub camera: Option<Mat4>,
    pub record: Option<manifest::Record>,
}

/// A loaded view: the input features (C×H×W) and the reference (3×H×W) when there is one.
#[derive(Debug, Clone)]
pub struct Sample {
    pub width: usize,
    pub height: usize,
    pub input: Vec<f32>,
    pub target: Option<Vec<f32>>,
    pub stats: SanitizeStats,
}

#[derive(Debug, Clone)]
pub struct Dataset {
    pub dir: PathBuf,
    pub views: Vec<View>,
    pub has_manifest: bool,
}

impl Dataset {
    /// Open a folder: with `manifest.csv`, the views it lists (each file must exist); without,
    /// every `*.exr` in it (`NAME.noisy.exr` paired with `NAME.ref.exr` where present).
    pub fn open(dir: &Path) -> Result<Dataset, DataError> {
        let io = |e| DataError::Io {
            path: dir.to_path_buf(),
            source: e,
        };
        let meta = std::fs::metadata(dir).map_err(io)?;
        if !meta.is_dir() {
            return Err(DataError::Io {
                path: dir.to_path_buf(),
                source: std::io::Error::new(std::io::ErrorKind::InvalidInput, "not a folder"),
            });
        }
        let manifest_path = dir.join("manifest.csv");
        let mut views = Vec::new();
        let has_manifest = manifest_path.is_file();
        if has_manifest {
            for (rec, split) in manifest::read(&manifest_path)? {
                let noisy = dir.join(&rec.noisy_file);
                let reference = dir.join(&rec.ref_file);
                for f in [&noisy, &reference] {
                    if !f.is_file() {
                        return Err(DataError::Manifest {
                            path: manifest_path.clone(),
                            msg: format!(
                                "view {} lists {} which does not exist",
                                rec.view,
                                f.display()
                            ),
                        });
                    }
                }
                views.push(View {
                    id: rec.view,
                    point: Some(rec.point),
                    split: Some(split),
                    noisy,
                    reference: Some(reference),
                    camera: Some(rec.camera()),
                    record: Some(rec),
                });
            }
        } else {
            let mut names: Vec<PathBuf> = std::fs::read_dir(dir)
                .map_err(io)?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| {
                    p.is_file()
                        && p.extension()
                            .and_then(|e| e.to_str())
                            .map(|e| e.eq_ignore_ascii_case("exr"))
                            == Some(true)
                })
                .collect();
            names.sort();
            for p in &names {
                let name = p.file_name().and_then(|n| n.to_str()).unwrap_or_default();
                if name.ends_with(".ref.exr") {
                    continue;
                }
                let reference = name
                    .strip_suffix(".noisy.exr")
                    .map(|stem| dir.join(format!("{stem}.ref.exr")))
                    .filter(|r| r.is_file());
                views.push(View {
                    id: views.len() as u32,
                    point: None,
                    split: None,
                    noisy: p.clone(),
                    reference,
                    camera: None,
                    record: None,
                });
            }
        }
        if views.is_empty() && has_manifest {
            return Err(DataError::Manifest {
                path: manifest_path,
                msg: "lists no views".into(),
            });
        }
        if views.is_empty() {
            return Err(DataError::NoViews {
                dir: dir.to_path_buf(),
            });
        }
        Ok(Dataset {
            dir: dir.to_path_buf(),
            views,
            has_manifest,
        })
    }

    /// The views of one split (all views when `split` is None); an error when there are none.
    pub fn split(&self, split: Option<Split>) -> Result<Vec<&View>, DataError> {
        let v: Vec<&View> = self
            .views
            .iter()
            .filter(|v| split.is_none() || v.split == split)
            .collect();
        if v.is_empty() {
            return Err(DataError::EmptySplit {
                dir: self.dir.clone(),
                split: split.map(|s| s.name()).unwrap_or("all").to_string(),
            });
        }
        Ok(v)
    }

    /// Views, key points and scenes per split.
    pub fn split_counts(&self) -> BTreeMap<Split, SplitCount> {
        self.split_counts_of(None)
    }

    /// The scene families of the manifest (`family` column: plaza, blend, random,
    /// structured), sorted.
    pub fn families(&self) -> Vec<String> {
        let mut f: Vec<String> = self
            .views
            .iter()
            .filter_map(|v| v.record.as_ref().map(|r| r.family.clone()))
            .collect();
        f.sort_unstable();
        f.dedup();
        f
    }

    /// Views, key points and scenes per split of one family (None: all).
    pub fn split_counts_of(&self, family: Option<&str>) -> BTreeMap<Split, SplitCount> {
        let mut out = BTreeMap::new();
        for s in Split::ALL {
            let views: Vec<&View> = self
                .views
                .iter()
                .filter(|v| v.split == Some(s))
                .filter(|v| {
                    family.is_none() || v.record.as_ref().map(|r| r.family.as_str()) == family
                })
                .collect();
            let distinct = |key: &dyn Fn(&manifest::Record) -> (String, u32)| {
                let mut k: Vec<(String, u32)> = views
                    .iter()
                    .filter_map(|v| v.record.as_ref())
                    .map(key)
                    .collect();
                k.sort_unstable();
                k.dedup();
                k.len()
            };
            out.insert(
                s,
                SplitCount {
                    views: views.len(),
                    points: distinct(&|r| (r.family.clone(), r.point)),
                    scenes: distinct(&|r| (r.family.clone(), r.scene)),
                },
            );
        }
        out
    }
}

/// Load a view's features and, if `with_target`, its reference. `expect` (width, height) makes
/// a differing resolution an error that names the file.
pub fn load_view(
    view: &View,
    features: &FeatureList,
    with_target: bool,
    expect: Option<(usize, usize)>,
) -> Result<Sample, DataError> {
    let noisy = read_passes(&view.noisy)?;
    check_size(&noisy, expect)?;
    let (input, mut stats) = features::assemble(&noisy, features, view.camera.as_ref())?;
    let target = if with_target {
        let rpath = view
            .reference
            .clone()
            .ok_or_else(|| DataError::NoReference {
                path: view.noisy.clone(),
                expected: view.noisy.with_extension("").with_extension("ref.exr"),
            })?;
        let r = read_passes(&rpath)?;
        check_size(&r, Some((noisy.width, noisy.height)))?;
        let (t, st) = features::reference_rgb(&r)?;
        stats.add(st);
        Some(t)
    } else {
        None
    };
    Ok(Sample {
        width: noisy.width,
        height: noisy.height,
        input,
        target,
        stats,
    })
}

fn check_size(img: &PassImage, expect: Option<(usize, usize)>) -> Result<(), DataError> {
    match expect {
        Some((w, h)) if (w, h) != (img.width, img.height) => Err(DataError::Resolution {
            path: img.path.clone(),
            got_w: img.width,
            got_h: img.height,
            want_w: w,
            want_h: h,
        }),
        _ => Ok(()),
    }
}

/// Value range and sanitising counts of one pass over a dataset.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PassSummary {
    /// Files that have this pass.
    pub files: usize,
    pub channels: Vec<String>,
    pub min: f32,
    pub max: f32,
    pub mean: f64,
    pub sanitized: SanitizeStats,
    #[serde(skip)]
    count: u64,
}

impl PassSummary {
    fn new() -> Self {
        PassSummary {
            files: 0,
            channels: vec![],
            min: f32::INFINITY,
            max: f32::NEG_INFINITY,
            mean: 0.0,
            sanitized: SanitizeStats::default(),
            count: 0,
        }
    }
}

/// Add one file's passes to `summary` (key: "noisy/<pass>" or "ref/<pass>"). Returns the file's
/// resolution.
pub fn summarize_file(
    img: &PassImage,
    kind: &str,
    summary: &mut BTreeMap<String, PassSummary>,
) -> (usize, usize) {
    for (name, pass) in &img.passes {
        let s = summary
            .entry(format!("{kind}/{name}"))
            .or_insert_with(PassSummary::new);
        s.files += 1;
        if s.channels.is_empty() {
            s.channels = pass.channels.keys().cloned().collect();
        }
        let rule = features::rule_for_pass(name);
        let mut sum = 0.0f64;
        let mut n = 0u64;
        for v in pass.channels.values().flatten() {
            let v = match rule {
                Some(r) => features::sanitize(*v, r, &mut s.sanitized),
                None => {
                    if !v.is_finite() {
                        s.sanitized.nonfinite += 1;
                        continue;
                    }
                    *v
                }
            };
            s.min = s.min.min(v);
            s.max = s.max.max(v);
            sum += f64::from(v);
            n += 1;
        }
        let total = s.count + n;
        if total > 0 {
            s.mean = (s.mean * s.count as f64 + sum) / total as f64;
        }
        s.count = total;
    }
    (img.width, img.height)
}
