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
//! A run's fields are those of [`ModelConfig`] and [`Recipe`], the schedule's those of
//! [`Schedule`]; each one left out takes that struct's `Default`, which `lightspeed train`'s
//! flags take too. `"phase2": false` trains the phase-2 epochs in phase 1. Unknown keys are
//! errors. Each run trains into `OUT/runs/NAME`
//! (resumed from its checkpoint when it was interrupted, skipped when finished), then is scored:
//! PSNR, SSIM and ꟻLIP on the dataset's val and test splits (which a scene-split dataset holds out
//! by scene) and on the test split of every `held_out` folder, FLOPs per frame, frames/s of the
//! fastest of tract, ONNX Runtime and OpenVINO (fp32, OpenVINO bf16 where the CPU has bf16
//! units, and ONNX Runtime and OpenVINO int8 on the run's int8 export calibrated on training
//! frames, whose test-split quality is scored too; batch 32; once all runs are trained, every
//! run is timed again in three rounds, the runs taking turns, so that they share the machine's
//! drift), training wall time. With an `"oidn"` file (python_check/oidn_baseline.py's JSON for
//! `data`'s test split) OIDN fast and high are rows too, timed by oidnBenchmark in the same
//! run, and `OUT/pareto.png` plots test PSNR (of the file that was timed: the int8 export's
//! where int8 is the fastest) against frames/s with them. Rows are cached in
//! `OUT/runs/NAME/study_row.json`; `OUT/study.md`, `study.json` and `study.png` (quality
//! against cost) are rewritten from all rows after each run.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use anyhow::Result;
use candle_core::Device;

use crate::checkpoint;
use crate::data::{Dataset, Split};
use crate::error::UsageError;
use crate::metrics::score_views;
use crate::model::{Head, ModelConfig, Pyramid};
use crate::onnx::OnnxModel;
use crate::train::{self, LrDecay, Recipe, Schedule, TrainConfig};

/// One configuration of a plan: a name, the architecture ([`ModelConfig`]) and the loss and
/// augmentation ([`Recipe`]), each field defaulting to theirs.
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
pub struct RunSpec {
    pub name: String,
    #[serde(flatten)]
    pub model: ModelConfig,
    #[serde(flatten)]
    pub recipe: Recipe,
    /// `false`: no phase 2 (L2); the run spends the schedule's phase-2 epochs in phase 1
    /// instead, so that it trains as many epochs as the others (the published "phase 2
    /// off" ablation).
    #[serde(default = "d_true", skip_serializing_if = "is_true")]
    pub phase2: bool,
    /// Keys that none of the above has (serde cannot deny unknown fields through
    /// `flatten`): [`Plan::read`] refuses a run that has any.
    #[serde(flatten, skip_serializing)]
    pub unknown: std::collections::BTreeMap<String, serde_json::Value>,
}

fn d_true() -> bool {
    true
}
fn is_true(b: &bool) -> bool {
    *b
}

#[derive(Debug, Clone, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct Plan {
    pub data: PathBuf,
    #[serde(default)]
    pub held_out: Vec<PathBuf>,
    #[serde(default)]
    pub schedule: Schedule,
    pub runs: Vec<RunSpec>,
    /// OIDN's quality on `data`'s test split (python_check/oidn_baseline.py's JSON): with it,
    /// the study also times OIDN with oidnBenchmark in its own run and adds OIDN fast and high
    /// to the table and to the quality-against-speed plot (`pareto.png`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub oidn: Option<PathBuf>,
}

/// OIDN at one quality, as a study row: its scores on the plan's test split (from the plan's
/// `oidn` file) and its frames/s (oidnBenchmark, the faster of one frame per call and 16×16
/// frames tiled into one image).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct OidnPoint {
    pub name: String,
    pub psnr_db: f64,
    pub ssim: f64,
    pub flip: Option<f64>,
    pub frames_per_s: f64,
    pub timed_as: String,
}

