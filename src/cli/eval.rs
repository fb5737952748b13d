//! `lightspeed eval`.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use lightspeed::error::UsageError;

use super::{
    check_budget, check_out_folder, check_output_parent, resolve_model, write_json, CompareArgs,
    SplitArg,
};

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// Dataset folder with manifest.csv.
    pub dir: PathBuf,
    /// Split to evaluate: train, val, test or all.
    #[arg(long, value_enum, default_value = "test")]
    pub split: SplitArg,
    #[command(flatten)]
    pub cmp: CompareArgs,
    /// Use at most this many views, spread evenly over the split (0 = all).
    #[arg(long, default_value_t = 0)]
    pub limit: usize,
    /// Aux passes to feed the model: `noisy` (each file's 1-spp passes) or `clean` (its
    /// `CleanAux` view layer). Default: what the model was trained on; the other kind measures
    /// what a user with the other kind of buffers gets. Without `--model`, `clean` scores the
    /// shipped model trained on clean aux.
    #[arg(long, value_enum)]
    pub aux: Option<lightspeed::data::AuxSource>,
    /// Seconds per runtime × precision: a slow path evaluates only the frames that fit
    /// (its row says how many).
    #[arg(long, default_value_t = 120.0)]
    pub budget: f64,
    /// Add OIDN rows from python_check/oidn_baseline.py's JSON (same dataset and split), and
    /// the five scenes where the model is furthest under OIDN high (mean PSNR of each scene's
    /// views; a table, `weakest_scenes` in --json).
    #[arg(long)]
    pub with_oidn: Option<PathBuf>,
    /// On camera paths: the weights α of the new frame for the temporal-accumulation rows
    /// (`denoise --sequence`'s filter), comma-separated, each in (0, 1]; 1 is the per-frame
    /// output itself.
    #[arg(long, value_delimiter = ',', default_value = "0.2")]
    pub accumulate: Vec<f32>,
    /// A second model scored beside --model on the same frames, runtimes and precisions (its
    /// rows named `lightspeed RUNTIME PRECISION (FILE)`), e.g. the per-frame tier beside a
    /// recurrent model; `--out`'s animation of camera paths then shows it beside --model's.
    #[arg(long, value_name = "MODEL")]
    pub compare: Option<PathBuf>,
    /// Write the results as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Folder for scatter.png (denoised against reference pixel values), contact_sheet.png
    /// (the worst and best frames) and, with --with-oidn, weakest_scenes.png (the worst view of
    /// each of the five scenes where the model is furthest under OIDN high: noisy | model | OIDN
    /// high, when `oidn_baseline.py --save-frames` kept its frames | reference).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Folder for a self-contained report.html (the results table, per-scene bars against
    /// OIDN and the blur, the worst and best frames; images inline, no network) and
    /// report.json; a new or empty folder, or one holding only an earlier report.
    #[arg(long, value_name = "DIR")]
    pub report: Option<PathBuf>,
}

