//! `lightspeed dataset merge`: one dataset folder from the shard folders of one sweep.
//!
//! Each shard of `render_cycles.py --shard K/N` writes its own folder (its own machine, its own
//! disk). The view ids of a sweep are global, so merging is a union: every input's manifest is
//! read and checked, the union is checked again (no view id twice, every scene and key point in
//! one split), and only then is the output written: the EXR files hard-linked (copied across
//! file systems), the render script's `.meta/` records with them, so a rerun of the script in
//! the merged folder resumes it instead of forgetting views, and `manifest.csv` last, through a
//! temporary file.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use super::manifest::{self, Record, OPTIONAL_COLUMNS};
use super::DataError;

/// What a merge wrote.
#[derive(Debug, Clone)]
pub struct MergeReport {
    pub views: usize,
    pub scenes: usize,
    pub inputs: usize,
}

/// Merge the dataset folders `inputs` into the new folder `out` (which must not exist, or be
/// an empty folder). `offsets` is empty (every view keeps its id: the shards of one sweep) or
/// holds one number per input, added to that input's view ids, for folders of different sweeps
/// whose ids overlap (a plaza sweep and random scenes): a moved view's row gets its new id and
/// files named `view_NNNNN.noisy.exr` / `.ref.exr` after it (hard links to the originals), and
/// its render record is not carried (the merged folder is not a sweep the render script can
/// resume). Nothing is written unless every check passes.
pub fn merge(inputs: &[PathBuf], out: &Path, offsets: &[u32]) -> Result<MergeReport, DataError> {
    let bad = |path: &Path, msg: String| DataError::Manifest {
        path: path.to_path_buf(),
        msg,
    };
    if !offsets.is_empty() && offsets.len() != inputs.len() {
        return Err(bad(
            out,
            format!(
                "{} view offsets for {} input folders (give one per input, or none)",
                offsets.len(),
                inputs.len()
            ),
        ));
    }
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
    // view id -> (record, its row as written, folder it came from, its files there); rows are
    // copied as text, so the merge changes no digit of what the render script wrote (but the
    // id and file names of a view moved by an offset)
    let mut views: BTreeMap<u32, (Record, csv::StringRecord, PathBuf, [String; 2])> =
        BTreeMap::new();
    // the first input's columns, then any optional column another input adds
    let mut header: Option<csv::StringRecord> = None;
    // each input's own columns, for writing its rows under the merged header
    let mut heads: HashMap<PathBuf, csv::StringRecord> = HashMap::new();
    for (k, dir) in inputs.iter().enumerate() {
        let offset = offsets.get(k).copied().unwrap_or(0);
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
        let required = |h: &csv::StringRecord| -> Vec<String> {
            h.iter()
                .filter(|c| !OPTIONAL_COLUMNS.contains(c))
                .map(String::from)
                .collect()
        };
        match &mut header {
            Some(h) if required(h) != required(&head) => {
                return Err(bad(
                    &mpath,
                    "its columns differ from the first input's".into(),
                ));
            }
            Some(h) => {
                let new: Vec<String> = head
                    .iter()
                    .filter(|c| !h.iter().any(|x| x == *c))
                    .map(String::from)
                    .collect();
                for c in &new {
                    h.push_field(c);
                }
            }
            None => header = Some(head.clone()),
        }
        heads.insert(dir.clone(), head.clone());
        let raw: Vec<csv::StringRecord> = rdr
            .records()
            .collect::<Result<_, _>>()
            .map_err(|e| bad(&mpath, e.to_string()))?;
        let col = |name: &str| head.iter().position(|h| h == name);
        for ((mut rec, _), mut row) in manifest::read(&mpath)?.into_iter().zip(raw) {
            for f in [&rec.noisy_file, &rec.ref_file] {
                if !dir.join(f).is_file() {
                    return Err(bad(
                        &mpath,
                        format!("view {} lists {f} which does not exist", rec.view),
                    ));
                }
            }
            let files = [rec.noisy_file.clone(), rec.ref_file.clone()];
            if offset != 0 {
                let id = rec.view.checked_add(offset).ok_or_else(|| {
                    bad(
                        &mpath,
                        format!("view {} + offset {offset} overflows a view id", rec.view),
                    )
                })?;
                rec.view = id;
                rec.noisy_file = format!("view_{id:05}.noisy.exr");
                rec.ref_file = format!("view_{id:05}.ref.exr");
                let mut fields: Vec<String> = row.iter().map(String::from).collect();
                for (name, v) in [
                    ("view", id.to_string()),
                    ("noisy_file", rec.noisy_file.clone()),
                    ("ref_file", rec.ref_file.clone()),
                ] {
                    let i = col(name).ok_or_else(|| bad(&mpath, format!("no '{name}' column")))?;
                    fields[i] = v;
                }
                row = csv::StringRecord::from(fields);
            }
            if let Some((_, _, other, _)) = views.get(&rec.view) {
                return Err(bad(
                    &mpath,
                    format!(
                        "view {} is also in {} (folders of different sweeps: see --view-offsets)",
                        rec.view,
                        other.display()
                    ),
                ));
            }
            views.insert(rec.view, (rec, row, dir.clone(), files));
        }
    }
    // The union must pass the same integrity rules as one manifest.
    let mpath = out.join("manifest.csv");
    let rows: Vec<Record> = views.values().map(|(r, _, _, _)| r.clone()).collect();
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
    for (_, row, dir, _) in views.values() {
        // a row under the merged header: its own value of each column, empty where its
        // folder has no such (optional) column
        let own = &heads[dir];
        let fields = header.iter().flatten().map(|c| {
            own.iter()
                .position(|x| x == c)
                .and_then(|i| row.get(i))
                .unwrap_or("")
        });
        w.write_record(fields)
            .map_err(|e| bad(out, e.to_string()))?;
    }
    let text = w.into_inner().map_err(|e| bad(out, e.to_string()))?;

    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| DataError::Io { path, source }
    };
    std::fs::create_dir_all(out.join(".meta")).map_err(io(out))?;
    let mut scenes: Vec<(String, u32)> = Vec::new();
    for (rec, _, dir, files) in views.values() {
        for (src, dst) in files.iter().zip([&rec.noisy_file, &rec.ref_file]) {
            link_or_copy(&dir.join(src), &out.join(dst))?;
        }
        let moved = files[0] != rec.noisy_file || files[1] != rec.ref_file;
        let stem = format!("view_{:05}.json", rec.view);
        let meta = dir.join(".meta").join(&stem);
        if meta.is_file() && !moved {
            link_or_copy(&meta, &out.join(".meta").join(&stem))?;
        }
        if super::manifest::split_by_scene(&rec.family) {
            // render_cycles.py's scene_record_name
            let scene = if rec.family == "random" {
                format!("scene_{:05}.json", rec.scene)
            } else {
                format!("{}_{:05}.json", rec.family, rec.scene)
            };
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
