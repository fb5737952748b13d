//! `lightspeed eval`: quality of each runtime × precision on a dataset split — PSNR, SSIM and
//! ꟻLIP (clamped sRGB, peak 1), R of denoised against reference pixel values — with the noisy input
//! and, from python_check/oidn_baseline.py, OIDN as baseline rows.

use std::time::Duration;

use anyhow::Result;

use super::Frames;
use crate::metrics::{linear_to_srgb, pearson_r, score_views, view_psnr};
use crate::runtime::ComputePrecision;
use crate::runtime::{self, RuntimeKind};

/// One quality row (the schema python_check/oidn_baseline.py writes too).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct EvalRow {
    pub method: String,
    pub runtime: String,
    pub precision: String,
    /// Frames evaluated (fewer than the split when the time budget cut a slow path short).
    pub frames: usize,
    pub psnr_db: f64,
    pub ssim: f64,
    pub r: f64,
    /// Mean LDR ꟻLIP (lower is better; absent in JSON written before it was measured).
    #[serde(default)]
    pub flip: Option<f64>,
    pub ms_per_frame: f64,
    pub frames_per_s: f64,
    #[serde(default)]
    pub per_frame_psnr: Vec<f64>,
}

/// The best of lightspeed's rows evaluated on all `frames` (rows 0 and 1 are the noisy input
/// and its blur; pass only the rows that have outputs), by PSNR: the row the scatter plot and
/// the contact sheet show.
pub fn best_model_row(rows: &[EvalRow], frames: usize) -> usize {
    (2..rows.len())
        .filter(|&i| rows[i].frames == frames)
        .max_by(|&i, &j| rows[i].psnr_db.total_cmp(&rows[j].psnr_db))
        .unwrap_or(2)
}

/// Frame indices for a contact sheet, worst first: the `k` lowest of `per_frame` (PSNR) in
/// rising order, then up to `k` of the highest not already picked (fewer frames than 2k: k
/// shrinks to half of them, at least 1). Returns the indices and how many are "worst".
pub fn worst_and_best(per_frame: &[f64], k: usize) -> (Vec<usize>, usize) {
    let mut order: Vec<usize> = (0..per_frame.len()).collect();
    order.sort_by(|&i, &j| per_frame[i].total_cmp(&per_frame[j]));
    let k = k.min(order.len() / 2).max(1).min(order.len());
    let mut pick: Vec<usize> = order[..k].to_vec();
    for &i in &order[order.len().saturating_sub(k)..] {
        if !pick.contains(&i) {
            pick.push(i);
        }
    }
    (pick, k)
}

/// python_check/oidn_baseline.py's output.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct OidnDoc {
    #[serde(default)]
    pub schema: String,
    #[serde(default)]
    pub dataset: String,
    pub split: String,
    pub frames: usize,
    #[serde(default)]
    pub files: Vec<String>,
    #[serde(default)]
    pub threads: usize,
    pub rows: Vec<EvalRow>,
    /// Where `oidn_baseline.py --save-frames DIR` wrote the denoised frames (one folder per
    /// row, [`oidn_frames_folder`], holding an EXR per noisy file name), relative to the
    /// JSON file's folder; what the temporal metrics of a sequence need.
    #[serde(default)]
    pub frames_dir: Option<String>,
}

/// The folder of an OIDN row's saved frames inside `frames_dir`: the method with its spaces
/// as underscores (`oidn high` → `oidn_high`).
pub fn oidn_frames_folder(method: &str) -> String {
    method.replace(' ', "_")
}

/// One method's temporal metrics on the sequences of an eval.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct TemporalRow {
    pub method: String,
    #[serde(flatten)]
    pub score: crate::temporal::TemporalScore,
}

/// The temporal part of an eval on camera paths.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct TemporalReport {
    pub paths: usize,
    /// Consecutive frame pairs compared, and steps left out as cuts.
    pub pairs: usize,
    pub cuts: usize,
    /// Mean fraction of a frame's pixels that reproject validly into the previous frame.
    pub valid_fraction: f64,
    pub rows: Vec<TemporalRow>,
}