/// A plan's `oidn` file, read and checked before any training: OIDN's rows for the test split
/// of the plan's data (`test_views` views).
fn read_oidn_doc(plan: &Plan, test_views: usize) -> Result<Option<crate::bench::eval::OidnDoc>> {
    let Some(path) = &plan.oidn else {
        return Ok(None);
    };
    let doc = crate::bench::read_oidn(path)?;
    if doc.split != "test" || doc.frames != test_views {
        return Err(UsageError(format!(
            "{}: OIDN was scored on {} views of the {} split; the study's test split has {} \
             (run python_check/oidn_baseline.py {} --split test)",
            path.display(),
            doc.frames,
            doc.split,
            test_views,
            plan.data.display()
        ))
        .into());
    }
    Ok(Some(doc))
}

/// OIDN fast and high as study rows: `doc`'s scores, timed now by oidnBenchmark (the faster
/// of its image sizes per quality), or with the timing of `cached` (the points an earlier
/// invocation timed beside the runs) where it has both.
fn oidn_points(
    doc: &crate::bench::eval::OidnDoc,
    cached: Option<&[OidnPoint]>,
) -> Result<Vec<OidnPoint>> {
    const QUALITIES: [&str; 2] = ["fast", "high"];
    let from_cache = |q: &str| cached?.iter().find(|p| p.name == format!("OIDN {q}"));
    // (quality, frames/s, how it was timed)
    let timing: Vec<(&str, f64, String)> = if QUALITIES.iter().all(|q| from_cache(q).is_some()) {
        eprintln!("study: OIDN's timing kept from the invocation that timed the rows (oidn.json)");
        QUALITIES
            .iter()
            .filter_map(|q| from_cache(q).map(|t| (*q, t.frames_per_s, t.timed_as.clone())))
            .collect()
    } else {
        eprintln!("study: timing OIDN with oidnBenchmark ...");
        let speed = crate::bench::oidn::run(64, 64, 16, crate::runtime::thread_count(0))?;
        QUALITIES
            .iter()
            .filter_map(|q| {
                speed
                    .iter()
                    .filter(|r| r.quality == *q)
                    .max_by(|a, b| a.frames_per_s.total_cmp(&b.frames_per_s))
                    .map(|b| (*q, b.frames_per_s, format!("{} per call", b.image)))
            })
            .collect()
    };
    Ok(timing
        .into_iter()
        .filter_map(|(q, frames_per_s, timed_as)| {
            let row = doc.rows.iter().find(|r| r.method == format!("oidn {q}"))?;
            Some(OidnPoint {
                name: format!("OIDN {q}"),
                psnr_db: row.psnr_db,
                ssim: row.ssim,
                flip: row.flip,
                frames_per_s,
                timed_as,
            })
        })
        .collect())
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
    /// The run's int8 export ([`int8_export`]) scored on the test split ([`score_int8`]);
    /// absent in rows cached before int8 was timed, or where no int8 runtime loads.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub int8_test: Option<Score>,
}

impl Row {
    /// The test PSNR of the file its frames/s were timed on: the int8 export's where an int8
    /// row was the fastest, else the trained model's.
    pub fn timed_test_psnr(&self) -> Option<f64> {
        if self.runtime.ends_with(" int8") {
            if let Some(q) = &self.int8_test {
                return Some(q.psnr_db);
            }
        }
        self.scores
            .iter()
            .find(|s| s.set == "test")
            .map(|s| s.psnr_db)
    }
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
            if let Some(k) = r.unknown.keys().next() {
                return Err(bad(format!("run '{}': unknown field `{k}`", r.name)).into());
            }
            r.model
                .validate()
                .map_err(|e| bad(format!("run '{}': {e}", r.name)))?;
            r.recipe
                .validate()
                .map_err(|e| bad(format!("run '{}': {e}", r.name)))?;
        }
        plan.schedule
            .validate()
            .map_err(|e| bad(format!("schedule: {e}")))?;
        Ok(plan)
    }
}

impl RunSpec {
    fn train_config(&self, plan: &Plan) -> TrainConfig {
        let mut schedule = plan.schedule.clone();
        if !self.phase2 {
            schedule.epochs1 += schedule.epochs2;
            schedule.epochs2 = 0;
        }
        TrainConfig::new(
            plan.data.clone(),
            self.model.clone(),
            &self.recipe,
            &schedule,
            None,
        )
    }
}