pub fn eval(a: &EvalArgs) -> Result<()> {
    let (runtimes, precisions) = a.cmp.runtimes_and_precisions();
    let split = a.split.split();
    check_budget(a.budget)?;
    if let Some(bad) = a.accumulate.iter().find(|&&x| !(x > 0.0 && x <= 1.0)) {
        return Err(
            UsageError(format!("--accumulate {bad}: each weight must be in (0, 1]")).into(),
        );
    }
    if let Some(p) = &a.json {
        check_output_parent(p)?;
    }
    if let Some(o) = &a.out {
        check_out_folder(o)?;
    }
    if let Some(r) = &a.report {
        lightspeed::bench::report::check_dir(r)?;
    }
    let oidn = a
        .with_oidn
        .as_deref()
        .map(lightspeed::bench::read_oidn)
        .transpose()?;
    let model = resolve_model(&a.cmp.model, a.cmp.quality, a.aux)?;
    let m = lightspeed::runtime::load_model(&model, None)?;
    let mut cfg = m.meta.config.clone();
    if let Some(aux) = a.aux {
        cfg.features = cfg.features.with_aux(aux);
    }
    let frames = lightspeed::bench::load_frames(&a.dir, split, &cfg, a.limit)?;
    if let Some(o) = &oidn {
        if o.split != a.split.name() || (!o.files.is_empty() && o.files != frames.names) {
            return Err(UsageError(format!(
                "{}: OIDN results are for another set of frames (split '{}', {} frames; this eval: split '{}', {} frames)",
                a.with_oidn.as_ref().expect("given").display(),
                o.split,
                o.frames,
                a.split.name(),
                frames.len()
            ))
            .into());
        }
    }
    // the blur baseline's σ, chosen on the dataset's validation views (the evaluated frames
    // when they are the val split)
    let blur = {
        use lightspeed::bench::eval::choose_blur_sigma;
        use lightspeed::data::{Dataset, Split};
        if split == Some(Split::Val) {
            choose_blur_sigma(&frames)
        } else {
            let has_val = Dataset::open(&a.dir)?
                .split_counts()
                .get(&Split::Val)
                .is_some_and(|c| c.views > 0);
            let val = if has_val {
                lightspeed::bench::load_frames(&a.dir, Some(Split::Val), &cfg, 0)?
            } else {
                lightspeed::data::frames::Frames::default()
            };
            choose_blur_sigma(&val)
        }
    };
    if blur.val_frames > 0 {
        let grid: Vec<String> = blur
            .val_psnr
            .iter()
            .map(|(s, p)| format!("{s}: {p:.3}"))
            .collect();
        eprintln!(
            "eval: blur σ chosen on {} val views (mean PSNR dB per σ px: {}): σ = {}",
            blur.val_frames,
            grid.join(", "),
            blur.sigma
        );
    } else {
        eprintln!(
            "eval: {} has no val views to choose the blur's σ on: σ = {}",
            a.dir.display(),
            blur.sigma
        );
    }
    // the camera paths, read once: a recurrent model runs along them, and they are what the
    // temporal metrics compare (all of each path's frames: not under --limit, where a
    // recurrent model runs every frame as a still)
    let paths = if a.limit == 0 {
        lightspeed::temporal::load_pairs(
            &lightspeed::data::Dataset::open(&a.dir)?,
            &frames.names,
            |i| a.dir.join(&frames.names[i]).display().to_string(),
        )?
    } else {
        None
    };
    let run_along = |recurrent: bool| paths.as_ref().filter(|_| recurrent);
    let (mut rows, mut outputs) = lightspeed::bench::eval::eval(
        &model,
        &runtimes,
        &precisions,
        a.cmp.threads,
        &frames,
        &blur,
        std::time::Duration::from_secs_f64(a.budget),
        run_along(cfg.recurrent),
    )?;
    let mut compared_recurrent = None;
    if let Some(other) = &a.compare {
        let m2 = lightspeed::runtime::load_model(other, None)?;
        compared_recurrent = Some(m2.meta.config.recurrent);
        if m2.meta.config.features.0 != cfg.features.0 {
            return Err(UsageError(format!(
                "--compare {}: its features ({}) are not --model's ({})",
                other.display(),
                m2.meta.config.features,
                cfg.features
            ))
            .into());
        }
        let (r2, o2) = lightspeed::bench::eval::eval(
            other,
            &runtimes,
            &precisions,
            a.cmp.threads,
            &frames,
            &blur,
            std::time::Duration::from_secs_f64(a.budget),
            run_along(m2.meta.config.recurrent),
        )?;
        let file = other
            .file_name()
            .map(|f| f.to_string_lossy().into_owned())
            .unwrap_or_default();
        // its noisy and blur rows are the ones above
        for (mut r, y) in r2.into_iter().zip(o2).skip(2) {
            r.method = format!("{} ({file})", r.method);
            rows.push(r);
            outputs.push(y);
        }
    }
    // on camera paths, the temporal metrics (every frame of each path is needed: a --limit
    // subset would leave gaps)
    let temporal = match &paths {
        Some(p) => Some(lightspeed::bench::eval::temporal(
            p,
            &frames,
            &mut rows,
            &mut outputs,
            oidn.as_ref().zip(a.with_oidn.as_deref()),
            &a.accumulate,
        )?),
        None => None,
    };
    if a.limit > 0
        && lightspeed::temporal::load(
            &lightspeed::data::Dataset::open(&a.dir)?,
            &frames.names[..frames.len().min(1)],
        )?
        .is_some()
    {
        eprintln!("eval: --limit {}: the frames of each camera path are not all there, so no temporal metrics", a.limit);
    }
    if let Some(o) = &oidn {
        rows.extend(o.rows.iter().cloned());
    }
    let scenes = scene_ids(&a.dir, &frames.names)?;
    let weakest =
        lightspeed::bench::eval::weakest_scenes(&rows, outputs.len(), &scenes, "oidn high", 5);
    println!(
        "lightspeed eval: {} on {} views of the {} split of {} (PSNR and SSIM on clamped sRGB, peak 1)\n",
        model.display(),
        frames.len(),
        a.split.name(),
        a.dir.display()
    );
    print!("{}", lightspeed::bench::eval::eval_table(&rows));
    if let Some(t) = &temporal {
        println!();
        print!("{}", lightspeed::bench::eval::temporal_table(&t.report));
    }
    if let Some(w) = &weakest {
        println!();
        print!("{}", lightspeed::bench::eval::weakest_table(w));
    }
    if let Some(dir) = &a.out {
        std::fs::create_dir_all(dir)
            .map_err(|e| UsageError(format!("{}: cannot create the folder: {e}", dir.display())))?;
        let best = write_plots(dir, &frames, &rows, &outputs)?;
        println!(
            "\nwrote {}/scatter.png and {}/contact_sheet.png ({best})",
            dir.display(),
            dir.display(),
        );
        if let Some(w) = &weakest {
            // OIDN's frames: those the temporal metrics read already, or read here
            let loaded;
            let oidn_y: &[(String, lightspeed::bench::eval::Denoised)] =
                match (&temporal, &oidn, &a.with_oidn) {
                    (Some(t), _, _) if !t.oidn.is_empty() => &t.oidn,
                    (_, Some(doc), Some(json)) => {
                        loaded = lightspeed::bench::eval::oidn_frames(doc, json, &frames)?;
                        &loaded
                    }
                    _ => &[],
                };
            let cols = write_weakest(
                &dir.join("weakest_scenes.png"),
                &frames,
                &rows,
                &outputs,
                w,
                oidn_y,
            )?;
            println!(
                "wrote {}/weakest_scenes.png (each weakest scene's worst view: {cols})",
                dir.display()
            );
        }
        if let Some(t) = &temporal {
            // short column names where two models are compared: what each one is
            let kind = |recurrent: bool| if recurrent { "recurrent" } else { "per-frame" };
            let labels = compared_recurrent.map(|c| (kind(cfg.recurrent), kind(c)));
            let cols = write_paths(&dir.join("paths.png"), &frames, &rows, &outputs, t, labels)?;
            println!(
                "wrote {}/paths.png (animated PNG of the first two camera paths: {cols})",
                dir.display()
            );
        }
    }
    let report = lightspeed::bench::eval::EvalReport {
        schema: "lightspeed-eval-1".into(),
        dataset: a.dir.display().to_string(),
        split: a.split.name().into(),
        model: model.display().to_string(),
        frames: frames.len(),
        files: frames.names.clone(),
        blur_sigma: blur.sigma,
        blur_val_frames: blur.val_frames,
        rows,
        temporal: temporal.map(|t| t.report),
        weakest_scenes: weakest,
    };
    if let Some(dir) = &a.report {
        // the figures are drawn into a scratch folder and inlined
        let scratch =
            std::env::temp_dir().join(format!("lightspeed-report-{}", std::process::id()));
        std::fs::create_dir_all(&scratch)?;
        let best = write_plots(&scratch, &frames, &report.rows, &outputs)?;
        let read = |n: &str| std::fs::read(scratch.join(n));
        let figures = vec![
            lightspeed::bench::report::Figure {
                title: "Worst and best frames".into(),
                png: read("contact_sheet.png")?,
                caption: format!(
                    "The four views {best} scores lowest and the four it scores highest; columns \
                     noisy | {best} | reference, each with its PSNR."
                ),
            },
            lightspeed::bench::report::Figure {
                title: "Denoised against reference".into(),
                png: read("scatter.png")?,
                caption:
                    "Clamped sRGB pixel values of the noisy input and of the best row against \
                          the reference's."
                        .into(),
            },
        ];
        let _ = std::fs::remove_dir_all(&scratch);
        lightspeed::bench::report::write(dir, &report, &scenes, &figures)?;
        println!("\nwrote {}/report.html and report.json", dir.display());
    }
    if let Some(p) = &a.json {
        write_json(p, &report)?;
    }
    Ok(())
}