/// The temporal metrics of an eval whose frames lie on the camera paths `pairs`
/// ([`crate::temporal::load_pairs`]): one row per method with outputs (`rows[i]` made `outputs[i]`), one per OIDN row whose
/// frames `oidn_baseline.py --save-frames` kept (`oidn`: the doc and its JSON file's path),
/// and, appended to `rows` and `outputs` too, each lightspeed row's outputs after
/// [`crate::temporal::accumulate`] at each weight of `alphas` (the per-frame model plus the
/// non-learned temporal filter of real-time renderers; no time of its own is measured).
pub fn temporal(
    pairs: &crate::temporal::Pairs,
    frames: &Frames,
    rows: &mut Vec<EvalRow>,
    outputs: &mut Vec<Denoised>,
    oidn: Option<(&OidnDoc, &std::path::Path)>,
    alphas: &[f32],
) -> Result<Temporal> {
    let mut oidn_outputs = Vec::new();
    let models = rows.len().min(outputs.len());
    for i in 2..models {
        if !rows[i].method.starts_with("lightspeed") || outputs[i].len() < 2 {
            continue;
        }
        for &alpha in alphas {
            let acc = crate::temporal::accumulate(pairs, &outputs[i], alpha);
            let method = format!("{} + accumulation α={alpha}", rows[i].method);
            let (rt, p) = (rows[i].runtime.clone(), rows[i].precision.clone());
            rows.push(score(&method, &rt, &p, frames, &acc, 0.0));
            outputs.push(acc);
        }
    }
    let mut out = Vec::new();
    for (row, y) in rows.iter().zip(outputs.iter()) {
        out.push(TemporalRow {
            method: row.method.clone(),
            score: crate::temporal::score(pairs, y, &frames.refs),
        });
    }
    if let Some((doc, json)) = oidn {
        for (method, y) in oidn_frames(doc, json, frames)? {
            out.push(TemporalRow {
                method: method.clone(),
                score: crate::temporal::score(pairs, &y, &frames.refs),
            });
            oidn_outputs.push((method, y));
        }
    }
    Ok(Temporal {
        report: TemporalReport {
            paths: pairs.paths,
            pairs: pairs.pairs.len(),
            cuts: pairs.cuts,
            valid_fraction: pairs.valid_fraction(),
            rows: out,
        },
        paths: pairs.ordered.clone(),
        oidn: oidn_outputs,
    })
}

/// The frames `oidn_baseline.py --save-frames` kept for each of `doc`'s rows (`json`: the
/// doc's own path, which its `frames_dir` is relative to), in `frames`' order; none when it
/// kept none.
pub fn oidn_frames(
    doc: &OidnDoc,
    json: &std::path::Path,
    frames: &Frames,
) -> Result<Vec<(String, Denoised)>> {
    use crate::error::UsageError;
    let mut out = Vec::new();
    let Some(fd) = &doc.frames_dir else {
        return Ok(out);
    };
    let base = json.parent().unwrap_or(std::path::Path::new(".")).join(fd);
    for row in &doc.rows {
        let folder = base.join(oidn_frames_folder(&row.method));
        let mut y = Vec::with_capacity(frames.len());
        for name in &frames.names {
            let f = folder.join(name);
            let img = crate::data::exr::read_passes(&f)?;
            if (img.width, img.height) != (frames.w, frames.h) {
                return Err(UsageError(format!(
                    "{}: {}×{} pixels, the dataset's frames are {}×{}",
                    f.display(),
                    img.width,
                    img.height,
                    frames.w,
                    frames.h
                ))
                .into());
            }
            y.push(crate::data::features::reference_rgb(&img)?.0);
        }
        out.push((row.method.clone(), y));
    }
    Ok(out)
}