/// Score a trained run on one split of one dataset.
fn score(model: &crate::model::UNet, ds: &Dataset, split: Split, set: String) -> Result<Score> {
    let data = train::load_split(ds, split, &model.config, 0, &Device::Cpu)?;
    let pred = train::predict(model, &data, 64)?;
    let (h, w) = data.size;
    let q = score_views(&pred, &data.refs, h, w);
    Ok(Score {
        set,
        views: data.len,
        psnr_db: q.psnr_db,
        ssim: q.ssim,
        flip: Some(q.flip),
    })
}

/// Frames/s of the fastest of tract, ONNX Runtime and OpenVINO (where their libraries load) in
/// fp32, OpenVINO in bf16 where the CPU has bf16 units ([`Capabilities::bf16_units`]), and
/// ONNX Runtime and OpenVINO in int8 on the run's int8 export `m8` ([`int8_export`]), at batch
/// 32, 64×64: the median call of about a second of calls each. On the Zen 5 (AVX512-BF16 and
/// VNNI) OpenVINO int8 is the fastest row of `bench` for the shipped tiers, 1.14× their bf16
/// (2026-12-25), so a front timed without it understates every point.
///
/// [`Capabilities::bf16_units`]: crate::cpu::Capabilities::bf16_units
fn speed(dir: &Path, cfg: &ModelConfig, m8: &OnnxModel) -> Result<(f64, String)> {
    use crate::runtime::{self, ComputePrecision, RuntimeKind};
    let m = crate::onnx::export_training_dir(dir, crate::onnx::Precision::Fp32)?;
    let (n, hw) = (32, 64 * 64);
    let x: Vec<f32> = (0..n * cfg.in_channels() * hw)
        .map(|i| (i % 97) as f32 / 97.0)
        .collect();
    let mut rows = vec![
        (RuntimeKind::Tract, ComputePrecision::Fp32),
        (RuntimeKind::Ort, ComputePrecision::Fp32),
        (RuntimeKind::Openvino, ComputePrecision::Fp32),
    ];
    if crate::cpu::Capabilities::detect().bf16_units() {
        rows.push((RuntimeKind::Openvino, ComputePrecision::Bf16));
    }
    rows.push((RuntimeKind::Ort, ComputePrecision::Int8));
    rows.push((RuntimeKind::Openvino, ComputePrecision::Int8));
    let mut best = (0.0, String::from("-"));
    for (rt, p) in rows {
        let file = if p == ComputePrecision::Int8 { m8 } else { &m };
        let Ok(den) = runtime::open_as(file, rt, 0, Some(p)) else {
            continue;
        };
        let times = crate::bench::timing::repeat(1, 1.0, 2.0, || den.run(&x, n, 64, 64).map(drop))?;
        let fps = n as f64 / crate::bench::timing::percentile(&times, 50.0);
        if fps > best.0 {
            best = match p {
                ComputePrecision::Fp32 => (fps, rt.name().to_string()),
                _ => (fps, format!("{} {}", rt.name(), p.name())),
            };
        }
    }
    Ok(best)
}

/// A run's int8 export, calibrated on [`DEFAULT_CALIB_FRAMES`] training frames of the plan's
/// `data` (never a val or test frame) with the default weight bits: the file `export-onnx
/// --precision int8 --calibrate DATA` writes for the run's checkpoint.
///
/// [`DEFAULT_CALIB_FRAMES`]: crate::onnx::quant::DEFAULT_CALIB_FRAMES
fn int8_export(dir: &Path, data: &Path) -> Result<OnnxModel> {
    crate::onnx::export_calibrated(
        dir,
        data,
        crate::onnx::quant::DEFAULT_CALIB_FRAMES,
        crate::onnx::quant::DEFAULT_WEIGHT_BITS,
    )
}