/// The scene id of each named frame, from the dataset's manifest (0 where it has none).
fn scene_ids(dir: &std::path::Path, names: &[String]) -> Result<Vec<u32>> {
    let scene_of: std::collections::HashMap<String, u32> = lightspeed::data::Dataset::open(dir)?
        .views
        .iter()
        .filter_map(|v| {
            let name = v.noisy.file_name()?.to_string_lossy().into_owned();
            Some((name, v.record.as_ref().map_or(0, |r| r.scene)))
        })
        .collect();
    Ok(names
        .iter()
        .map(|n| scene_of.get(n).copied().unwrap_or(0))
        .collect())
}

/// A contact sheet of each weakest scene's worst view (the one furthest under OIDN high):
/// noisy | the model | OIDN high (when its frames were saved) | reference, each labelled with
/// its PSNR; the columns' names, joined.
fn write_weakest(
    path: &std::path::Path,
    frames: &lightspeed::bench::Frames,
    rows: &[lightspeed::bench::eval::EvalRow],
    outputs: &[lightspeed::bench::eval::Denoised],
    w: &lightspeed::bench::eval::WeakestScenes,
    oidn: &[(String, lightspeed::bench::eval::Denoised)],
) -> Result<String> {
    let m = (0..outputs.len())
        .find(|&i| rows[i].method == w.method)
        .unwrap_or(outputs.len() - 1);
    let a = rows.iter().find(|r| r.method == w.against);
    let oidn_y = oidn
        .iter()
        .find(|(name, _)| *name == w.against)
        .map(|(_, y)| y);
    let sheet: Vec<(String, Vec<&[f32]>)> = w
        .weakest
        .iter()
        .map(|g| {
            let i = g.worst_view;
            let mut label = format!(
                "scene {} ({:+.2} dB against {} over {} views), {}: noisy {:.2} | {} {:.2}",
                g.scene,
                g.gap_db,
                w.against,
                g.views,
                frames.names[i].trim_end_matches(".noisy.exr"),
                rows[0].per_frame_psnr[i],
                rows[m].method.replace("lightspeed ", ""),
                rows[m].per_frame_psnr[i]
            );
            // a pane per name between the bars: OIDN's score without its frame (not saved by
            // oidn_baseline.py --save-frames) goes in brackets
            match (a, oidn_y) {
                (Some(a), Some(_)) => {
                    label += &format!(" | {} {:.2}", a.method, a.per_frame_psnr[i])
                }
                (Some(a), None) => {
                    label += &format!(" ({} {:.2}, not drawn)", a.method, a.per_frame_psnr[i])
                }
                (None, _) => {}
            }
            let mut imgs = vec![frames.noisy[i].as_slice(), outputs[m][i].as_slice()];
            if let Some(y) = oidn_y {
                imgs.push(y[i].as_slice());
            }
            imgs.push(frames.refs[i].as_slice());
            (label + " | reference", imgs)
        })
        .collect();
    lightspeed::bench::plot::contact_sheet(path, frames.w, frames.h, 3, &sheet)?;
    let mut cols = vec!["noisy".to_string(), rows[m].method.clone()];
    if oidn_y.is_some() {
        cols.push(w.against.clone());
    }
    cols.push("reference".into());
    Ok(cols.join(" | "))
}

