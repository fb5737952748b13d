//! `lightspeed study`: several training configurations on one dataset with one schedule, each
//! scored on held-out scenes, in one table (markdown + JSON) and one plot.
//!
//! The plan is a JSON file:
//!
//! ```json
//! { "data": "data/random-seed0-snap",
//!   "held_out": ["samples/random-test60"],
//!   "schedule": { "epochs1": 20, "epochs2": 10, "batch": 32, "lr": 0.001, "seed": 0 },
//!   "runs": [ { "name": "log1p" },
//!             { "name": "demod-aug", "transform": "demod", "aug_flips": true,
//!               "aug_permute": true, "aug_exposure": 1.0 } ] }
//! ```
//!
//! A run's fields default to `lightspeed train`'s defaults (depth 1, width 16, the four default
//! features, log1p, alpha 1, `"head": "direct"`; `"head": "kernel"` takes `kernel_size` (5),
//! `kernel_dilation` (1) and `kernel_scales` (1); `"phase2": false` trains the phase-2 epochs
//! in phase 1). The schedule's `lr_decay` is `train --lr-decay`'s. Unknown keys are errors. Each run trains into `OUT/runs/NAME`
//! (resumed from its checkpoint when it was interrupted, skipped when finished), then is scored:
//! PSNR, SSIM and ꟻLIP on the dataset's val and test splits (which a scene-split dataset holds out
//! by scene) and on the test split of every `held_out` folder, FLOPs per frame, frames/s of the
//! faster of tract and ONNX Runtime at batch 32, training wall time. Rows are cached in
//! `OUT/runs/NAME/study_row.json`; `OUT/study.md`, `study.json` and `study.png` (quality
//! against cost) are rewritten from all rows after each run.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Result;
use candle_core::Device;

use crate::checkpoint;
use crate::data::{Dataset, FeatureList, Split};
use crate::error::UsageError;
use crate::metrics::{flip_srgb, psnr_srgb, ssim_srgb};
use crate::model::{Head, ModelConfig, Transform};
use crate::train::{self, augment::Augment, LrDecay, TrainConfig};

fn d_depth() -> usize {
    1
}
fn d_width() -> usize {
    16
}
fn d_features() -> FeatureList {
    FeatureList::default_list()
}
fn d_transform() -> Transform {
    Transform::Log1p
}
fn d_alpha() -> f64 {
    1.0
}

/// One configuration of a plan.
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct RunSpec {
    pub name: String,
    #[serde(default = "d_depth")]
    pub depth: usize,
    #[serde(default = "d_width")]
    pub width: usize,
    #[serde(default = "d_features")]
    pub features: FeatureList,
    #[serde(default = "d_transform")]
    pub transform: Transform,
    #[serde(default = "d_alpha")]
    pub alpha: f64,
    /// `train --ssim-weight`.
    #[serde(default)]
    pub ssim_weight: f64,
    #[serde(default)]
    pub aug_flips: bool,
    #[serde(default)]
    pub aug_permute: bool,
    #[serde(default)]
    pub aug_exposure: f64,
    #[serde(default)]
    pub head: Head,
    #[serde(default = "d_kernel_size")]
    pub kernel_size: usize,
    #[serde(default = "d_kernel_dilation")]
    pub kernel_dilation: usize,
    #[serde(default = "d_kernel_scales")]
    pub kernel_scales: usize,
    /// `false`: no phase 2 (L2); the run spends the schedule's phase-2 epochs in phase 1
    /// instead, so that it trains as many epochs as the others (the published "phase 2
    /// off" ablation).
    #[serde(default = "d_true", skip_serializing_if = "is_true")]
    pub phase2: bool,
}

fn d_true() -> bool {
    true
}
fn is_true(b: &bool) -> bool {
    *b
}

fn d_kernel_size() -> usize {
    ModelConfig::default().kernel_size
}
fn d_kernel_dilation() -> usize {
    ModelConfig::default().kernel_dilation
}
fn d_kernel_scales() -> usize {
    ModelConfig::default().kernel_scales
}

fn d_e1() -> usize {
    30
}
fn d_e2() -> usize {
    20
}
fn d_batch() -> usize {
    32
}
fn d_lr() -> f64 {
    1e-3
}