/// The int8 export's quality on the test split of the plan's data, run by OpenVINO (ONNX
/// Runtime where OpenVINO's library does not load): the quality of the file the int8 rows
/// time. None when neither runtime loads. Its set is named after the runtime.
fn score_int8(m8: &OnnxModel, data: &Path) -> Result<Option<Score>> {
    use crate::runtime::RuntimeKind;
    let frames = crate::bench::load_frames(data, Some(Split::Test), &m8.meta.config, 0)?;
    for rt in [RuntimeKind::Openvino, RuntimeKind::Ort] {
        let Ok((y, _)) = crate::bench::eval::denoise_frames(
            m8,
            rt,
            0,
            None,
            &frames,
            std::time::Duration::from_secs(86_400),
            None,
        ) else {
            continue;
        };
        let q = score_views(&y, &frames.refs, frames.h, frames.w);
        return Ok(Some(Score {
            set: format!("test, int8 on {}", rt.name()),
            views: y.len(),
            psnr_db: q.psnr_db,
            ssim: q.ssim,
            flip: Some(q.flip),
        }));
    }
    Ok(None)
}

/// Rounds of the study's last timing ([`retime`]).
pub const SPEED_ROUNDS: usize = 3;

/// Every run timed again once all are trained (when this invocation scored one; a rerun of
/// a finished study keeps its rows, and removing the `study_row.json` files re-times them
/// all): [`SPEED_ROUNDS`] rounds, the runs taking turns within each, each run scoring its
/// fastest round. The timing right after a run's training
/// is one sample of a machine whose speed drifts: on the 2-core Zen 5 VM one such timing of
/// the same file varied by up to 2.7× between study runs, and runs timed minutes apart are
/// not comparable; interleaving puts every run under the same drift.
fn retime(rows: &mut [Row], dirs: &[PathBuf], data: &Path) -> Result<()> {
    eprintln!("study: timing every run again, {SPEED_ROUNDS} rounds, the runs taking turns ...");
    let m8: Vec<OnnxModel> = dirs
        .iter()
        .map(|d| int8_export(d, data))
        .collect::<Result<_>>()?;
    let mut best = vec![(0.0f64, String::from("-")); rows.len()];
    for _ in 0..SPEED_ROUNDS {
        for (i, (row, dir)) in rows.iter().zip(dirs).enumerate() {
            let (fps, rt) = speed(dir, &row.run.model, &m8[i])?;
            if fps > best[i].0 {
                best[i] = (fps, rt);
            }
        }
    }
    for (row, (fps, rt)) in rows.iter_mut().zip(best) {
        row.frames_per_s = fps;
        row.runtime = rt;
    }
    Ok(())
}

/// A run's cached row, written whole or not at all.
fn write_row(path: &Path, row: &Row) -> Result<()> {
    let text = serde_json::to_string_pretty(row)?;
    crate::io::write_atomic(path, |tmp| std::fs::write(tmp, text.as_bytes()))
}

/// Run (or resume) a study; returns its rows in plan order.
pub fn study(plan: &Plan, out: &Path, stop: Arc<AtomicBool>) -> Result<Vec<Row>> {
    let ds = Dataset::open(&plan.data)?;
    let counts = ds.split_counts();
    for s in [Split::Val, Split::Test] {
        if counts[&s].views == 0 {
            return Err(UsageError(format!(
                "{}: no {s} views: a study scores on held-out scenes (render with \
                 --family random or structured, which split by scene)",
                plan.data.display()
            ))
            .into());
        }
    }
    let oidn_doc = read_oidn_doc(plan, counts[&Split::Test].views)?;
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
    let mut dirs = vec![];
    let mut scored_now = false;
    for (i, r) in plan.runs.iter().enumerate() {
        let dir = out.join("runs").join(&r.name);
        dirs.push(dir.clone());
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
        let m8 = int8_export(&dir, &plan.data)?;
        let int8_test = score_int8(&m8, &plan.data)?;
        let (fps, runtime) = speed(&dir, &model.config, &m8)?;
        scored_now = true;
        let row = Row {
            run: r.clone(),
            scores,
            mflop_per_frame: crate::model::flops_per_pixel(&model.config) * 4096.0 / 1e6,
            frames_per_s: fps,
            runtime,
            train_seconds: report.wall_seconds,
            int8_test,
        };
        write_row(&row_path, &row)?;
        rows.push(row);
        write_outputs(plan, out, &rows, &[])?;
    }
    // a rerun of a finished study keeps its timing; one that scored a run times them all
    if scored_now {
        retime(&mut rows, &dirs, &plan.data)?;
        for (row, dir) in rows.iter().zip(&dirs) {
            write_row(&dir.join("study_row.json"), row)?;
        }
    }
    // OIDN is timed beside the runs: a rerun that timed no run keeps the OIDN timing of the
    // run that did (OUT/oidn.json), with the scores of the plan's file
    let oidn = match &oidn_doc {
        Some(doc) => {
            let cached = if scored_now {
                None
            } else {
                std::fs::read_to_string(out.join("oidn.json"))
                    .ok()
                    .and_then(|t| serde_json::from_str::<Vec<OidnPoint>>(&t).ok())
            };
            oidn_points(doc, cached.as_deref())?
        }
        None => vec![],
    };
    write_outputs(plan, out, &rows, &oidn)?;
    Ok(rows)
}