/// An animated PNG of the first two camera paths: noisy | OIDN high (when its frames were
/// saved) | the first `--compare` row (when there is one) | the best lightspeed row | its
/// first accumulation row (without `--compare`) | reference; the columns' names, joined.
fn write_paths(
    path: &std::path::Path,
    frames: &lightspeed::bench::Frames,
    rows: &[lightspeed::bench::eval::EvalRow],
    outputs: &[lightspeed::bench::eval::Denoised],
    t: &lightspeed::bench::eval::Temporal,
    labels: Option<(&str, &str)>,
) -> Result<String> {
    let per_frame: Vec<usize> = (2..outputs.len())
        .filter(|&i| !rows[i].method.contains("+ accumulation"))
        .collect();
    let best = per_frame
        .iter()
        .copied()
        .filter(|&i| !rows[i].method.ends_with(".onnx)"))
        .max_by(|&a, &b| rows[a].psnr_db.total_cmp(&rows[b].psnr_db))
        .unwrap_or(0);
    let mut cols: Vec<(String, &[Vec<f32>])> = vec![("noisy 1 spp".into(), &outputs[0])];
    if let Some((m, y)) = t.oidn.iter().find(|(m, _)| m == "oidn high") {
        cols.push((m.clone(), y));
    }
    let compared = per_frame
        .iter()
        .copied()
        .find(|&i| rows[i].method.ends_with(".onnx)"));
    let name = |i: usize, label: Option<&str>| {
        label.map_or_else(|| rows[i].method.replace("lightspeed ", ""), String::from)
    };
    if let Some(c) = compared {
        cols.push((name(c, labels.map(|l| l.1)), &outputs[c]));
    }
    cols.push((name(best, labels.map(|l| l.0)), &outputs[best]));
    let acc = format!("{} + accumulation", rows[best].method);
    let acc_row = (0..outputs.len()).find(|&i| rows[i].method.starts_with(&acc));
    if let (Some(i), None) = (acc_row, compared) {
        cols.push(("+ accumulation".into(), &outputs[i]));
    }
    cols.push(("reference".into(), &frames.refs));
    let shown: Vec<Vec<usize>> = t.paths.iter().take(2).cloned().collect();
    lightspeed::bench::plot::path_animation(path, frames.w, frames.h, 2, &cols, &shown, 8)?;
    Ok(cols
        .iter()
        .map(|c| c.0.as_str())
        .collect::<Vec<_>>()
        .join(" | "))
}