/// One scene of [`weakest_scenes`]: its views' mean PSNR for the model and the row it is
/// measured against, and the view where the model is furthest under that row.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct SceneGap {
    pub scene: u32,
    pub views: usize,
    pub model_psnr_db: f64,
    pub against_psnr_db: f64,
    /// model − against, dB (mean over the scene's views).
    pub gap_db: f64,
    /// The blur baseline's mean PSNR on the scene.
    pub blur_psnr_db: f64,
    /// Index (in the report's frame order) of the scene's view with the lowest model − against.
    pub worst_view: usize,
}

/// The per-scene comparison of a model row against another (OIDN high) over every frame.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct WeakestScenes {
    pub method: String,
    pub against: String,
    pub scenes: usize,
    /// Scenes where the model's mean PSNR is under `against`'s, more than 1 dB under it, and
    /// under the blur's.
    pub under: usize,
    pub under_by_more_than_1db: usize,
    pub under_blur: usize,
    /// The weakest scenes, the largest deficit first (at most the count asked for).
    pub weakest: Vec<SceneGap>,
}

/// Per scene (`scenes[i]`: frame i's scene id), the mean PSNR of `model`, `against` and
/// `blur` (per-frame PSNR, one per frame each), sorted by model − against, lowest first: every
/// scene, for the caller to count and cut.
pub fn scene_gaps(scenes: &[u32], model: &[f64], against: &[f64], blur: &[f64]) -> Vec<SceneGap> {
    assert!(
        model.len() == scenes.len() && against.len() == scenes.len() && blur.len() == scenes.len(),
        "scene_gaps: one PSNR per frame"
    );
    let mut ids: Vec<u32> = scenes.to_vec();
    ids.sort_unstable();
    ids.dedup();
    let mean = |v: &[f64], idx: &[usize]| idx.iter().map(|&i| v[i]).sum::<f64>() / idx.len() as f64;
    let mut out: Vec<SceneGap> = ids
        .into_iter()
        .map(|scene| {
            let idx: Vec<usize> = (0..scenes.len()).filter(|&i| scenes[i] == scene).collect();
            let worst_view = *idx
                .iter()
                .min_by(|&&i, &&j| (model[i] - against[i]).total_cmp(&(model[j] - against[j])))
                .expect("a scene has a view");
            let (m, a) = (mean(model, &idx), mean(against, &idx));
            SceneGap {
                scene,
                views: idx.len(),
                model_psnr_db: m,
                against_psnr_db: a,
                gap_db: m - a,
                blur_psnr_db: mean(blur, &idx),
                worst_view,
            }
        })
        .collect();
    out.sort_by(|a, b| a.gap_db.total_cmp(&b.gap_db).then(a.scene.cmp(&b.scene)));
    out
}

/// [`scene_gaps`] of the best lightspeed row against the row named `against` (OIDN high), the
/// counts over every scene and the `n` weakest; None when either row did not score every
/// frame or there is no blur row.
pub fn weakest_scenes(
    rows: &[EvalRow],
    models: usize,
    scenes: &[u32],
    against: &str,
    n: usize,
) -> Option<WeakestScenes> {
    let frames = scenes.len();
    let best = best_model_row(&rows[..models.min(rows.len())], frames);
    let m = rows.get(best)?;
    let a = rows.iter().find(|r| r.method == against)?;
    let b = rows.get(1)?;
    if !m.method.starts_with("lightspeed")
        || [m, a, b].iter().any(|r| r.per_frame_psnr.len() != frames)
        || frames == 0
    {
        return None;
    }
    let all = scene_gaps(
        scenes,
        &m.per_frame_psnr,
        &a.per_frame_psnr,
        &b.per_frame_psnr,
    );
    Some(WeakestScenes {
        method: m.method.clone(),
        against: against.into(),
        scenes: all.len(),
        under: all.iter().filter(|g| g.gap_db < 0.0).count(),
        under_by_more_than_1db: all.iter().filter(|g| g.gap_db < -1.0).count(),
        under_blur: all
            .iter()
            .filter(|g| g.model_psnr_db < g.blur_psnr_db)
            .count(),
        weakest: all.into_iter().take(n).collect(),
    })
}

