//! `lightspeed dataset merge`: one dataset folder from the shard folders of one sweep.
//!
//! Each shard of `render_cycles.py --shard K/N` writes its own folder (its own machine, its own
//! disk). The view ids of a sweep are global, so merging is a union: every input's manifest is
//! read and checked, the union is checked again (no view id twice, every scene and key point in
//! one split), and only then is the output written: the EXR files hard-linked (copied across
//! file systems), the render script's `.meta/` records with them, so a rerun of the script in
//! the merged folder resumes it instead of forgetting views, and `manifest.csv` last, through a
//! temporary file.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::manifest::{self, Record};
use super::DataError;

/// What a merge wrote.
#[derive(Debug, Clone)]
pub struct MergeReport {
    pub views: usize,
    pub scenes: usize,
    pub inputs: usize,
}

/// Merge the dataset folders `inputs` into the new folder `out` (which must not exist, or be
/// an empty folder). Nothing is written unless every check passes.
pub fn merge(inputs: &[PathBuf], out: &Path) -> Result<MergeReport, DataError> {
    let bad = |path: &Path, msg: String| DataError::Manifest {
        path: path.to_path_buf(),
        msg,
    };
    if out.exists() {
        let empty = std::fs::read_dir(out)
            .map(|mut d| d.next().is_none())
            .unwrap_or(false);
        if !empty {
            return Err(bad(
                out,
                "output folder exists and is not empty (merge never writes into a dataset)".into(),
            ));
        }
    }
    // view id -> (record, its row as written, folder it came from); rows are copied as text,
    // so the merge changes no digit of what the render script wrote
    let mut views: BTreeMap<u32, (Record, csv::StringRecord, PathBuf)> = BTreeMap::new();
    let mut header: Option<csv::StringRecord> = None;
    for dir in inputs {
        if same_dir(dir, out) {
            return Err(bad(out, "is also an input folder".into()));
        }
        let mpath = dir.join("manifest.csv");
        if !mpath.is_file() {
            return Err(bad(
                &mpath,
                "not found (every merge input is a rendered dataset folder)".into(),
            ));
        }
        let mut rdr = csv::Reader::from_path(&mpath).map_err(|e| bad(&mpath, e.to_string()))?;
        let head = rdr
            .headers()
            .map_err(|e| bad(&mpath, e.to_string()))?
            .clone();
        match &header {
            Some(h) if *h != head => {
                return Err(bad(
                    &mpath,
                    "its columns differ from the first input's".into(),
                ));
            }
            _ => header = Some(head),
        }
        let raw: Vec<csv::StringRecord> = rdr
            .records()
            .collect::<Result<_, _>>()
            .map_err(|e| bad(&mpath, e.to_string()))?;
        for ((rec, _), row) in manifest::read(&mpath)?.into_iter().zip(raw) {
            for f in [&rec.noisy_file, &rec.ref_file] {
                if !dir.join(f).is_file() {
                    return Err(bad(
                        &mpath,
                        format!("view {} lists {f} which does not exist", rec.view),
                    ));
                }
            }
            if let Some((_, _, other)) = views.get(&rec.view) {
                return Err(bad(
                    &mpath,
                    format!("view {} is also in {}", rec.view, other.display()),
                ));
            }
            views.insert(rec.view, (rec, row, dir.clone()));
        }
    }
    // The union must pass the same integrity rules as one manifest.
    let mpath = out.join("manifest.csv");
    let rows: Vec<Record> = views.values().map(|(r, _, _)| r.clone()).collect();
    if let Err(DataError::Manifest { msg, .. }) = manifest::check(&mpath, rows) {
        return Err(bad(
            &mpath,
            format!("the merged manifest would be invalid: {msg}"),
        ));
    }
    let mut w = csv::Writer::from_writer(Vec::new());
    if let Some(h) = &header {
        w.write_record(h).map_err(|e| bad(out, e.to_string()))?;
    }
    for (_, row, _) in views.values() {
        w.write_record(row).map_err(|e| bad(out, e.to_string()))?;
    }
    let text = w.into_inner().map_err(|e| bad(out, e.to_string()))?;

    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| DataError::Io { path, source }
    };
    std::fs::create_dir_all(out.join(".meta")).map_err(io(out))?;
    let mut scenes: Vec<(String, u32)> = Vec::new();
    for (rec, _, dir) in views.values() {
        for f in [&rec.noisy_file, &rec.ref_file] {
            link_or_copy(&dir.join(f), &out.join(f))?;
        }
        let stem = format!("view_{:05}.json", rec.view);
        let meta = dir.join(".meta").join(&stem);
        if meta.is_file() {
            link_or_copy(&meta, &out.join(".meta").join(&stem))?;
        }
        if rec.family == "random" {
            let scene = format!("scene_{:05}.json", rec.scene);
            let src = dir.join(".meta").join(&scene);
            let dst = out.join(".meta").join(&scene);
            if src.is_file() && !dst.exists() {
                link_or_copy(&src, &dst)?;
            }
        }
        scenes.push((rec.family.clone(), rec.scene));
    }
    scenes.sort();
    scenes.dedup();
    let tmp = out.join(format!("manifest.csv.{}.tmp", std::process::id()));
    std::fs::write(&tmp, &text).map_err(io(&tmp))?;
    std::fs::rename(&tmp, out.join("manifest.csv")).map_err(io(out))?;
    Ok(MergeReport {
        views: views.len(),
        scenes: scenes.len(),
        inputs: inputs.len(),
    })
}

fn same_dir(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(x), Ok(y)) => x == y,
        _ => false,
    }
}

/// Hard-link `src` to `dst` (no bytes copied on one file system), or copy where linking fails.
fn link_or_copy(src: &Path, dst: &Path) -> Result<(), DataError> {
    if std::fs::hard_link(src, dst).is_ok() {
        return Ok(());
    }
    let tmp = dst.with_extension("tmp");
    std::fs::copy(src, &tmp).map_err(|e| DataError::Io {
        path: src.to_path_buf(),
        source: e,
    })?;
    std::fs::rename(&tmp, dst).map_err(|e| DataError::Io {
        path: dst.to_path_buf(),
        source: e,
    })
}
