//! `lightspeed train` and `lightspeed study`.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::Result;
use clap::Args;

use lightspeed::data::FeatureList;
use lightspeed::error::UsageError;
use lightspeed::model::ModelConfig;
use lightspeed::train::{Recipe, Schedule};

#[derive(Args, Debug)]
pub struct TrainArgs {
    /// Dataset folder with manifest.csv (train and val splits are required).
    #[arg(long)]
    pub data: PathBuf,
    /// Output folder for the checkpoint, config, logs and plots.
    #[arg(long)]
    pub out: PathBuf,
    /// Encoder levels of the UNet: 1 to 4 (height and width must be multiples of 2^depth).
    #[arg(long, default_value_t = ModelConfig::default().depth, value_parser = parse_depth)]
    pub depth: usize,
    /// Base width (channels of the first level; each level doubles it, the bottleneck has
    /// twice the deepest level's).
    #[arg(long, default_value_t = ModelConfig::default().width)]
    pub width: usize,
    /// Per-level widths instead of the doubling, comma-separated, levels 0..=depth (the last
    /// is the bottleneck's): e.g. `--depth 3 --widths 8,16,32,64` is thin at full resolution
    /// and wide where pixels are few.
    #[arg(long, value_name = "W0,W1,..", conflicts_with = "width", value_parser = parse_widths)]
    pub widths: Option<Widths>,
    /// Input features, comma-separated, in channel order (rgb, albedo, roughness,
    /// roughness_aov, normal, relnormal, depth; docs/dataset.md defines each).
    #[arg(long, default_value_t = ModelConfig::default().features.to_string())]
    pub features: String,
    /// Aux passes to train on: `noisy` (the 1-spp render's own) or `clean` (each file's
    /// `CleanAux` view layer, `render_cycles.py --clean-aux N`: anti-aliased and noise-free, as
    /// an engine's G-buffer). Recorded in the model (its features gain `aux=clean`).
    #[arg(long, value_enum, default_value_t = lightspeed::data::AuxSource::Noisy)]
    pub aux: lightspeed::data::AuxSource,
    /// HDR transform of radiance in and out of the network.
    #[arg(long, value_enum, default_value_t = ModelConfig::default().transform)]
    pub transform: lightspeed::model::Transform,
    /// Output head: `direct` paints the 3 output channels; `kernel` predicts a k×k filter
    /// per pixel that averages the frame's own noisy radiance (see --kernel-size).
    #[arg(long, value_enum, default_value_t = ModelConfig::default().head)]
    pub head: lightspeed::model::Head,
    /// Kernel head: taps per side, odd, 3 to 15 (the head emits its square per pixel).
    #[arg(long, default_value_t = ModelConfig::default().kernel_size, value_name = "K")]
    pub kernel_size: usize,
    /// Kernel head: pixels between taps, 1 to 4 (a 5-tap kernel at dilation 2 spans 9 px).
    #[arg(long, default_value_t = ModelConfig::default().kernel_dilation, value_name = "D")]
    pub kernel_dilation: usize,
    /// Kernel head: scales 1 to 4. Scale s adds a set of K×K taps 2^s·D px apart on level s of
    /// an à-trous pyramid of the frame (1-2-1 tents, taps 2^(s−1) px apart); one softmax
    /// weighs every set (S·K² logits). A 5×5 kernel at 4 scales reaches 33×33 px.
    #[arg(long, default_value_t = ModelConfig::default().kernel_scales, value_name = "S")]
    pub kernel_scales: usize,
    /// Kernel head with 2+ scales: `atrous` filters every scale at full resolution (above);
    /// `pooled` filters scale s at 1/2^s resolution (the frame and its logits average-pooled,
    /// K×K taps D px apart there, a softmax per scale), doubles it back bilinearly and blends
    /// the scales by a per-pixel softmax (S more logits): the coarse scales cost 1/4, 1/16, …
    /// of the first. Needs S ≤ depth + 1.
    #[arg(long, value_enum, default_value_t = ModelConfig::default().kernel_pyramid, value_name = "P")]
    pub kernel_pyramid: lightspeed::model::Pyramid,
    /// A recurrent model for camera paths: four more inputs (the previous frame's output
    /// warped into this one from depth and the two cameras, and the warp's validity mask)
    /// and one more head logit, the per-pixel weight of that history in the output. Trains on
    /// sequence folders (render_cycles.py --sequence F), each epoch's history made by the
    /// model itself; needs --head kernel. With --init, a per-frame model of the same
    /// architecture is widened (the new weights start at 0). `denoise --sequence` runs it.
    #[arg(long)]
    pub recurrent: bool,
    /// Put the albedo's detail back after the kernel head: its kernels also filter the
    /// albedo, and one more logit per pixel weighs the ratio of the albedo to its filtered
    /// self into the output (`o = s·(1 + σ(l)·((a+ε)/(t+ε) − 1))`), so texture the albedo
    /// shows (tiles, brick, grain) is not averaged away. Needs --head kernel --kernel-pyramid
    /// pooled and the albedo feature; per-frame models only.
    #[arg(long)]
    pub albedo_detail: bool,
    /// No convolutions at full resolution: a 2×2 stride-2 stem takes the features to 1/2
    /// resolution (width the first of --widths) and the head is a 2×2 stride-2 transposed
    /// convolution back, so only the kernel head's filter runs on full-resolution pixels
    /// (encoder and decoder level 0 are dropped). With --init, a model without the stem gives
    /// every layer but the stem and the head.
    #[arg(long)]
    pub stem: bool,
    /// With --recurrent: weight of the temporal term, W times the L1 distance (where the warp
    /// is valid) to the output whose change from the warped previous output equals the
    /// reference's change (the temporal error of Bálint et al. 2023); 0 = off.
    #[arg(long, default_value_t = Recipe::default().temporal_weight, value_name = "W")]
    pub temporal_weight: f64,
    /// Augment: one of the 8 rotations / mirror images of each training frame per step (the
    /// camera-space `relnormal` turned to match).
    #[arg(long)]
    pub aug_flips: bool,
    /// Augment: a random order of the colour channels of rgb, albedo, roughness and the target.
    #[arg(long)]
    pub aug_permute: bool,
    /// Augment: scale radiance (rgb and the target) by 2^U(-A, A); 0 = off.
    #[arg(long, default_value_t = Recipe::default().aug_exposure, value_name = "A")]
    pub aug_exposure: f64,
    /// Phase 1 loss weight: alpha·L1 + (1−alpha)·HFEN.
    #[arg(long, default_value_t = Recipe::default().alpha)]
    pub alpha: f64,
    /// Phase 1: add W·(1 − SSIM) to the loss (SSIM of the transformed output and target,
    /// the eval's 11×11 Gaussian window); 0 = off.
    #[arg(long, default_value_t = Recipe::default().ssim_weight, value_name = "W")]
    pub ssim_weight: f64,
    /// Epochs of phase 1 (L1/HFEN).
    #[arg(long, default_value_t = Schedule::default().epochs1)]
    pub epochs1: usize,
    /// Epochs of phase 2 (L2).
    #[arg(long, default_value_t = Schedule::default().epochs2)]
    pub epochs2: usize,
    /// Adam learning rate (betas 0.9, 0.999; no weight decay).
    #[arg(long, default_value_t = Schedule::default().lr)]
    pub lr: f64,
    /// Learning-rate schedule: `constant` (the published one) or `cosine` (a half cosine
    /// over phase 2 down to 1 % of --lr; over phase 1 when --epochs2 is 0).
    #[arg(long, value_enum, default_value_t = Schedule::default().lr_decay)]
    pub lr_decay: lightspeed::train::LrDecay,
    /// Images per batch.
    #[arg(long, default_value_t = Schedule::default().batch)]
    pub batch: usize,
    /// Seed of the initialisation and of the batch order.
    #[arg(long, default_value_t = Schedule::default().seed)]
    pub seed: u64,
    /// Use at most this many training views, spread evenly over the split (0 = all).
    #[arg(long, default_value_t = Schedule::default().max_train_views)]
    pub max_train_views: usize,
    /// Continue the checkpoint in --out (the flags must match it).
    #[arg(long)]
    pub resume: bool,
    /// Start from a trained model instead of the seeded initialisation: a training folder
    /// (e.g. models/rs-d3w16-k3s4-pooled-detail, to fine-tune the default model on renders of
    /// your own scene) or a .safetensors file in one. Its architecture must match the flags
    /// (the error names the flags to pass), but for a smaller --kernel-size of a pooled kernel
    /// head, which starts from the centre taps of the model's kernels, and for --stem from a
    /// model without one (the stem and head start afresh; the stem's width, the first of
    /// --widths, may be larger than the model's level 0); the optimizer and the schedule start
    /// afresh.
    #[arg(long, value_name = "DIR|FILE")]
    pub init: Option<PathBuf>,
}