/// scatter.png and contact_sheet.png of the best of lightspeed's rows into `dir`; that row's
/// method.
fn write_plots(
    dir: &std::path::Path,
    frames: &lightspeed::bench::Frames,
    rows: &[lightspeed::bench::eval::EvalRow],
    outputs: &[lightspeed::bench::eval::Denoised],
) -> Result<String> {
    // the best of lightspeed's rows for the plots (OIDN's rows, appended, have no outputs here)
    let best = lightspeed::bench::eval::best_model_row(&rows[..outputs.len()], frames.len());
    lightspeed::bench::plot::scatter(
        &dir.join("scatter.png"),
        &frames.refs,
        (&rows[0], &outputs[0]),
        (&rows[best], &outputs[best]),
    )?;
    let (pick, k) = lightspeed::bench::eval::worst_and_best(&rows[best].per_frame_psnr, 4);
    let sheet: Vec<(String, Vec<&[f32]>)> = pick
        .iter()
        .enumerate()
        .map(|(r, &i)| {
            (
                format!(
                    "{} {}: noisy {:.2} dB | {} {:.2} dB | reference",
                    if r < k { "worst" } else { "best" },
                    frames.names[i],
                    rows[0].per_frame_psnr[i],
                    rows[best].method,
                    rows[best].per_frame_psnr[i]
                ),
                vec![
                    frames.noisy[i].as_slice(),
                    outputs[best][i].as_slice(),
                    frames.refs[i].as_slice(),
                ],
            )
        })
        .collect();
    lightspeed::bench::plot::contact_sheet(
        &dir.join("contact_sheet.png"),
        frames.w,
        frames.h,
        3,
        &sheet,
    )?;
    Ok(rows[best].method.clone())
}