/// The markdown table of [`WeakestScenes`].
pub fn weakest_table(w: &WeakestScenes) -> String {
    let mut s = format!(
        "The {} weakest of {} scenes for {} against {} (mean PSNR dB of each scene's views; \
         under it on {}, more than 1 dB under on {}, under the blur on {}):\n\n\
         | scene | views | {} | {} | difference | blur |\n|---:|---:|---:|---:|---:|---:|\n",
        w.weakest.len(),
        w.scenes,
        w.method,
        w.against,
        w.under,
        w.under_by_more_than_1db,
        w.under_blur,
        w.method,
        w.against
    );
    for g in &w.weakest {
        s += &format!(
            "| {} | {} | {:.2} | {:.2} | {:+.2} | {:.2} |\n",
            g.scene, g.views, g.model_psnr_db, g.against_psnr_db, g.gap_db, g.blur_psnr_db
        );
    }
    s
}

/// What [`temporal`] found: the report, each path's view indices in frame order, and the
/// OIDN rows' frames it read.
pub struct Temporal {
    pub report: TemporalReport,
    pub paths: Vec<Vec<usize>>,
    pub oidn: Vec<(String, Denoised)>,
}

/// The markdown table of temporal rows (errors ×10⁻³ on clamped sRGB).
pub fn temporal_table(t: &TemporalReport) -> String {
    let mut s = format!(
        "Temporal stability on {} camera paths ({} frame pairs, {} cuts left out; {:.1} % of pixels \
         reproject validly):\n\n| method | pairs | temporal error ×10⁻³ | flicker on static pixels ×10⁻³ |\n\
         |---|---:|---:|---:|\n",
        t.paths,
        t.pairs,
        t.cuts,
        100.0 * t.valid_fraction
    );
    for r in &t.rows {
        let flicker = r
            .score
            .flicker
            .map_or("-".to_string(), |f| format!("{:.2}", 1e3 * f));
        s += &format!(
            "| {} | {} | {:.2} | {flicker} |\n",
            r.method,
            r.score.pairs,
            1e3 * r.score.temporal_error
        );
    }
    s
}

/// The eval report (`--json`).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct EvalReport {
    pub schema: String,
    pub dataset: String,
    pub split: String,
    pub model: String,
    pub frames: usize,
    pub files: Vec<String>,
    /// σ of the blur baseline's row, px, and how many val views it was chosen on (0: none,
    /// the default σ).
    #[serde(default)]
    pub blur_sigma: f32,
    #[serde(default)]
    pub blur_val_frames: usize,
    pub rows: Vec<EvalRow>,
    /// On a folder of camera paths (`render_cycles.py --sequence`): the temporal metrics.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub temporal: Option<TemporalReport>,
    /// With OIDN's rows: the best lightspeed row per scene against OIDN high.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weakest_scenes: Option<WeakestScenes>,
}

/// Quality metrics of denoised frames `y` (N×3×H×W) against the references.
pub fn score(
    method: &str,
    rt: &str,
    precision: &str,
    frames: &Frames,
    y: &[Vec<f32>],
    secs: f64,
) -> EvalRow {
    let (w, h) = (frames.w, frames.h);
    let n = y.len();
    let q = score_views(y, &frames.refs[..n], h, w);
    let (xs, ys): (Vec<f64>, Vec<f64>) = (0..n)
        .flat_map(|i| {
            y[i].iter()
                .zip(&frames.refs[i])
                .map(|(&a, &b)| (f64::from(linear_to_srgb(a)), f64::from(linear_to_srgb(b))))
        })
        .unzip();
    let ms = secs * 1000.0 / n as f64;
    EvalRow {
        method: method.into(),
        runtime: rt.into(),
        precision: precision.into(),
        frames: n,
        psnr_db: q.psnr_db,
        ssim: q.ssim,
        r: pearson_r(&xs, &ys),
        flip: Some(q.flip),
        ms_per_frame: ms,
        frames_per_s: if ms > 0.0 { 1000.0 / ms } else { 0.0 },
        per_frame_psnr: q.per_view_psnr,
    }
}