pub fn train(a: &TrainArgs) -> Result<()> {
    let features: FeatureList = a.features.parse()?;
    let features = if a.aux == lightspeed::data::AuxSource::Clean {
        features.with_aux(a.aux)
    } else {
        features
    };
    let max = lightspeed::model::MAX_WIDTH;
    if a.width == 0 || a.width > max {
        return Err(UsageError(format!("--width must be 1..={max}, got {}", a.width)).into());
    }
    let recipe = Recipe {
        alpha: a.alpha,
        ssim_weight: a.ssim_weight,
        aug_flips: a.aug_flips,
        aug_permute: a.aug_permute,
        aug_exposure: a.aug_exposure,
        temporal_weight: a.temporal_weight,
    };
    if a.temporal_weight > 0.0 && !a.recurrent {
        return Err(UsageError(
            "--temporal-weight: the temporal term trains a recurrent model: add --recurrent".into(),
        )
        .into());
    }
    let schedule = Schedule {
        epochs1: a.epochs1,
        epochs2: a.epochs2,
        batch: a.batch,
        lr: a.lr,
        seed: a.seed,
        max_train_views: a.max_train_views,
        lr_decay: a.lr_decay,
    };
    recipe.validate().map_err(|e| UsageError(e.flag()))?;
    schedule.validate().map_err(|e| UsageError(e.flag()))?;
    let widths = a.widths.clone().map(|w| w.0).unwrap_or_default();
    let model = ModelConfig {
        depth: a.depth,
        width: widths.first().copied().unwrap_or(a.width),
        widths,
        features,
        transform: a.transform,
        head: a.head,
        kernel_size: a.kernel_size,
        kernel_dilation: a.kernel_dilation,
        kernel_scales: a.kernel_scales,
        kernel_pyramid: a.kernel_pyramid,
        recurrent: a.recurrent,
        albedo_detail: a.albedo_detail,
        stem: a.stem,
    };
    let cfg = lightspeed::train::TrainConfig::new(
        a.data.clone(),
        model,
        &recipe,
        &schedule,
        a.init.clone(),
    );
    cfg.model
        .check_widths()
        .map_err(|e| UsageError(format!("--widths: {e}")))?;
    cfg.model.check_transform().map_err(UsageError)?;
    cfg.model.check_head().map_err(|e| {
        UsageError(format!(
            "--head/--kernel-size/--kernel-dilation/--kernel-scales/--kernel-pyramid/--albedo-detail: {e}"
        ))
    })?;
    let stop = stop_on_ctrl_c("train: stopping after this batch (Ctrl-C again to quit now)");
    let r = lightspeed::train::train(&cfg, &a.out, a.resume, stop)?;
    let fmt = |v: Option<f64>| {
        v.map(|x| format!("{x:.2} dB"))
            .unwrap_or_else(|| "n/a".into())
    };
    println!(
        "trained {} epochs in {:.0} s ({:.1} img/s); best val PSNR {:.2} dB; test PSNR noisy {} -> model {} (clamped sRGB, peak 1); wrote {}",
        r.epochs_run,
        r.wall_seconds,
        r.train_images_per_s,
        r.best_val_psnr,
        fmt(r.test_psnr_noisy),
        fmt(r.test_psnr_model),
        a.out.display()
    );
    Ok(())
}