/// The one schedule every run of a plan shares (defaults: the published one).
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct Schedule {
    #[serde(default = "d_e1")]
    pub epochs1: usize,
    #[serde(default = "d_e2")]
    pub epochs2: usize,
    #[serde(default = "d_batch")]
    pub batch: usize,
    #[serde(default = "d_lr")]
    pub lr: f64,
    #[serde(default)]
    pub seed: u64,
    #[serde(default)]
    pub max_train_views: usize,
    /// `"constant"` (the published schedule) or `"cosine"` (`train --lr-decay`).
    #[serde(default)]
    pub lr_decay: LrDecay,
}

#[derive(Debug, Clone, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct Plan {
    pub data: PathBuf,
    #[serde(default)]
    pub held_out: Vec<PathBuf>,
    pub schedule: Schedule,
    pub runs: Vec<RunSpec>,
}

/// PSNR, SSIM and ꟻLIP (clamped sRGB, peak 1) over one set of views.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Score {
    pub set: String,
    pub views: usize,
    pub psnr_db: f64,
    pub ssim: f64,
    /// Mean LDR ꟻLIP (absent in rows cached before it was measured).
    #[serde(default)]
    pub flip: Option<f64>,
}

/// One row of the study table.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Row {
    pub run: RunSpec,
    pub scores: Vec<Score>,
    pub mflop_per_frame: f64,
    pub frames_per_s: f64,
    pub runtime: String,
    pub train_seconds: f64,
}

impl Plan {
    /// Read and check a plan: unknown keys, duplicate or unsafe names, bad fields and a dataset
    /// without held-out val and test views are one error naming the file.
    pub fn read(path: &Path) -> Result<Plan> {
        let bad = |msg: String| UsageError(format!("{}: {msg}", path.display()));
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        let plan: Plan = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
        if plan.runs.is_empty() {
            return Err(bad("the plan has no runs".into()).into());
        }
        let mut names = std::collections::HashSet::new();
        for r in &plan.runs {
            let ok = !r.name.is_empty()
                && r.name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
                && !r.name.starts_with('.');
            if !ok {
                return Err(bad(format!(
                    "run name '{}' must be letters, digits, '-', '_' or '.'",
                    r.name
                ))
                .into());
            }
            if !names.insert(&r.name) {
                return Err(bad(format!("run '{}' is listed twice", r.name)).into());
            }
            let cfg = r.model();
            cfg.validate()
                .map_err(|e| bad(format!("run '{}': {e}", r.name)))?;
            if !(0.0..=1.0).contains(&r.alpha)
                || !(0.0..=16.0).contains(&r.aug_exposure)
                || !(0.0..=10.0).contains(&r.ssim_weight)
            {
                return Err(bad(format!(
                    "run '{}': alpha must be in [0, 1], aug_exposure in [0, 16] and \
                     ssim_weight in [0, 10]",
                    r.name
                ))
                .into());
            }
        }
        let s = &plan.schedule;
        if s.batch < 2 || s.epochs1 + s.epochs2 == 0 || !(s.lr.is_finite() && s.lr > 0.0) {
            return Err(bad(
                "schedule: batch >= 2, epochs1 + epochs2 >= 1 and a positive lr are needed".into(),
            )
            .into());
        }
        Ok(plan)
    }
}

impl RunSpec {
    pub fn model(&self) -> ModelConfig {
        ModelConfig {
            depth: self.depth,
            width: self.width,
            features: self.features.clone(),
            transform: self.transform,
            head: self.head,
            kernel_size: self.kernel_size,
            kernel_dilation: self.kernel_dilation,
            kernel_scales: self.kernel_scales,
        }
    }
    fn train_config(&self, plan: &Plan) -> TrainConfig {
        let s = &plan.schedule;
        TrainConfig {
            data: plan.data.clone(),
            model: self.model(),
            alpha: self.alpha,
            ssim_weight: self.ssim_weight,
            epochs_phase1: if self.phase2 {
                s.epochs1
            } else {
                s.epochs1 + s.epochs2
            },
            epochs_phase2: if self.phase2 { s.epochs2 } else { 0 },
            lr: s.lr,
            batch: s.batch,
            seed: s.seed,
            max_train_views: s.max_train_views,
            augment: Augment {
                flips: self.aug_flips,
                permute: self.aug_permute,
                exposure: self.aug_exposure,
            },
            lr_decay: s.lr_decay,
            init: None,
        }
    }
}

