//! The command line: arguments are parsed once into these structs, checked, and handed to the
//! stage modules.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Result;
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use crate::data::dataset::{summarize_file, PassSummary};
use crate::data::{read_passes, DataError, Dataset, Feature, FeatureList, SanitizeStats, Split};

/// A bad flag value or combination (exit code 2).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct UsageError(pub String);

#[derive(Parser, Debug)]
#[command(name = "lightspeed", version, about = "Real-time denoising of low-resolution path-traced images with a tiny UNet", long_about = None)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Inspect datasets rendered by dataset/render_cycles.py (or any Blender multilayer EXRs).
    #[command(subcommand)]
    Dataset(DatasetCommand),
}

#[derive(Subcommand, Debug)]
pub enum DatasetCommand {
    /// Summarise a folder of EXR views: views per split, passes found, value ranges,
    /// sanitised value counts, and which input features the data supports.
    Info(InfoArgs),
    /// Write a contact sheet PNG: one strip per view, noisy | reference | albedo | normal.
    Preview(PreviewArgs),
}

#[derive(Args, Debug)]
pub struct InfoArgs {
    /// Dataset folder (with manifest.csv, or any folder of Blender multilayer .exr files).
    pub dir: PathBuf,
    /// Feature list to check the data against (comma-separated, in model input order).
    #[arg(long, default_value = "rgb,albedo,roughness,normal")]
    pub features: String,
    /// Read at most this many views (0 = all); for a quick look at a large dataset.
    #[arg(long, default_value_t = 0)]
    pub limit: usize,
    /// Also write the summary as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct PreviewArgs {
    /// Dataset folder.
    pub dir: PathBuf,
    /// Output PNG file.
    #[arg(long)]
    pub out: PathBuf,
    /// Number of views, spread evenly over the chosen split.
    #[arg(long, default_value_t = 16)]
    pub count: usize,
    /// Only views of this split: train, val, test, or all.
    #[arg(long, default_value = "all")]
    pub split: String,
    /// Strips (views) per row of the sheet.
    #[arg(long, default_value_t = 4)]
    pub columns: usize,
    /// Integer upscaling of every tile (nearest neighbour).
    #[arg(long, default_value_t = 1)]
    pub scale: usize,
}

pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Dataset(DatasetCommand::Info(a)) => dataset_info(&a),
        Command::Dataset(DatasetCommand::Preview(a)) => dataset_preview(&a),
    }
}

/// `all` → None, else one split.
pub fn parse_split(s: &str) -> Result<Option<Split>, DataError> {
    if s == "all" {
        Ok(None)
    } else {
        s.parse().map(Some)
    }
}

fn progress(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} ({per_sec}, ETA {eta})")
            .expect("static template")
            .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

#[derive(serde::Serialize)]
struct InfoReport {
    dir: PathBuf,
    views: usize,
    views_read: usize,
    manifest: bool,
    resolution: (usize, usize),
    splits: BTreeMap<String, (usize, usize)>,
    spp_noisy: Vec<u32>,
    spp_ref: Vec<u32>,
    seconds_per_view: Option<f64>,
    passes: BTreeMap<String, PassSummary>,
    features_supported: Vec<String>,
    features_missing: BTreeMap<String, String>,
    sanitized_total: SanitizeStats,
}