/// Denoised frames of one runtime × precision (the first `limit` frames), and the seconds the
/// runtime took (after a one-frame warm-up).
pub fn denoise_frames(
    model: &crate::onnx::OnnxModel,
    rt: RuntimeKind,
    threads: usize,
    compute: Option<ComputePrecision>,
    frames: &Frames,
    budget: Duration,
    paths: Option<&crate::temporal::Pairs>,
) -> Result<(Vec<Vec<f32>>, f64)> {
    let (w, h) = (frames.w, frames.h);
    let cfg = &model.meta.config;
    let c = cfg.in_channels();
    let per = c * w * h;
    let den = runtime::open_as(model, rt, threads, compute)?;
    if cfg.recurrent {
        return denoise_recurrent(cfg, den.as_ref(), frames, paths);
    }
    // the probe that sizes the budget is timed after a warm-up call: the first one's plan
    // compilation (seconds on a loaded machine) had cut a 564-view split to 501 frames under a
    // 1,000 s budget
    let probe = super::timing::probe(|| den.run(&frames.inputs[..per], 1, h, w).map(drop))?;
    let n = frames
        .len()
        .min(((budget.as_secs_f64() / probe.max(1e-6)).floor() as usize).max(1));
    let batch = 64;
    super::timing::timed(|| {
        let mut out = Vec::with_capacity(n);
        for s in (0..n).step_by(batch) {
            let b = batch.min(n - s);
            let y = den.run(&frames.inputs[s * per..(s + b) * per], b, h, w)?;
            out.extend(y.chunks(3 * w * h).map(|v| v.to_vec()));
        }
        Ok(out)
    })
}

/// [`denoise_frames`] for a recurrent model: along `paths` (each frame given the previous
/// output warped into it, one frame a call), or every frame as a still when the frames are
/// on no path; every frame, whatever the budget (a path needs all its frames).
fn denoise_recurrent(
    cfg: &crate::model::ModelConfig,
    den: &dyn runtime::Denoiser,
    frames: &Frames,
    paths: Option<&crate::temporal::Pairs>,
) -> Result<(Vec<Vec<f32>>, f64)> {
    let (w, h) = (frames.w, frames.h);
    let per = cfg.features.channels() * w * h;
    let mut xs: Vec<Vec<f32>> = frames
        .inputs
        .chunks(per)
        .map(|f| crate::model::recurrent::widen(cfg, f.to_vec(), w * h))
        .collect();
    let none = crate::temporal::Pairs::default();
    let pairs = paths.unwrap_or(&none);
    den.run(&xs[0], 1, h, w)?; // warm-up
    super::timing::timed(|| {
        crate::temporal::run_recurrent(cfg, pairs, &mut xs, |_, x| den.run(x, 1, h, w))
    })
}

/// The frames one row produced, 3×H×W each.
pub type Denoised = Vec<Vec<f32>>;

/// σ of the blur baseline, in pixels, where the dataset has no validation views to choose it
/// on: the blur the generalisation issue measured on four scenes outside the plaza (17.8 /
/// 24.9 / 19.4 / 17.4 dB there).
pub const BLUR_SIGMA: f32 = 3.0;

/// The σ grid the blur baseline's σ is chosen from on the validation split (px).
pub const BLUR_SIGMAS: [f32; 9] = [1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 5.0, 6.0];

/// Which σ the blur baseline uses and where it came from.
#[derive(Debug, Clone, PartialEq)]
pub struct BlurChoice {
    pub sigma: f32,
    /// Mean PSNR of each σ of [`BLUR_SIGMAS`] on the validation frames it was chosen on;
    /// empty when there were none ([`BLUR_SIGMA`] is used).
    pub val_psnr: Vec<(f32, f64)>,
    /// How many validation frames it was chosen on.
    pub val_frames: usize,
}