/// `--widths`: one value holding the whole table (a bare `Vec` would make clap expect a list
/// of values).
#[derive(Debug, Clone)]
pub struct Widths(pub Vec<usize>);

fn parse_widths(s: &str) -> std::result::Result<Widths, String> {
    s.split(',')
        .map(|w| {
            w.trim()
                .parse::<usize>()
                .map_err(|_| format!("widths are comma-separated counts, e.g. 8,16,32; got '{s}'"))
        })
        .collect::<Result<Vec<_>, _>>()
        .map(Widths)
}

fn parse_depth(s: &str) -> std::result::Result<usize, String> {
    let max = lightspeed::model::MAX_DEPTH;
    match s.parse::<usize>() {
        Ok(d) if (1..=max).contains(&d) => Ok(d),
        _ => Err(format!("depth must be 1..={max}, got {s}")),
    }
}

#[derive(Args, Debug)]
pub struct StudyArgs {
    /// The plan: {"data": DIR, "held_out": [DIR...], "schedule": {"epochs1", "epochs2",
    /// "batch", "lr", "seed", "max_train_views", "lr_decay"}, "runs": [{"name", "depth",
    /// "width", "widths" (a list, levels 0..=depth), "features", "transform", "alpha", "ssim_weight", "aug_flips", "aug_permute",
    /// "aug_exposure", "head", "kernel_size", "kernel_dilation", "kernel_scales", "kernel_pyramid", "albedo_detail", "stem", "phase2"}...]};
    /// omitted run fields take train's defaults (see src/study.rs); "phase2": false spends
    /// the phase-2 epochs in phase 1. An optional "oidn": FILE (python_check/oidn_baseline.py's
    /// JSON for the data's test split) adds OIDN fast and high, timed in the same run, and
    /// OUT/pareto.png (test PSNR against frames/s).
    #[arg(long)]
    pub plan: PathBuf,
    /// Study folder: runs/NAME (one training folder per run), study.md, study.json, study.png.
    /// Each row's frames/s is the fastest of tract, ONNX Runtime and OpenVINO in fp32,
    /// OpenVINO in bf16 where the CPU has bf16 units, and ONNX Runtime and OpenVINO in int8
    /// (the run exported as `export-onnx --precision int8 --calibrate DATA` would, on 64
    /// training frames of the plan's data; its test PSNR is a column of its own, and the one
    /// pareto.png plots where int8 is the fastest), batch 32, 64×64, timed again once all
    /// runs are trained, in three rounds with the runs taking turns; a rerun of a finished
    /// study keeps its rows (remove OUT/runs/*/study_row.json to re-time them).
    #[arg(long)]
    pub out: PathBuf,
    /// Also write a self-contained report.html (the table and the quality-against-cost plot,
    /// inline; no network) and report.json into this folder: a new or empty folder, or one
    /// holding only an earlier report.
    #[arg(long, value_name = "DIR")]
    pub report: Option<PathBuf>,
}

