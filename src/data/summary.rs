//! The summary of a folder of views that `lightspeed dataset info` prints: views per split,
//! spp, render time, passes and their value ranges, sanitised values, supported features.

use std::collections::BTreeMap;
use std::path::PathBuf;

use super::dataset::{summarize_file, PassSummary, SplitCount};
use super::{
    features, read_passes, spread_evenly, DataError, Dataset, Feature, FeatureList, SanitizeStats,
};

/// What `lightspeed dataset info` reports about a folder of views (also its `--json`).
#[derive(Debug, serde::Serialize)]
pub struct Summary {
    pub dir: PathBuf,
    pub views: usize,
    pub views_read: usize,
    pub manifest: bool,
    pub resolution: (usize, usize),
    pub splits: BTreeMap<String, SplitCount>,
    /// The same per scene family (manifest's `family` column), when the manifest has one.
    pub families: BTreeMap<String, BTreeMap<String, SplitCount>>,
    pub spp_noisy: Vec<u32>,
    pub spp_ref: Vec<u32>,
    /// Samples per pixel of the clean aux layer, from the manifest (0: none).
    pub spp_aux: Vec<u32>,
    /// Noisy files read that hold a clean aux layer (`CleanAux`), of `views_read`.
    pub clean_aux_views: usize,
    pub seconds_per_view: Option<f64>,
    pub passes: BTreeMap<String, PassSummary>,
    pub features_supported: Vec<String>,
    pub features_missing: BTreeMap<String, String>,
    pub sanitized_total: SanitizeStats,
}

/// Read `limit` views of `ds` (0 = all; spread over the whole dataset, not the first ones)
/// and summarise their passes, value ranges, sanitised values and the features they support.
pub fn summarize(ds: &Dataset, limit: usize) -> Result<Summary, DataError> {
    let idx: Vec<usize> = (0..ds.views.len()).collect();
    let chosen = spread_evenly(&idx, limit);
    let n = chosen.len();
    let pb = crate::progress_bar(n as u64, "reading");
    let mut passes: BTreeMap<String, PassSummary> = BTreeMap::new();
    let mut res: Option<(usize, usize, PathBuf)> = None;
    let mut missing: BTreeMap<String, String> = BTreeMap::new();
    let mut clean_aux_views = 0;
    for &i in &chosen {
        let v = &ds.views[i];
        let mut files = vec![("noisy", v.noisy.clone())];
        if let Some(r) = &v.reference {
            files.push(("ref", r.clone()));
        }
        for (kind, path) in files {
            let img = read_passes(&path)?;
            let (w, h) = summarize_file(&img, kind, &mut passes);
            match &res {
                None => res = Some((w, h, path.clone())),
                Some((rw, rh, _)) if (*rw, *rh) != (w, h) => {
                    return Err(DataError::Resolution {
                        path,
                        got_w: w,
                        got_h: h,
                        want_w: *rw,
                        want_h: *rh,
                    })
                }
                _ => {}
            }
            if kind == "noisy" {
                if let Some(clean) = &img.clean_aux {
                    summarize_file(clean, "clean", &mut passes);
                    clean_aux_views += 1;
                }
                for f in Feature::ALL {
                    if missing.contains_key(f.name()) {
                        continue;
                    }
                    let list = FeatureList(vec![f], Default::default());
                    if let Err(e) = features::assemble(&img, &list, v.camera.as_ref()) {
                        missing.insert(f.name().to_string(), e.to_string());
                    }
                }
            }
        }
        pb.inc(1);
    }
    pb.finish_and_clear();
    let (w, h, _) = res.expect("at least one view");
    let mut spp_noisy: Vec<u32> = ds
        .views
        .iter()
        .filter_map(|v| v.record.as_ref().map(|r| r.spp_noisy))
        .collect();
    let mut spp_ref: Vec<u32> = ds
        .views
        .iter()
        .filter_map(|v| v.record.as_ref().map(|r| r.spp_ref))
        .collect();
    let mut spp_aux: Vec<u32> = ds
        .views
        .iter()
        .filter_map(|v| v.record.as_ref().map(|r| r.spp_aux))
        .collect();
    for v in [&mut spp_noisy, &mut spp_ref, &mut spp_aux] {
        v.sort_unstable();
        v.dedup();
    }
    let secs: Vec<f64> = ds
        .views
        .iter()
        .filter_map(|v| v.record.as_ref().map(|r| r.seconds_noisy + r.seconds_ref))
        .collect();
    let mut total = SanitizeStats::default();
    for p in passes.values() {
        total.add(p.sanitized);
    }
    Ok(Summary {
        dir: ds.dir.clone(),
        views: ds.views.len(),
        views_read: n,
        manifest: ds.has_manifest,
        resolution: (w, h),
        splits: ds
            .split_counts()
            .into_iter()
            .map(|(s, c)| (s.name().to_string(), c))
            .collect(),
        families: ds
            .families()
            .into_iter()
            .map(|f| {
                let counts = ds
                    .split_counts_of(Some(&f))
                    .into_iter()
                    .map(|(s, c)| (s.name().to_string(), c))
                    .collect();
                (f, counts)
            })
            .collect(),
        spp_noisy,
        spp_ref,
        spp_aux,
        clean_aux_views,
        seconds_per_view: (!secs.is_empty()).then(|| secs.iter().sum::<f64>() / secs.len() as f64),
        features_supported: Feature::ALL
            .iter()
            .filter(|f| !missing.contains_key(f.name()))
            .map(|f| f.name().to_string())
            .collect(),
        features_missing: missing,
        passes,
        sanitized_total: total,
    })
}