/// Score a trained run on one split of one dataset.
fn score(model: &crate::model::UNet, ds: &Dataset, split: Split, set: String) -> Result<Score> {
    let data = train::load_split(ds, split, &model.config, 0, &Device::Cpu)?;
    let pred = train::predict(model, &data, 64)?;
    let (h, w) = data.size;
    let n = data.len.max(1) as f64;
    let psnr = pred
        .iter()
        .zip(&data.refs)
        .map(|(p, r)| psnr_srgb(p, r).min(100.0))
        .sum::<f64>()
        / n;
    let ssim = pred
        .iter()
        .zip(&data.refs)
        .map(|(p, r)| ssim_srgb(p, r, 3, h, w))
        .sum::<f64>()
        / n;
    let flip = pred
        .iter()
        .zip(&data.refs)
        .map(|(p, r)| flip_srgb(p, r, h, w))
        .sum::<f64>()
        / n;
    Ok(Score {
        set,
        views: data.len,
        psnr_db: psnr,
        ssim,
        flip: Some(flip),
    })
}

/// Frames/s of the faster of tract and ONNX Runtime (where its library loads) at batch 32,
/// 64×64, over about a second each.
fn speed(dir: &Path, cfg: &ModelConfig) -> Result<(f64, String)> {
    use crate::runtime::{self, RuntimeKind};
    let m = crate::onnx::export_training_dir(dir, crate::onnx::Precision::Fp32)?;
    let (n, hw) = (32, 64 * 64);
    let x: Vec<f32> = (0..n * cfg.in_channels() * hw)
        .map(|i| (i % 97) as f32 / 97.0)
        .collect();
    let mut best = (0.0, String::from("-"));
    for rt in [RuntimeKind::Tract, RuntimeKind::Ort] {
        let Ok(den) = runtime::open(&m, rt, 0) else {
            continue;
        };
        den.run(&x, n, 64, 64)?; // warm-up
        let (t0, mut frames) = (Instant::now(), 0usize);
        while t0.elapsed().as_secs_f64() < 1.0 {
            den.run(&x, n, 64, 64)?;
            frames += n;
        }
        let fps = frames as f64 / t0.elapsed().as_secs_f64();
        if fps > best.0 {
            best = (fps, rt.name().to_string());
        }
    }
    Ok(best)
}

/// Run (or resume) a study; returns its rows in plan order.
pub fn study(plan: &Plan, out: &Path, stop: Arc<AtomicBool>) -> Result<Vec<Row>> {
    let ds = Dataset::open(&plan.data)?;
    let counts = ds.split_counts();
    for s in [Split::Val, Split::Test] {
        if counts[&s].views == 0 {
            return Err(UsageError(format!(
                "{}: no {s} views: a study scores on held-out scenes (render with \
                 --family random, which splits by scene)",
                plan.data.display()
            ))
            .into());
        }
    }
    let held: Vec<(String, Dataset)> = plan
        .held_out
        .iter()
        .map(|p| {
            let name = p
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| p.display().to_string());
            Dataset::open(p).map(|d| (name, d))
        })
        .collect::<Result<_, _>>()?;
    std::fs::create_dir_all(out.join("runs"))
        .map_err(|e| UsageError(format!("{}: cannot create: {e}", out.display())))?;
    let mut rows = vec![];
    for (i, r) in plan.runs.iter().enumerate() {
        let dir = out.join("runs").join(&r.name);
        let row_path = dir.join("study_row.json");
        let cfg = r.train_config(plan);
        if let Ok(text) = std::fs::read_to_string(&row_path) {
            let row: Row = serde_json::from_str(&text)
                .map_err(|e| UsageError(format!("{}: {e}", row_path.display())))?;
            if row.run == *r {
                eprintln!("study: run {}/{} {}: done", i + 1, plan.runs.len(), r.name);
                rows.push(row);
                continue;
            }
            return Err(UsageError(format!(
                "{}: run '{}' was made with other settings; rename it or remove the folder",
                dir.display(),
                r.name
            ))
            .into());
        }
        let resume = dir.join(checkpoint::CHECKPOINT).is_file();
        eprintln!(
            "study: run {}/{} {}{}",
            i + 1,
            plan.runs.len(),
            r.name,
            if resume { " (resuming)" } else { "" }
        );
        let report = if dir.join(checkpoint::REPORT).is_file() {
            checkpoint::require_report(&dir)?
        } else {
            train::train(&cfg, &dir, resume, stop.clone())?
        };
        let model = checkpoint::load_model(&dir, &Device::Cpu)?;
        let mut scores = vec![
            score(&model, &ds, Split::Val, "val".into())?,
            score(&model, &ds, Split::Test, "test".into())?,
        ];
        for (name, d) in &held {
            scores.push(score(&model, d, Split::Test, name.clone())?);
        }
        let (fps, runtime) = speed(&dir, &model.config)?;
        let row = Row {
            run: r.clone(),
            scores,
            mflop_per_frame: crate::model::flops_per_pixel(&model.config) * 4096.0 / 1e6,
            frames_per_s: fps,
            runtime,
            train_seconds: report.wall_seconds,
        };
        let text = serde_json::to_string_pretty(&row)?;
        crate::io::write_atomic(&row_path, |tmp| std::fs::write(tmp, text.as_bytes()))?;
        rows.push(row);
        write_outputs(plan, out, &rows)?;
    }
    write_outputs(plan, out, &rows)?;
    Ok(rows)
}