/// OIDN's rows under the study table: the test split's scores and its speed.
pub fn oidn_table(points: &[OidnPoint]) -> String {
    let mut s = String::from(
        "\n| baseline | test PSNR | SSIM | ꟻLIP | frames/s (oidnBenchmark) |\n|---|---:|---:|---:|---:|\n",
    );
    for p in points {
        s += &format!(
            "| {} | {:.2} | {:.4} | {} | {} ({}) |\n",
            p.name,
            p.psnr_db,
            p.ssim,
            p.flip.map_or("-".into(), |f| format!("{f:.4}")),
            crate::bench::fmt_fps(p.frames_per_s),
            p.timed_as
        );
    }
    s
}

/// PSNR on the test split against frames/s (log scale): one labelled point per run, OIDN
/// fast and high as squares — the quality-against-speed front.
pub fn pareto_plot(path: &Path, rows: &[Row], oidn: &[OidnPoint]) -> Result<()> {
    use plotters::prelude::*;
    crate::train::plot::ensure_font()?;
    let runs: Vec<(f64, f64, String)> = rows
        .iter()
        .filter_map(|r| {
            let psnr = r.timed_test_psnr()?;
            (r.frames_per_s > 0.0).then(|| (r.frames_per_s, psnr, r.run.name.clone()))
        })
        .collect();
    let pts: Vec<(f64, f64)> = runs
        .iter()
        .map(|p| (p.0, p.1))
        .chain(oidn.iter().map(|o| (o.frames_per_s, o.psnr_db)))
        .collect();
    if pts.is_empty() {
        return Ok(());
    }
    let (x0, x1, y0, y1) = pts.iter().fold(
        (f64::INFINITY, 0.0f64, f64::INFINITY, f64::NEG_INFINITY),
        |(a, b, c, d), p| (a.min(p.0), b.max(p.0), c.min(p.1), d.max(p.1)),
    );
    let yp = ((y1 - y0) * 0.15).max(0.3);
    crate::io::write_atomic(path, |tmp| -> Result<()> {
        let root = BitMapBackend::new(tmp, (900, 560)).into_drawing_area();
        root.fill(&WHITE)?;
        let mut c = ChartBuilder::on(&root)
            .caption(
                "PSNR on held-out scenes against frames/s (64x64, this CPU)",
                ("sans-serif", 22),
            )
            .margin(14)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(((x0 / 1.6)..(x1 * 1.6)).log_scale(), (y0 - yp)..(y1 + yp))?;
        c.configure_mesh()
            .x_desc("frames/s (log scale)")
            .y_desc("PSNR (dB, clamped sRGB)")
            .draw()?;
        c.draw_series(
            runs.iter()
                .map(|(x, y, _)| Circle::new((*x, *y), 5, BLUE.filled())),
        )?
        .label("lightspeed (study runs)")
        .legend(|(x, y)| Circle::new((x + 10, y), 5, BLUE.filled()));
        let at: Vec<(i32, i32)> = runs.iter().map(|r| c.backend_coord(&(r.0, r.1))).collect();
        let offsets = label_offsets(&at, &runs.iter().map(|r| r.2.len()).collect::<Vec<_>>());
        c.draw_series(runs.iter().zip(offsets).map(|((x, y, name), d)| {
            // a label moved off its line gets a leader from the point to its nearer end
            let end = (
                if d.0 > 0 {
                    d.0
                } else {
                    d.0 + 7 * name.len() as i32
                },
                d.1 + 7,
            );
            let leader = if d.1 == -7 {
                vec![(0, 0)]
            } else {
                vec![(0, 0), end]
            };
            EmptyElement::at((*x, *y))
                + PathElement::new(leader, BLACK.mix(0.5))
                + Text::new(name.clone(), d, ("sans-serif", 14).into_font())
        }))?;
        c.draw_series(oidn.iter().map(|o| {
            Rectangle::new(
                [
                    (o.frames_per_s / 1.04, o.psnr_db - yp * 0.05),
                    (o.frames_per_s * 1.04, o.psnr_db + yp * 0.05),
                ],
                RED.filled(),
            )
        }))?
        .label("OIDN 2.5 (oidnBenchmark)")
        .legend(|(x, y)| Rectangle::new([(x + 5, y - 5), (x + 15, y + 5)], RED.filled()));
        c.draw_series(oidn.iter().map(|o| {
            Text::new(
                o.name.clone(),
                (o.frames_per_s, o.psnr_db),
                ("sans-serif", 14).into_font(),
            )
        }))?;
        c.configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
        root.present()?;
        Ok(())
    })
}