impl BlurChoice {
    /// The row's name: the σ and how it was chosen.
    pub fn label(&self) -> String {
        if self.val_frames > 0 {
            format!("Gaussian blur σ={} px (chosen on val)", self.sigma)
        } else {
            format!("Gaussian blur σ={} px (no val views)", self.sigma)
        }
    }
}

/// Choose the blur baseline's σ on validation frames: the σ of [`BLUR_SIGMAS`] with the best
/// mean PSNR (the eval's metric), ties to the smaller σ; [`BLUR_SIGMA`] when `val` is empty.
pub fn choose_blur_sigma(val: &Frames) -> BlurChoice {
    use rayon::prelude::*;
    if val.is_empty() {
        return BlurChoice {
            sigma: BLUR_SIGMA,
            val_psnr: vec![],
            val_frames: 0,
        };
    }
    let val_psnr: Vec<(f32, f64)> = BLUR_SIGMAS
        .iter()
        .map(|&s| {
            let sum: f64 = (0..val.len())
                .into_par_iter()
                .map(|i| {
                    let b = gaussian_blur(&val.noisy[i], val.h, val.w, s);
                    view_psnr(&b, &val.refs[i])
                })
                .sum();
            (s, sum / val.len() as f64)
        })
        .collect();
    let best = val_psnr
        .iter()
        .copied()
        .fold((BLUR_SIGMA, f64::NEG_INFINITY), |a, b| {
            if b.1 > a.1 {
                b
            } else {
                a
            }
        });
    BlurChoice {
        sigma: best.0,
        val_psnr,
        val_frames: val.len(),
    }
}

/// A Gaussian blur of one 3×H×W frame (separable, kernel radius ⌈3σ⌉, borders mirrored):
/// the feature-free baseline that a learned denoiser must beat on scenes it never saw.
pub fn gaussian_blur(frame: &[f32], h: usize, w: usize, sigma: f32) -> Vec<f32> {
    let r = (3.0 * sigma).ceil() as isize;
    let k: Vec<f32> = (-r..=r)
        .map(|i| (-(i * i) as f32 / (2.0 * sigma * sigma)).exp())
        .collect();
    let sum: f32 = k.iter().sum();
    let k: Vec<f32> = k.iter().map(|v| v / sum).collect();
    // mirror without repeating the edge (…, 2, 1, | 0, 1, 2, …), folded until inside
    let mirror = |mut i: isize, n: usize| -> usize {
        let n = n as isize;
        if n == 1 {
            return 0;
        }
        loop {
            if i < 0 {
                i = -i;
            } else if i >= n {
                i = 2 * (n - 1) - i;
            } else {
                return i as usize;
            }
        }
    };
    let mut tmp = vec![0f32; frame.len()];
    let mut out = vec![0f32; frame.len()];
    for c in 0..frame.len() / (h * w) {
        let (src, t) = (
            &frame[c * h * w..(c + 1) * h * w],
            &mut tmp[c * h * w..(c + 1) * h * w],
        );
        for y in 0..h {
            for x in 0..w {
                t[y * w + x] = (-r..=r)
                    .map(|d| k[(d + r) as usize] * src[y * w + mirror(x as isize + d, w)])
                    .sum();
            }
        }
        let o = &mut out[c * h * w..(c + 1) * h * w];
        for y in 0..h {
            for x in 0..w {
                o[y * w + x] = (-r..=r)
                    .map(|d| k[(d + r) as usize] * t[mirror(y as isize + d, h) * w + x])
                    .sum();
            }
        }
    }
    out
}