fn dataset_info(a: &InfoArgs) -> Result<()> {
    let features: FeatureList = a.features.parse()?;
    let ds = Dataset::open(&a.dir)?;
    let n = if a.limit > 0 {
        a.limit.min(ds.views.len())
    } else {
        ds.views.len()
    };
    // With --limit, read views spread over the whole dataset, not just the first ones.
    let chosen: Vec<usize> = (0..n).map(|i| i * ds.views.len() / n).collect();
    let pb = progress(n as u64, "reading");
    let mut passes: BTreeMap<String, PassSummary> = BTreeMap::new();
    let mut res: Option<(usize, usize, PathBuf)> = None;
    let mut missing: BTreeMap<String, String> = BTreeMap::new();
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
                    }
                    .into())
                }
                _ => {}
            }
            if kind == "noisy" {
                for f in Feature::ALL {
                    if missing.contains_key(f.name()) {
                        continue;
                    }
                    let list = FeatureList(vec![f]);
                    if let Err(e) = crate::data::features::assemble(&img, &list, v.camera.as_ref())
                    {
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
    for v in [&mut spp_noisy, &mut spp_ref] {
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
    let report = InfoReport {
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
        spp_noisy,
        spp_ref,
        seconds_per_view: (!secs.is_empty()).then(|| secs.iter().sum::<f64>() / secs.len() as f64),
        features_supported: Feature::ALL
            .iter()
            .filter(|f| !missing.contains_key(f.name()))
            .map(|f| f.name().to_string())
            .collect(),
        features_missing: missing,
        passes,
        sanitized_total: total,
    };
    print!("{}", format_info(&report, &features));
    if let Some(path) = &a.json {
        let text = serde_json::to_string_pretty(&report)?;
        crate::io::write_atomic(path, |tmp| std::fs::write(tmp, text.as_bytes()))?;
    }
    // The checked feature list must be supported: that is what a trainer will ask for.
    for f in &features.0 {
        if let Some(why) = report.features_missing.get(f.name()) {
            return Err(UsageError(format!("feature '{f}' is not available: {why}")).into());
        }
    }
    Ok(())
}

fn format_info(r: &InfoReport, features: &FeatureList) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(s, "dataset      {}", r.dir.display());
    let _ = writeln!(
        s,
        "views        {} ({}; {} read)",
        r.views,
        if r.manifest {
            "manifest.csv"
        } else {
            "no manifest: folder listing"
        },
        r.views_read
    );
    let _ = writeln!(s, "resolution   {}x{}", r.resolution.0, r.resolution.1);
    if r.manifest {
        let list = |v: &Vec<u32>| {
            v.iter()
                .map(|x| x.to_string())
                .collect::<Vec<_>>()
                .join(",")
        };
        let _ = writeln!(
            s,
            "spp          noisy {}, reference {}",
            list(&r.spp_noisy),
            list(&r.spp_ref)
        );
        if let Some(t) = r.seconds_per_view {
            let _ = writeln!(
                s,
                "render time  {t:.2} s/view (noisy + reference, from the manifest)"
            );
        }
        let _ = writeln!(s, "\nsplit   views  key points");
        for (name, (v, p)) in &r.splits {
            let _ = writeln!(s, "{name:<6} {v:>6}  {p:>10}");
        }
    }
    let _ = writeln!(
        s,
        "\n{:<26} {:>5} {:>6} {:>11} {:>11} {:>10} {:>9} {:>8} {:>8}",
        "pass", "ch", "files", "min", "max", "mean", "nonfinite", "negative", "clamped"
    );
    for (name, p) in &r.passes {
        let _ = writeln!(
            s,
            "{:<26} {:>5} {:>6} {:>11.4e} {:>11.4e} {:>10.4} {:>9} {:>8} {:>8}",
            name,
            p.channels.join(""),
            p.files,
            p.min,
            p.max,
            p.mean,
            p.sanitized.nonfinite,
            p.sanitized.negative,
            p.sanitized.clamped
        );
    }
    let t = r.sanitized_total;
    let _ = writeln!(
        s,
        "sanitised    {} values: {} non-finite, {} negative, {} clamped (radiance > {})",
        t.total(),
        t.nonfinite,
        t.negative,
        t.clamped,
        crate::data::features::RADIANCE_MAX
    );
    let _ = writeln!(
        s,
        "\nfeatures     available: {}",
        r.features_supported.join(", ")
    );
    for (f, why) in &r.features_missing {
        let _ = writeln!(s, "             missing {f}: {why}");
    }
    let _ = writeln!(
        s,
        "checked      {} ({} channels)",
        features,
        features.channels()
    );
    s
}

fn dataset_preview(a: &PreviewArgs) -> Result<()> {
    if a.count == 0 {
        return Err(UsageError("--count must be at least 1".into()).into());
    }
    let ds = Dataset::open(&a.dir)?;
    let split = parse_split(&a.split)?;
    let views = ds.split(split)?;
    let n = a.count.min(views.len());
    let chosen: Vec<_> = (0..n).map(|i| views[i * views.len() / n]).collect();
    let sheet = crate::data::preview::contact_sheet(&chosen, a.columns, a.scale)?;
    check_out_dir(&a.out)?;
    crate::io::write_atomic(&a.out, |tmp| {
        sheet.save_with_format(tmp, image::ImageFormat::Png)
    })?;
    eprintln!(
        "wrote {} ({} views, {}x{} px; tiles: noisy | reference | albedo | normal)",
        a.out.display(),
        n,
        sheet.width(),
        sheet.height()
    );
    Ok(())
}

/// The folder an output goes to must exist and be a folder.
pub fn check_out_dir(out: &Path) -> Result<()> {
    let dir = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    if !dir.is_dir() {
        return Err(UsageError(format!("{}: output folder does not exist", dir.display())).into());
    }
    Ok(())
}