/// The markdown table of a study.
pub fn table(plan: &Plan, rows: &[Row]) -> String {
    let sets: Vec<String> = rows
        .first()
        .map(|r| r.scores.iter().map(|s| s.set.clone()).collect())
        .unwrap_or_default();
    let mut s = format!(
        "Schedule: {} + {} epochs, batch {}, lr {}{}, seed {}{} on {}; PSNR (dB) / SSIM on \
         clamped sRGB, peak 1.\n\n| run | transform | head | aug | loss | depth | width | \
         features |",
        plan.schedule.epochs1,
        plan.schedule.epochs2,
        plan.schedule.batch,
        plan.schedule.lr,
        match plan.schedule.lr_decay {
            LrDecay::Constant => "",
            LrDecay::Cosine => " (cosine decay)",
        },
        plan.schedule.seed,
        if plan.schedule.max_train_views > 0 {
            format!(", at most {} train views", plan.schedule.max_train_views)
        } else {
            String::new()
        },
        plan.data.display()
    );
    for set in &sets {
        s += &format!(" {set} PSNR | {set} SSIM | {set} ꟻLIP |");
    }
    s += " MFLOP/frame | frames/s | train s |\n|---|---|---|---|---|---:|---:|---|";
    s += &"---:|".repeat(3 * sets.len() + 3);
    s += "\n";
    for r in rows {
        let aug = [
            (r.run.aug_flips, "flips".to_string()),
            (r.run.aug_permute, "permute".to_string()),
            (
                r.run.aug_exposure > 0.0,
                format!("exposure {}", r.run.aug_exposure),
            ),
        ]
        .into_iter()
        .filter(|(on, _)| *on)
        .map(|(_, n)| n)
        .collect::<Vec<_>>()
        .join(", ");
        let head = match r.run.head {
            Head::Direct => "direct".to_string(),
            Head::Kernel => {
                let mut h = format!("kernel {}", r.run.kernel_size);
                if r.run.kernel_dilation != 1 {
                    h += &format!(" dil {}", r.run.kernel_dilation);
                }
                if r.run.kernel_scales != 1 {
                    h += &format!(" ×{} scales", r.run.kernel_scales);
                }
                h
            }
        };
        // phase 1's loss, then phase 2's (L2) when the run has one
        let mut p1 = if r.run.alpha == 1.0 {
            "L1".to_string()
        } else {
            format!("{}·L1 + {}·HFEN", r.run.alpha, 1.0 - r.run.alpha)
        };
        if r.run.ssim_weight > 0.0 {
            p1 += &format!(" + {}·(1 − SSIM)", r.run.ssim_weight);
        }
        let phase2 = r.run.phase2 && plan.schedule.epochs2 > 0;
        let loss = if phase2 { format!("{p1} → L2") } else { p1 };
        s += &format!(
            "| {} | {} | {} | {} | {loss} | {} | {} | {} |",
            r.run.name,
            serde_json::to_value(r.run.transform)
                .ok()
                .and_then(|v| v.as_str().map(String::from))
                .unwrap_or_default(),
            head,
            if aug.is_empty() { "-".into() } else { aug },
            r.run.depth,
            r.run.width,
            r.run.features
        );
        for sc in &r.scores {
            let flip = sc.flip.map_or("-".into(), |f| format!("{f:.4}"));
            s += &format!(" {:.2} | {:.4} | {flip} |", sc.psnr_db, sc.ssim);
        }
        s += &format!(
            " {:.1} | {} ({}) | {:.0} |\n",
            r.mflop_per_frame,
            crate::bench::fmt_fps(r.frames_per_s),
            r.runtime,
            r.train_seconds
        );
    }
    s
}