/// Evaluate every runtime × precision, plus the noisy input and its Gaussian blur; a
/// recurrent model runs along `paths` (the frames' camera paths) when given.
#[allow(clippy::too_many_arguments)]
pub fn eval(
    model_path: &std::path::Path,
    runtimes: &[RuntimeKind],
    precisions: &[ComputePrecision],
    threads: usize,
    frames: &Frames,
    blur: &BlurChoice,
    budget: Duration,
    paths: Option<&crate::temporal::Pairs>,
) -> Result<(Vec<EvalRow>, Vec<Denoised>)> {
    let mut rows = vec![score("noisy (1 spp)", "-", "-", frames, &frames.noisy, 0.0)];
    let mut outputs = vec![frames.noisy.clone()];
    let blurred: Vec<Vec<f32>> = frames
        .noisy
        .iter()
        .map(|f| gaussian_blur(f, frames.h, frames.w, blur.sigma))
        .collect();
    rows.push(score(&blur.label(), "-", "-", frames, &blurred, 0.0));
    outputs.push(blurred);
    let threads = runtime::thread_count(threads);
    for &p in precisions {
        let model = runtime::load_model(model_path, Some(p.file_precision()))?;
        for &rt in runtimes {
            if let Some(why) = runtime::unsupported(rt, p)? {
                eprintln!("eval: {} {}: skipped ({why})", rt.name(), p.name());
                continue;
            }
            eprintln!("eval: {} {} ...", rt.name(), p.name());
            let (y, secs) = denoise_frames(&model, rt, threads, Some(p), frames, budget, paths)?;
            rows.push(score(
                &format!("lightspeed {} {}", rt.name(), p.name()),
                rt.name(),
                p.name(),
                frames,
                &y,
                secs,
            ));
            outputs.push(y);
        }
    }
    Ok((rows, outputs))
}

/// The markdown table of quality rows.
pub fn eval_table(rows: &[EvalRow]) -> String {
    let mut s = String::from(
        "| method | frames | PSNR dB | SSIM | ꟻLIP | R | ms/frame | frames/s |\n|---|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for r in rows {
        let speed = if r.ms_per_frame > 0.0 {
            format!("{:.3} | {}", r.ms_per_frame, super::fmt_fps(r.frames_per_s))
        } else {
            "- | -".into()
        };
        let flip = r.flip.map_or("-".into(), |f| format!("{f:.4}"));
        s += &format!(
            "| {} | {} | {:.3} | {:.4} | {} | {:.4} | {} |\n",
            r.method, r.frames, r.psnr_db, r.ssim, flip, r.r, speed
        );
    }
    s
}

#[cfg(test)]
mod picks {
    use super::*;

    /// Frames whose references are their noisy frames blurred by σ = 2: the choice on them
    /// is 2 of the grid, and no val frames fall back to the default σ.
    #[test]
    fn blur_sigma_is_the_one_that_fits_the_val_frames_best() {
        let (h, w) = (16, 16);
        let mut f = Frames {
            w,
            h,
            ..Frames::default()
        };
        for i in 0..3u32 {
            // a deterministic rough pattern, different per frame
            let noisy: Vec<f32> = (0..(3 * h * w) as u32)
                .map(|k| ((k.wrapping_mul(2654435761).wrapping_add(i * 97)) >> 24) as f32 / 255.0)
                .collect();
            f.refs.push(gaussian_blur(&noisy, h, w, 2.0));
            f.noisy.push(noisy);
            f.names.push(format!("v{i}"));
        }
        let c = choose_blur_sigma(&f);
        assert_eq!(c.sigma, 2.0, "{c:?}");
        assert_eq!(c.val_frames, 3);
        assert_eq!(c.val_psnr.len(), BLUR_SIGMAS.len());
        assert!(
            c.label().contains("σ=2 px (chosen on val)"),
            "{}",
            c.label()
        );
        let none = choose_blur_sigma(&Frames::default());
        assert_eq!((none.sigma, none.val_frames), (BLUR_SIGMA, 0));
        assert!(none.label().contains("no val views"));
    }

    #[test]
    fn contact_sheet_picks_the_worst_first_then_the_best() {
        let psnr = [20.0, 10.0, 30.0, 25.0, 15.0];
        let (pick, k) = worst_and_best(&psnr, 4);
        assert_eq!(k, 2);
        assert_eq!(pick, vec![1, 4, 3, 2]);
        assert_eq!(worst_and_best(&[7.0], 4), (vec![0], 1));
    }
}