/// Pixel offsets for the labels of points at pixels `at` (labels `chars` long, 14-px text):
/// beside each point, right or else left, moved up or down in steps of a line until the label
/// covers no point and no label placed before it, so that a cluster of points stays readable.
fn label_offsets(at: &[(i32, i32)], chars: &[usize]) -> Vec<(i32, i32)> {
    const LINE: i32 = 15;
    let overlap =
        |r: &[i32; 4], p: &[i32; 4]| r[0] < p[2] && p[0] < r[2] && r[1] < p[3] && p[1] < r[3];
    let mut placed: Vec<[i32; 4]> = at
        .iter()
        .map(|&(x, y)| [x - 5, y - 5, x + 5, y + 5])
        .collect();
    let mut out = vec![];
    for (&(x, y), &n) in at.iter().zip(chars) {
        let w = 7 * n as i32;
        let steps =
            (0..12).map(|k| -LINE / 2 + if k % 2 == 0 { k / 2 } else { -(k + 1) / 2 } * LINE);
        let candidates = steps
            .clone()
            .map(|dy| (7, dy))
            .chain(steps.map(|dy| (-7 - w, dy)));
        let rect = |(dx, dy): (i32, i32)| [x + dx, y + dy, x + dx + w, y + dy + LINE];
        let d = candidates
            .into_iter()
            .find(|&d| !placed.iter().any(|p| overlap(&rect(d), p)))
            .unwrap_or((7, -LINE / 2));
        placed.push(rect(d));
        out.push(d);
    }
    out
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
    s += " test PSNR, int8 | MFLOP/frame | frames/s | train s |\n|---|---|---|---|---|---:|---:|---|";
    s += &"---:|".repeat(3 * sets.len() + 4);
    s += "\n";
    for r in rows {
        let aug = [
            (r.run.recipe.aug_flips, "flips".to_string()),
            (r.run.recipe.aug_permute, "permute".to_string()),
            (
                r.run.recipe.aug_exposure > 0.0,
                format!("exposure {}", r.run.recipe.aug_exposure),
            ),
        ]
        .into_iter()
        .filter(|(on, _)| *on)
        .map(|(_, n)| n)
        .collect::<Vec<_>>()
        .join(", ");
        let head = match r.run.model.head {
            Head::Direct => "direct".to_string(),
            Head::Kernel => {
                let mut h = format!("kernel {}", r.run.model.kernel_size);
                if r.run.model.kernel_dilation != 1 {
                    h += &format!(" dil {}", r.run.model.kernel_dilation);
                }
                if r.run.model.kernel_scales != 1 {
                    h += &format!(" ×{} scales", r.run.model.kernel_scales);
                }
                if r.run.model.kernel_pyramid == Pyramid::Pooled {
                    h += " pooled";
                }
                if r.run.model.albedo_detail {
                    h += " +albedo detail";
                }
                if r.run.model.stem {
                    h += " +stem";
                }
                h
            }
        };
        // phase 1's loss, then phase 2's (L2) when the run has one
        let mut p1 = if r.run.recipe.alpha == 1.0 {
            "L1".to_string()
        } else {
            format!(
                "{}·L1 + {}·HFEN",
                r.run.recipe.alpha,
                1.0 - r.run.recipe.alpha
            )
        };
        if r.run.recipe.ssim_weight > 0.0 {
            p1 += &format!(" + {}·(1 − SSIM)", r.run.recipe.ssim_weight);
        }
        let phase2 = r.run.phase2 && plan.schedule.epochs2 > 0;
        let loss = if phase2 { format!("{p1} → L2") } else { p1 };
        s += &format!(
            "| {} | {} | {} | {} | {loss} | {} | {} | {} |",
            r.run.name,
            serde_json::to_value(r.run.model.transform)
                .ok()
                .and_then(|v| v.as_str().map(String::from))
                .unwrap_or_default(),
            head,
            if aug.is_empty() { "-".into() } else { aug },
            r.run.model.depth,
            if r.run.model.widths.is_empty() {
                r.run.model.width.to_string()
            } else {
                r.run.model.widths_label()
            },
            r.run.model.features
        );
        for sc in &r.scores {
            let flip = sc.flip.map_or("-".into(), |f| format!("{f:.4}"));
            s += &format!(" {:.2} | {:.4} | {flip} |", sc.psnr_db, sc.ssim);
        }
        s += &format!(
            " {} | {:.1} | {} ({}) | {:.0} |\n",
            r.int8_test
                .as_ref()
                .map_or("-".into(), |q| format!("{:.2}", q.psnr_db)),
            r.mflop_per_frame,
            crate::bench::fmt_fps(r.frames_per_s),
            r.runtime,
            r.train_seconds
        );
    }
    s
}