fn write_outputs(plan: &Plan, out: &Path, rows: &[Row]) -> Result<()> {
    let md = table(plan, rows);
    crate::io::write_atomic(&out.join("study.md"), |tmp| {
        std::fs::write(tmp, md.as_bytes())
    })?;
    let json = serde_json::to_string_pretty(&serde_json::json!({ "plan": plan, "rows": rows }))?;
    crate::io::write_atomic(&out.join("study.json"), |tmp| {
        std::fs::write(tmp, json.as_bytes())
    })?;
    if let Err(e) = plot(&out.join("study.png"), rows) {
        eprintln!("study: warning: plot not written: {e}");
    }
    Ok(())
}

/// Test PSNR against MFLOP per frame, one labelled point per run (val as hollow circles).
fn plot(path: &Path, rows: &[Row]) -> Result<()> {
    use plotters::prelude::*;
    crate::train::plot::ensure_font()?;
    let pts = |set: &str| -> Vec<(f64, f64, String)> {
        rows.iter()
            .filter_map(|r| {
                r.scores
                    .iter()
                    .find(|s| s.set == set)
                    .map(|s| (r.mflop_per_frame, s.psnr_db, r.run.name.clone()))
            })
            .collect()
    };
    let (test, val) = (pts("test"), pts("val"));
    let all: Vec<&(f64, f64, String)> = test.iter().chain(&val).collect();
    let (x0, x1) = all
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
            (a.min(p.0), b.max(p.0))
        });
    let (y0, y1) = all
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
            (a.min(p.1), b.max(p.1))
        });
    let (xp, yp) = (((x1 - x0) * 0.2).max(5.0), ((y1 - y0) * 0.15).max(0.3));
    crate::io::write_atomic(path, |tmp| -> Result<()> {
        let root = BitMapBackend::new(tmp, (900, 560)).into_drawing_area();
        root.fill(&WHITE)?;
        let mut c = ChartBuilder::on(&root)
            .caption(
                "Study: PSNR on held-out scenes against cost",
                ("sans-serif", 22),
            )
            .margin(14)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d((x0 - xp)..(x1 + xp), (y0 - yp)..(y1 + yp))?;
        c.configure_mesh()
            .x_desc("MFLOP per 64x64 frame")
            .y_desc("PSNR (dB, clamped sRGB)")
            .draw()?;
        c.draw_series(
            val.iter()
                .map(|(x, y, _)| Circle::new((*x, *y), 5, BLUE.stroke_width(2))),
        )?
        .label("val scenes")
        .legend(|(x, y)| Circle::new((x + 10, y), 5, BLUE.stroke_width(2)));
        c.draw_series(
            test.iter()
                .map(|(x, y, _)| Circle::new((*x, *y), 5, RED.filled())),
        )?
        .label("test scenes")
        .legend(|(x, y)| Circle::new((x + 10, y), 5, RED.filled()));
        c.draw_series(test.iter().map(|(x, y, name)| {
            Text::new(name.clone(), (*x, *y), ("sans-serif", 15).into_font())
        }))?;
        c.configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
        root.present()?;
        Ok(())
    })
}