/// A flag that the first Ctrl-C sets (the long job stops after its batch, its checkpoint
/// intact, saying `msg`); a second Ctrl-C while it stops exits at once with code 130.
fn stop_on_ctrl_c(msg: &'static str) -> Arc<AtomicBool> {
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    let _ = ctrlc::set_handler(move || {
        if flag.swap(true, Ordering::SeqCst) {
            std::process::exit(130);
        }
        eprintln!("\n{msg}");
    });
    stop
}

pub fn study(a: &StudyArgs) -> Result<()> {
    let plan = lightspeed::study::Plan::read(&a.plan)?;
    super::check_out_folder(&a.out)?;
    if let Some(r) = &a.report {
        lightspeed::bench::report::check_dir(r)?;
    }
    let stop = stop_on_ctrl_c(
        "study: stopping after this batch (Ctrl-C again to quit now); rerun to resume",
    );
    let rows = lightspeed::study::study(&plan, &a.out, stop)?;
    print!("{}", lightspeed::study::table(&plan, &rows));
    eprintln!(
        "study: {} runs; wrote {}/study.md, study.json, study.png",
        rows.len(),
        a.out.display()
    );
    if let Some(dir) = &a.report {
        lightspeed::study::write_report(&plan, &rows, &a.out, dir)?;
        eprintln!("study: wrote {}/report.html and report.json", dir.display());
    }
    Ok(())
}
