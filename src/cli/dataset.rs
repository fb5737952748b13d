//! `lightspeed dataset info | preview | merge`.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Subcommand};

use lightspeed::data::summary::Summary;
use lightspeed::data::{spread_evenly, Dataset, FeatureList};
use lightspeed::error::UsageError;

use super::{check_output_parent, SplitArg};

#[derive(Subcommand, Debug)]
pub enum DatasetCommand {
    /// Summarise a folder of EXR views: views per split, passes found, value ranges,
    /// sanitised value counts, and which input features the data supports.
    Info(InfoArgs),
    /// Write a contact sheet PNG: one strip per view, noisy | reference | albedo | normal.
    Preview(PreviewArgs),
    /// Merge the folders of one sweep's shards (render_cycles.py --shard K/N on several
    /// machines), or of different sweeps with --view-offsets, into one new dataset folder;
    /// refuses a view id in two inputs, or a scene or key point in two splits, before writing
    /// anything.
    Merge(MergeArgs),
}

#[derive(Args, Debug)]
pub struct MergeArgs {
    /// Dataset folders, each with its manifest.csv: the shards of one sweep, or different
    /// sweeps with --view-offsets.
    #[arg(required = true, num_args = 1..)]
    pub dirs: Vec<PathBuf>,
    /// The merged folder: new, or an empty folder. Files are hard-linked where the file system
    /// allows, else copied.
    #[arg(long)]
    pub out: PathBuf,
    /// One number per input folder, comma-separated, added to that folder's view ids: for
    /// folders of different sweeps whose ids overlap, e.g. random scenes and a plaza sweep
    /// (`--view-offsets 0,100000`). A moved view gets files named after its new id (hard
    /// links); its render record is not carried. Default: every view keeps its id.
    #[arg(long, value_delimiter = ',')]
    pub view_offsets: Vec<u32>,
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
    #[arg(long, value_enum, default_value = "all")]
    pub split: SplitArg,
    /// Strips (views) per row of the sheet.
    #[arg(long, default_value_t = 4)]
    pub columns: usize,
    /// Integer upscaling of every tile (nearest neighbour), 1 to 16.
    #[arg(long, default_value_t = 1)]
    pub scale: usize,
}

pub fn info(a: &InfoArgs) -> Result<()> {
    let features: FeatureList = a.features.parse()?;
    let ds = Dataset::open(&a.dir)?;
    let report = lightspeed::data::summary::summarize(&ds, a.limit)?;
    print!("{}", format_info(&report, &features));
    if let Some(path) = &a.json {
        let text = serde_json::to_string_pretty(&report)?;
        lightspeed::io::write_atomic(path, |tmp| std::fs::write(tmp, text.as_bytes()))?;
    }
    // The checked feature list must be supported: that is what a trainer will ask for.
    for f in &features.0 {
        if let Some(why) = report.features_missing.get(f.name()) {
            return Err(UsageError(format!("feature '{f}' is not available: {why}")).into());
        }
    }
    Ok(())
}

fn format_info(r: &Summary, features: &FeatureList) -> String {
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
        if r.spp_aux.iter().any(|&n| n > 0) {
            let _ = writeln!(s, "             clean aux {} (0 = none)", list(&r.spp_aux));
        }
        if let Some(t) = r.seconds_per_view {
            let _ = writeln!(
                s,
                "render time  {t:.2} s/view (noisy + reference, from the manifest)"
            );
        }
        let _ = writeln!(s, "\nsplit   family      views  key points  scenes");
        for (name, c) in &r.splits {
            let _ = writeln!(
                s,
                "{name:<6}  {:<10} {:>6}  {:>10}  {:>6}",
                "all", c.views, c.points, c.scenes
            );
            if r.families.len() > 1 {
                for (family, counts) in &r.families {
                    if let Some(c) = counts.get(name) {
                        let _ = writeln!(
                            s,
                            "{:<6}  {family:<10} {:>6}  {:>10}  {:>6}",
                            "", c.views, c.points, c.scenes
                        );
                    }
                }
            }
        }
        if r.families.len() == 1 {
            let _ = writeln!(s, "family       {}", r.families.keys().next().expect("one"));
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
            "{:<26} {:>5} {:>6} {:>11.4e} {:>11.4e} {:>10} {:>9} {:>8} {:>8}",
            name,
            p.channels.join(""),
            p.files,
            p.min,
            p.max,
            if p.mean.abs() < 1e5 {
                format!("{:.4}", p.mean)
            } else {
                format!("{:.3e}", p.mean)
            },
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
        lightspeed::data::features::RADIANCE_MAX
    );
    let _ = writeln!(
        s,
        "\nfeatures     available: {}",
        r.features_supported.join(", ")
    );
    let _ = writeln!(
        s,
        "clean aux    {} of {} noisy files read have the clean aux layer ({}; train --aux clean reads it)",
        r.clean_aux_views,
        r.views_read,
        lightspeed::data::exr::CLEAN_AUX_LAYER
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

pub fn preview(a: &PreviewArgs) -> Result<()> {
    if a.count == 0 {
        return Err(UsageError("--count must be at least 1".into()).into());
    }
    // 16× makes a 64×64 tile 1024×1024; --scale 1000 asked for gigabytes and aborted
    if !(1..=16).contains(&a.scale) || a.columns == 0 {
        return Err(UsageError(format!(
            "--scale must be 1..=16 and --columns at least 1, got {} and {}",
            a.scale, a.columns
        ))
        .into());
    }
    let ds = Dataset::open(&a.dir)?;
    let split = a.split.split();
    let views = ds.split(split)?;
    let chosen = spread_evenly(&views, a.count);
    let n = chosen.len();
    let sheet = lightspeed::data::preview::contact_sheet(&chosen, a.columns, a.scale)?;
    check_output_parent(&a.out)?;
    lightspeed::io::write_atomic(&a.out, |tmp| {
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

pub fn merge(a: &MergeArgs) -> Result<()> {
    let r = lightspeed::data::merge::merge(&a.dirs, &a.out, &a.view_offsets)?;
    println!(
        "merged {} views of {} scenes from {} folders into {}",
        r.views,
        r.scenes,
        r.inputs,
        a.out.display()
    );
    Ok(())
}