/// study.md, study.json and study.png from the rows so far; with OIDN's points (after the
/// last run of a plan with an `oidn` file) also their rows in study.md, oidn.json and
/// pareto.png.
fn write_outputs(plan: &Plan, out: &Path, rows: &[Row], oidn: &[OidnPoint]) -> Result<()> {
    let mut md = table(plan, rows);
    if !oidn.is_empty() {
        md += &oidn_table(oidn);
        let json = serde_json::to_string_pretty(oidn)?;
        crate::io::write_atomic(&out.join("oidn.json"), |tmp| {
            std::fs::write(tmp, json.as_bytes())
        })?;
        pareto_plot(&out.join("pareto.png"), rows, oidn)?;
    }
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

/// `study --report DIR`: the study's table (each number with its place in report.json, which
/// is study.json) and its quality-against-cost plot, in one self-contained report.html.
pub fn write_report(plan: &Plan, rows: &[Row], out: &Path, dir: &Path) -> Result<()> {
    use crate::bench::report::{esc, finish, num, page_start, Figure};
    use std::fmt::Write as _;
    let mut h = page_start(&format!(
        "lightspeed study: {} runs on {}",
        rows.len(),
        plan.data.display()
    ));
    let schedule = table(plan, rows);
    let _ = writeln!(
        h,
        "<p>{}</p>",
        esc(schedule.lines().next().unwrap_or_default())
    );
    let sets: Vec<String> = rows
        .first()
        .map(|r| r.scores.iter().map(|s| s.set.clone()).collect())
        .unwrap_or_default();
    h += "<h2>Runs</h2>\n<table id=\"runs\">\n<thead><tr><th>run</th><th>MFLOP/frame</th>\
          <th>frames/s</th><th>runtime</th><th>train s</th>";
    for set in &sets {
        let _ = write!(
            h,
            "<th>{0} PSNR dB</th><th>{0} SSIM</th><th>{0} ꟻLIP</th>",
            esc(set)
        );
    }
    h += "<th>test PSNR dB, int8</th></tr></thead>\n<tbody>\n";
    for (i, r) in rows.iter().enumerate() {
        let _ = write!(
            h,
            "<tr><td>{}</td>{}{}<td>{}</td>{}",
            esc(&r.run.name),
            num(
                &format!("/rows/{i}/mflop_per_frame"),
                Some(r.mflop_per_frame),
                1
            ),
            num(&format!("/rows/{i}/frames_per_s"), Some(r.frames_per_s), 0),
            esc(&r.runtime),
            num(
                &format!("/rows/{i}/train_seconds"),
                Some(r.train_seconds),
                0
            ),
        );
        for (j, sc) in r.scores.iter().enumerate() {
            let p = format!("/rows/{i}/scores/{j}");
            h += &num(&format!("{p}/psnr_db"), Some(sc.psnr_db), 2);
            h += &num(&format!("{p}/ssim"), Some(sc.ssim), 4);
            h += &num(&format!("{p}/flip"), sc.flip, 4);
        }
        h += &num(
            &format!("/rows/{i}/int8_test/psnr_db"),
            r.int8_test.as_ref().map(|q| q.psnr_db),
            2,
        );
        h += "</tr>\n";
    }
    h += "</tbody>\n</table>\n";
    let mut figures = vec![];
    if let Ok(png) = std::fs::read(out.join("study.png")) {
        figures.push(Figure {
            title: "Quality against cost".into(),
            png,
            caption: "Test PSNR (filled) and val PSNR (hollow) of each run against its MFLOP per \
                      64×64 frame."
                .into(),
        });
    }
    let json = serde_json::to_string_pretty(&serde_json::json!({ "plan": plan, "rows": rows }))?;
    finish(dir, h, &figures, &json)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(runtime: &str, int8: Option<f64>) -> Row {
        let score = |set: &str, psnr_db| Score {
            set: set.into(),
            views: 1,
            psnr_db,
            ssim: 0.5,
            flip: None,
        };
        Row {
            run: serde_json::from_value(serde_json::json!({"name": "r"})).unwrap(),
            scores: vec![score("val", 20.0), score("test", 21.0)],
            mflop_per_frame: 1.0,
            frames_per_s: 100.0,
            runtime: runtime.into(),
            train_seconds: 1.0,
            int8_test: int8.map(|p| score("test, int8 on openvino", p)),
        }
    }

    /// Labels of close points cover no other label and no point; a lone point's label stays
    /// beside it, on its line.
    #[test]
    fn labels_of_close_points_do_not_overlap() {
        let at = [(100, 100), (104, 102), (130, 96), (400, 100)];
        let d = label_offsets(&at, &[10; 4]);
        let rect = |i: usize| {
            let (x, y) = (at[i].0 + d[i].0, at[i].1 + d[i].1);
            [x, y, x + 70, y + 15]
        };
        let overlap =
            |r: [i32; 4], p: [i32; 4]| r[0] < p[2] && p[0] < r[2] && r[1] < p[3] && p[1] < r[3];
        for i in 0..at.len() {
            for (j, &(x, y)) in at.iter().enumerate() {
                assert!(
                    !overlap(rect(i), [x - 5, y - 5, x + 5, y + 5]),
                    "{i} covers point {j}: {d:?}"
                );
                assert!(i == j || !overlap(rect(i), rect(j)), "{i} and {j}: {d:?}");
            }
        }
        assert_eq!(d[3], (7, -7));
    }

    /// The front plots the quality of the file that was timed: the int8 export's where an
    /// int8 row was the fastest, else the trained model's (and that one where an old cached
    /// row has no int8 score).
    #[test]
    fn the_front_plots_the_timed_files_quality() {
        assert_eq!(
            row("openvino int8", Some(20.9)).timed_test_psnr(),
            Some(20.9)
        );
        assert_eq!(row("ort int8", Some(20.8)).timed_test_psnr(), Some(20.8));
        assert_eq!(
            row("openvino bf16", Some(20.9)).timed_test_psnr(),
            Some(21.0)
        );
        assert_eq!(row("tract", Some(20.9)).timed_test_psnr(), Some(21.0));
        assert_eq!(row("openvino int8", None).timed_test_psnr(), Some(21.0));
    }
}
