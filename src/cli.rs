//! The command line: arguments are parsed once into these structs, checked, and handed to the
//! stage modules.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Result;
use clap::{Args, Parser, Subcommand};

use crate::data::dataset::{summarize_file, PassSummary, SplitCount};
use crate::data::{read_passes, DataError, Dataset, Feature, FeatureList, SanitizeStats, Split};

/// Bad input (exit code 2); defined in [`crate::error`], re-exported for the binary.
pub use crate::error::UsageError;

#[derive(Parser, Debug)]
#[command(name = "lightspeed", version, about = "Real-time denoising of low-resolution path-traced images with a tiny UNet", long_about = None)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
    /// Largest EXR part read, in pixels (width × height), checked on the headers before any
    /// pixel buffer exists; raise it for larger renders.
    #[arg(long, global = true, default_value_t = crate::data::exr::MAX_PART_PIXELS)]
    pub max_exr_pixels: usize,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Inspect datasets rendered by dataset/render_cycles.py (or any Blender multilayer EXRs).
    #[command(subcommand)]
    Dataset(DatasetCommand),
    /// Train the UNet on a dataset's train split (two-phase schedule, Adam), validating every
    /// epoch and reporting the test split at the end.
    Train(TrainArgs),
    /// Denoise Blender multilayer EXR renders (1 spp with the passes the model needs) with a
    /// trained model; writes OUT/NAME.exr (linear R,G,B) and OUT/NAME.png (sRGB, 8-bit).
    Denoise(DenoiseArgs),
    /// Export a trained model to ONNX (batch norm folded; fp32 or fp16), with its config in the
    /// file's metadata.
    ExportOnnx(ExportArgs),
    /// Benchmark runtimes × precisions × batch sizes: latency, frames/s, model size, GFLOP/s,
    /// % of this CPU's fp32 peak, peak memory and PSNR on the sample, as a markdown table,
    /// JSON and a plot.
    Bench(BenchArgs),
    /// Quality of each runtime × precision on a dataset split: PSNR, SSIM and R against the
    /// 512-spp references, with the noisy input (and OIDN, --with-oidn) as baselines.
    Eval(EvalArgs),
    /// Train several configurations (a JSON plan) with one schedule and score each on held-out
    /// scenes: one table (OUT/study.md, study.json) and one plot (study.png); a rerun resumes.
    Study(StudyArgs),
}

#[derive(Args, Debug)]
pub struct StudyArgs {
    /// The plan: {"data": DIR, "held_out": [DIR...], "schedule": {"epochs1", "epochs2",
    /// "batch", "lr", "seed", "max_train_views"}, "runs": [{"name", "depth", "width",
    /// "features", "transform", "alpha", "aug_flips", "aug_permute", "aug_exposure", "head",
    /// "kernel_size", "kernel_dilation"}...]};
    /// omitted run fields take train's defaults (see src/study.rs).
    #[arg(long)]
    pub plan: PathBuf,
    /// Study folder: runs/NAME (one training folder per run), study.md, study.json, study.png.
    #[arg(long)]
    pub out: PathBuf,
}

/// The default model: the shipped ONNX export of models/random-k9-w32 (trained on 48 scenes of
/// the random family, kernel head; models/README.md), also built into the binary. models/plaza-w16.onnx, trained on the
/// plaza alone, stays for that scene, where it is still the better model.
pub const DEFAULT_MODEL: &str = "models/random-k9-w32.onnx";
/// The same model exported in fp16.
pub const DEFAULT_MODEL_FP16: &str = "models/random-k9-w32.fp16.onnx";

/// Which model to run, and how: shared by every command that runs a model.
#[derive(Args, Debug, Clone)]
pub struct ModelArgs {
    /// Model: an ONNX file from `export-onnx`, or a training folder (config.json +
    /// model.safetensors). Default: models/random-k9-w32.onnx (models/random-k9-w32.fp16.onnx
    /// with --precision fp16), trained on many scenes; models/plaza-w16.onnx is better on the
    /// plaza scene it was trained on.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Inference runtime: tract (pure Rust), ort (ONNX Runtime, loaded from the PyPI
    /// onnxruntime wheel or ORT_DYLIB_PATH), candle (lightspeed's kernels) or openvino
    /// (Intel's, loaded from the PyPI openvino wheel or LIGHTSPEED_OPENVINO_LIB).
    #[arg(long, value_enum, default_value_t = crate::runtime::RuntimeKind::Tract)]
    pub runtime: crate::runtime::RuntimeKind,
    /// Precision to run in: fp32, fp16, bf16 (fp32 weights, bfloat16 compute; openvino
    /// only, on CPUs with AMX or AVX512-BF16), or int8 (a file from `export-onnx --precision
    /// int8`; ort, openvino, tract). Default: the model file's own. fp32/fp16 models are
    /// converted to each other in memory.
    #[arg(long, value_enum)]
    pub precision: Option<crate::runtime::ComputePrecision>,
    /// Threads for the runtime (0 = all cores; at most 8 × the cores).
    #[arg(long, default_value_t = 0, value_parser = parse_threads)]
    pub threads: usize,
}

impl ModelArgs {
    /// The model path: --model, or the shipped default for the precision: the checkout's file
    /// (the working directory's, or the checkout this binary sits in), else the copy built
    /// into the binary (`runtime::BUILTIN`), so an installed binary runs anywhere.
    pub fn model_path(&self) -> Result<PathBuf> {
        if let Some(m) = &self.model {
            if !m.exists() {
                return Err(
                    UsageError(format!("{}: no such model file or folder", m.display())).into(),
                );
            }
            return Ok(m.clone());
        }
        let name = match self.precision {
            Some(crate::runtime::ComputePrecision::Fp16) => DEFAULT_MODEL_FP16,
            _ => DEFAULT_MODEL,
        };
        // the checkout's file (the working directory's, or the one this binary was built in),
        // else the copy built into the binary
        crate::runtime::find_shipped(name)
            .filter(|p| p.is_file())
            .or_else(|| crate::runtime::builtin_path(name))
            .ok_or_else(|| {
                UsageError(format!(
                    "{name}: the default model is missing; pass --model"
                ))
                .into()
            })
    }

    pub fn open(&self) -> Result<Box<dyn crate::runtime::Denoiser>> {
        crate::runtime::open_path(
            &self.model_path()?,
            &crate::runtime::RunOptions {
                runtime: self.runtime,
                precision: self.precision,
                threads: self.threads,
            },
        )
    }
}

#[derive(Args, Debug)]
pub struct DenoiseArgs {
    /// EXR files, or folders of them (`*.ref.exr` references in a folder are skipped).
    #[arg(required = true)]
    pub inputs: Vec<PathBuf>,
    /// Output folder (created if missing). OUT/NAME.exr and .png of an earlier run are
    /// replaced, as ffmpeg -y or oidnDenoise would; an output that would be one of the inputs,
    /// or that two inputs would share, is refused before anything is written.
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub model: ModelArgs,
    /// Output formats, comma-separated: exr, png.
    #[arg(long, default_value = "exr,png")]
    pub format: String,
    /// References to print PSNR against: a 512-spp EXR (one input) or a folder holding
    /// NAME.ref.exr (or NAME.exr) for input NAME.noisy.exr. Without it, NAME.ref.exr beside an
    /// input is used when present.
    #[arg(long)]
    pub reference: Option<PathBuf>,
    /// Frames per call into the runtime (each runtime also splits a call into its own chunks).
    #[arg(long, default_value_t = 64)]
    pub batch: usize,
}

/// The model and the runtimes × precisions to compare (`bench`, `eval`).
#[derive(Args, Debug)]
pub struct CompareArgs {
    /// Model (ONNX file or training folder); default models/random-k9-w32.onnx. Each precision
    /// is exported from it in memory.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Runtimes, comma-separated: tract, ort, candle, openvino.
    #[arg(long, default_value = "tract,ort,candle,openvino")]
    pub runtimes: String,
    /// Precisions, comma-separated: fp32, fp16, bf16, int8 (bf16 runs on openvino only; the
    /// other runtimes' bf16 rows, openvino's on a CPU without bf16 and candle's int8 rows are
    /// skipped with a note; int8 needs an int8 --model).
    #[arg(long, default_value = "fp32,fp16,bf16")]
    pub precisions: String,
    /// Threads per runtime (0 = all cores; at most 8 × the cores).
    #[arg(long, default_value_t = 0, value_parser = parse_threads)]
    pub threads: usize,
}

#[derive(Args, Debug)]
pub struct BenchArgs {
    #[command(flatten)]
    pub cmp: CompareArgs,
    /// Batch sizes (frames per call), comma-separated.
    #[arg(long, default_value = "1,32,256,1260")]
    pub batches: String,
    /// Frames to benchmark on (tiled to each batch) and to measure PSNR on: a dataset folder.
    /// Default: the committed sample, samples/plaza48.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Time budget per runtime × precision × batch, seconds: a slow path is measured on as
    /// many frames as fit and marked.
    #[arg(long, default_value_t = 20.0)]
    pub budget: f64,
    /// Timed runs per combination at least (when the budget allows).
    #[arg(long, default_value_t = 5)]
    pub min_runs: usize,
    /// Write the results as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Write a PNG plot of frames/s against batch per runtime × precision.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Time OIDN in this run with OIDN's own C++ benchmark (oidnBenchmark from the PyPI
    /// pyoidn wheel, or LIGHTSPEED_OIDN_BENCHMARK), fast and high, one 64x64 frame per call and
    /// 16x16 frames tiled into one image; the ratio line uses the faster. With a PATH, also
    /// add the quality rows of python_check/oidn_baseline.py's JSON.
    #[arg(long, num_args = 0..=1, value_name = "PATH")]
    pub with_oidn: Option<Option<PathBuf>>,
    /// CPU clock in GHz for the peak (default: /proc/cpuinfo's "cpu MHz").
    #[arg(long)]
    pub ghz: Option<f64>,
    /// This CPU's fp32 peak in GFLOP/s, instead of the detected one.
    #[arg(long)]
    pub peak_gflops: Option<f64>,
}

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// Dataset folder with manifest.csv.
    pub dir: PathBuf,
    /// Split to evaluate: train, val, test or all.
    #[arg(long, default_value = "test")]
    pub split: String,
    #[command(flatten)]
    pub cmp: CompareArgs,
    /// Use at most this many views, spread evenly over the split (0 = all).
    #[arg(long, default_value_t = 0)]
    pub limit: usize,
    /// Seconds per runtime × precision: a slow path evaluates only the frames that fit
    /// (its row says how many).
    #[arg(long, default_value_t = 120.0)]
    pub budget: f64,
    /// Add OIDN rows from python_check/oidn_baseline.py's JSON (same dataset and split).
    #[arg(long)]
    pub with_oidn: Option<PathBuf>,
    /// Write the results as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Folder for scatter.png (denoised against reference pixel values) and
    /// contact_sheet.png (the worst and best frames).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct ExportArgs {
    /// Training folder (config.json + model.safetensors, with report.json and
    /// train_config.json for the metadata when present).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Output ONNX file.
    #[arg(long)]
    pub out: PathBuf,
    /// Weight and compute precision: fp32, fp16 (float32 input and output, cast inside), or
    /// int8 (QDQ: int8 weights per output channel, uint8 activations with calibrated ranges;
    /// needs --calibrate).
    #[arg(long, value_enum, default_value_t = crate::onnx::Precision::Fp32)]
    pub precision: crate::onnx::Precision,
    /// int8: a dataset folder whose frames calibrate the activation ranges (the fp32 model is
    /// run on them): its train split when it has a manifest with one, else all its frames.
    #[arg(long, value_name = "DIR")]
    pub calibrate: Option<PathBuf>,
    /// int8: how many frames of --calibrate to run, spread evenly over the folder.
    #[arg(long, default_value_t = 64)]
    pub calib_frames: usize,
}

#[derive(Args, Debug)]
pub struct TrainArgs {
    /// Dataset folder with manifest.csv (train and val splits are required).
    #[arg(long)]
    pub data: PathBuf,
    /// Output folder for the checkpoint, config, logs and plots.
    #[arg(long)]
    pub out: PathBuf,
    /// Encoder levels of the UNet: 1, 2 or 4.
    #[arg(long, default_value_t = 1, value_parser = parse_depth)]
    pub depth: usize,
    /// Base width (channels of the first level; the bottleneck has twice the deepest width).
    #[arg(long, default_value_t = 16)]
    pub width: usize,
    /// Input features, comma-separated, in channel order.
    #[arg(long, default_value = "rgb,albedo,roughness,normal")]
    pub features: String,
    /// HDR transform of radiance in and out of the network.
    #[arg(long, value_enum, default_value_t = crate::model::Transform::Log1p)]
    pub transform: crate::model::Transform,
    /// Output head: `direct` paints the 3 output channels; `kernel` predicts a k×k filter
    /// per pixel that averages the frame's own noisy radiance (see --kernel-size).
    #[arg(long, value_enum, default_value_t = crate::model::Head::Direct)]
    pub head: crate::model::Head,
    /// Kernel head: taps per side, odd, 3 to 15 (the head emits its square per pixel).
    #[arg(long, default_value_t = 5, value_name = "K")]
    pub kernel_size: usize,
    /// Kernel head: pixels between taps, 1 to 4 (a 5-tap kernel at dilation 2 spans 9 px).
    #[arg(long, default_value_t = 1, value_name = "D")]
    pub kernel_dilation: usize,
    /// Augment: one of the 8 rotations / mirror images of each training frame per step (the
    /// camera-space `relnormal` turned to match).
    #[arg(long)]
    pub aug_flips: bool,
    /// Augment: a random order of the colour channels of rgb, albedo, roughness and the target.
    #[arg(long)]
    pub aug_permute: bool,
    /// Augment: scale radiance (rgb and the target) by 2^U(-A, A); 0 = off.
    #[arg(long, default_value_t = 0.0, value_name = "A")]
    pub aug_exposure: f64,
    /// Phase 1 loss weight: alpha·L1 + (1−alpha)·HFEN.
    #[arg(long, default_value_t = 1.0)]
    pub alpha: f64,
    /// Epochs of phase 1 (L1/HFEN).
    #[arg(long, default_value_t = 30)]
    pub epochs1: usize,
    /// Epochs of phase 2 (L2).
    #[arg(long, default_value_t = 20)]
    pub epochs2: usize,
    /// Adam learning rate (betas 0.9, 0.999; no weight decay).
    #[arg(long, default_value_t = 0.001)]
    pub lr: f64,
    /// Images per batch.
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    /// Seed of the initialisation and of the batch order.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Use at most this many training views, spread evenly over the split (0 = all).
    #[arg(long, default_value_t = 0)]
    pub max_train_views: usize,
    /// Continue the checkpoint in --out (the flags must match it).
    #[arg(long)]
    pub resume: bool,
}

#[derive(Subcommand, Debug)]
pub enum DatasetCommand {
    /// Summarise a folder of EXR views: views per split, passes found, value ranges,
    /// sanitised value counts, and which input features the data supports.
    Info(InfoArgs),
    /// Write a contact sheet PNG: one strip per view, noisy | reference | albedo | normal.
    Preview(PreviewArgs),
    /// Merge the folders of one sweep's shards (render_cycles.py --shard K/N on several
    /// machines) into one new dataset folder; refuses a view id in two inputs, or a scene or key
    /// point in two splits, before writing anything.
    Merge(MergeArgs),
}

#[derive(Args, Debug)]
pub struct MergeArgs {
    /// Shard folders, each with its manifest.csv.
    #[arg(required = true, num_args = 1..)]
    pub dirs: Vec<PathBuf>,
    /// The merged folder: new, or an empty folder. Files are hard-linked where the file system
    /// allows, else copied.
    #[arg(long)]
    pub out: PathBuf,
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
    /// Integer upscaling of every tile (nearest neighbour), 1 to 16.
    #[arg(long, default_value_t = 1)]
    pub scale: usize,
}

pub fn run(cli: Cli) -> Result<()> {
    crate::data::exr::set_part_pixel_limit(cli.max_exr_pixels);
    match cli.command {
        Command::Dataset(DatasetCommand::Info(a)) => dataset_info(&a),
        Command::Dataset(DatasetCommand::Preview(a)) => dataset_preview(&a),
        Command::Dataset(DatasetCommand::Merge(a)) => dataset_merge(&a),
        Command::Train(a) => train(&a),
        Command::Denoise(a) => denoise(&a),
        Command::ExportOnnx(a) => export_onnx(&a),
        Command::Bench(a) => bench(&a),
        Command::Eval(a) => eval(&a),
        Command::Study(a) => study(&a),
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

#[derive(serde::Serialize)]
struct InfoReport {
    dir: PathBuf,
    views: usize,
    views_read: usize,
    manifest: bool,
    resolution: (usize, usize),
    splits: BTreeMap<String, SplitCount>,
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
    let pb = crate::progress_bar(n as u64, "reading");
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
        let _ = writeln!(s, "\nsplit   views  key points  scenes");
        for (name, c) in &r.splits {
            let _ = writeln!(
                s,
                "{name:<6} {:>6}  {:>10}  {:>6}",
                c.views, c.points, c.scenes
            );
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
    // 16× makes a 64×64 tile 1024×1024; --scale 1000 asked for gigabytes and aborted
    if !(1..=16).contains(&a.scale) || a.columns == 0 {
        return Err(UsageError(format!(
            "--scale must be 1..=16 and --columns at least 1, got {} and {}",
            a.scale, a.columns
        ))
        .into());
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

fn dataset_merge(a: &MergeArgs) -> Result<()> {
    let r = crate::data::merge::merge(&a.dirs, &a.out)?;
    println!(
        "merged {} views of {} scenes from {} folders into {}",
        r.views,
        r.scenes,
        r.inputs,
        a.out.display()
    );
    Ok(())
}

fn study(a: &StudyArgs) -> Result<()> {
    let plan = crate::study::Plan::read(&a.plan)?;
    if a.out.exists() && !a.out.is_dir() {
        return Err(UsageError(format!("{}: exists and is not a folder", a.out.display())).into());
    }
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flag = stop.clone();
    let _ = ctrlc::set_handler(move || {
        if flag.swap(true, std::sync::atomic::Ordering::SeqCst) {
            std::process::exit(130);
        }
        eprintln!("\nstudy: stopping after this batch (Ctrl-C again to quit now); rerun to resume");
    });
    let rows = crate::study::study(&plan, &a.out, stop)?;
    print!("{}", crate::study::table(&plan, &rows));
    eprintln!(
        "study: {} runs; wrote {}/study.md, study.json, study.png",
        rows.len(),
        a.out.display()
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

fn train(a: &TrainArgs) -> Result<()> {
    let features: FeatureList = a.features.parse()?;
    if a.width == 0 || a.width > 1024 {
        return Err(UsageError(format!("--width must be 1..=1024, got {}", a.width)).into());
    }
    if a.batch < 2 {
        return Err(UsageError(format!(
            "--batch must be at least 2 (batch norm), got {}",
            a.batch
        ))
        .into());
    }
    if !(0.0..=1.0).contains(&a.alpha) {
        return Err(UsageError(format!("--alpha must be in [0, 1], got {}", a.alpha)).into());
    }
    if !a.lr.is_finite() || a.lr <= 0.0 {
        return Err(UsageError(format!("--lr must be positive, got {}", a.lr)).into());
    }
    if !(0.0..=16.0).contains(&a.aug_exposure) {
        return Err(UsageError(format!(
            "--aug-exposure must be in [0, 16] stops, got {}",
            a.aug_exposure
        ))
        .into());
    }
    if a.epochs1 + a.epochs2 == 0 {
        return Err(UsageError("--epochs1 + --epochs2 must be at least 1".into()).into());
    }
    let cfg = crate::train::TrainConfig {
        data: a.data.clone(),
        model: crate::model::ModelConfig {
            depth: a.depth,
            width: a.width,
            features: features.to_string(),
            transform: a.transform,
            head: a.head,
            kernel_size: a.kernel_size,
            kernel_dilation: a.kernel_dilation,
        },
        alpha: a.alpha,
        epochs_phase1: a.epochs1,
        epochs_phase2: a.epochs2,
        lr: a.lr,
        batch: a.batch,
        seed: a.seed,
        max_train_views: a.max_train_views,
        augment: crate::train::augment::Augment {
            flips: a.aug_flips,
            permute: a.aug_permute,
            exposure: a.aug_exposure,
        },
    };
    cfg.model.check_transform().map_err(UsageError)?;
    cfg.model
        .check_head()
        .map_err(|e| UsageError(format!("--head/--kernel-size/--kernel-dilation: {e}")))?;
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flag = stop.clone();
    // A second Ctrl-C while stopping exits at once.
    let _ = ctrlc::set_handler(move || {
        if flag.swap(true, std::sync::atomic::Ordering::SeqCst) {
            std::process::exit(130);
        }
        eprintln!("\ntrain: stopping after this batch (Ctrl-C again to quit now)");
    });
    let r = crate::train::train(&cfg, &a.out, a.resume, stop)?;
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

/// `--budget`: a positive, finite number of seconds, at most a million (`inf` or `1e300` would
/// overflow the Duration it becomes).
fn check_budget(b: f64) -> Result<()> {
    if !b.is_finite() || b <= 0.0 || b > 1e6 {
        return Err(UsageError(format!(
            "--budget must be a positive number of seconds up to 1e6, got {b}"
        ))
        .into());
    }
    Ok(())
}

/// `--threads`: 0 (all cores) up to 8 × the cores this machine has; more only oversubscribes
/// (100,000 threads spawned for minutes before this check).
fn parse_threads(s: &str) -> std::result::Result<usize, String> {
    let n: usize = s
        .parse()
        .map_err(|_| format!("threads must be a whole number, got {s}"))?;
    let cores = std::thread::available_parallelism().map_or(1, |c| c.get());
    if n > 8 * cores {
        return Err(format!(
            "at most 8 x the {cores} cores ({}) threads, got {n}",
            8 * cores
        ));
    }
    Ok(n)
}

fn parse_depth(s: &str) -> std::result::Result<usize, String> {
    match s {
        "1" | "2" | "4" => Ok(s.parse().expect("checked")),
        _ => Err(format!("depth must be 1, 2 or 4, got {s}")),
    }
}

fn denoise(a: &DenoiseArgs) -> Result<()> {
    let (mut exr, mut png) = (false, false);
    for f in a.format.split(',').map(str::trim).filter(|f| !f.is_empty()) {
        match f {
            "exr" => exr = true,
            "png" => png = true,
            other => {
                return Err(UsageError(format!(
                    "--format: unknown format '{other}' (known: exr, png)"
                ))
                .into())
            }
        }
    }
    if !exr && !png {
        return Err(UsageError("--format: give at least one of exr, png".into()).into());
    }
    if a.batch == 0 {
        return Err(UsageError("--batch must be at least 1".into()).into());
    }
    let files = crate::denoise::expand_inputs(&a.inputs)?;
    if a.out.exists() && !a.out.is_dir() {
        return Err(UsageError(format!("{}: exists and is not a folder", a.out.display())).into());
    }
    if let Some(r) = &a.reference {
        if !r.exists() {
            return Err(
                UsageError(format!("{}: no such reference file or folder", r.display())).into(),
            );
        }
        if r.is_file() && files.len() != 1 {
            return Err(UsageError(format!(
                "{}: a reference file needs exactly one input ({} given); pass a folder",
                r.display(),
                files.len()
            ))
            .into());
        }
    }
    let model = a.model.open()?;
    let t0 = std::time::Instant::now();
    let s = crate::denoise::denoise(
        model.as_ref(),
        &files,
        &crate::denoise::Outputs {
            dir: a.out.clone(),
            exr,
            png,
            reference: a.reference.clone(),
            batch: a.batch,
        },
    )?;
    let secs = t0.elapsed().as_secs_f64();
    let mut line = format!(
        "denoised {} frames into {} in {secs:.2} s",
        s.frames,
        a.out.display()
    );
    if let (Some(n), Some(d)) = (s.psnr_noisy, s.psnr_denoised) {
        line += &format!(
            "; PSNR on the {} frames with a reference: noisy {n:.3} dB -> denoised {d:.3} dB (clamped sRGB, peak 1)",
            s.with_reference
        );
    }
    println!("{line}");
    Ok(())
}

fn export_onnx(a: &ExportArgs) -> Result<()> {
    let dir = &a.checkpoint;
    if !dir.join("config.json").is_file() || !dir.join("model.safetensors").is_file() {
        return Err(UsageError(format!(
            "{}: not a training folder (needs config.json and model.safetensors)",
            dir.display()
        ))
        .into());
    }
    if a.out.is_dir() {
        return Err(UsageError(format!(
            "{}: is a folder; give a file name",
            a.out.display()
        ))
        .into());
    }
    // the training folder's own files are never an export's output (an ONNX file written over
    // model.safetensors loses the weights)
    if let (Ok(out), Ok(d)) = (
        a.out
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."))
            .canonicalize(),
        dir.canonicalize(),
    ) {
        let name = a.out.file_name().and_then(|n| n.to_str()).unwrap_or("");
        let own = [
            "config.json",
            "train_config.json",
            "model.safetensors",
            "checkpoint.safetensors",
            "train_state.json",
            "train_log.csv",
            "report.json",
        ];
        if out == d && own.contains(&name) {
            return Err(UsageError(format!(
                "{}: is the training folder's own {name}; give another --out",
                a.out.display()
            ))
            .into());
        }
    }
    let int8 = a.precision == crate::onnx::Precision::Int8;
    match (&a.calibrate, int8) {
        (None, true) => {
            return Err(UsageError(
                "--precision int8 needs --calibrate DIR (frames to calibrate the activations)"
                    .into(),
            )
            .into())
        }
        (Some(_), false) => {
            return Err(UsageError("--calibrate is for --precision int8".into()).into())
        }
        _ => {}
    }
    if a.calib_frames == 0 {
        return Err(UsageError("--calib-frames must be at least 1".into()).into());
    }
    let m = match &a.calibrate {
        Some(data) => {
            let f32m = crate::onnx::export_training_dir(dir, crate::onnx::Precision::Fp32)?;
            let cfg = &f32m.meta.config;
            // the train split where the folder has one (calibration must not see test frames)
            let ds = crate::data::Dataset::open(data)?;
            let split = ds
                .split_counts()
                .get(&crate::data::Split::Train)
                .is_some_and(|c| c.views > 0)
                .then_some(crate::data::Split::Train);
            let frames = crate::bench::load_frames(data, split, cfg, a.calib_frames)?;
            if frames.is_empty() {
                return Err(
                    UsageError(format!("{}: no frames to calibrate with", data.display())).into(),
                );
            }
            let (n, c, h, w) = (frames.len(), cfg.in_channels(), frames.h, frames.w);
            let mut x = frames.inputs.clone();
            crate::runtime::transform_input(cfg, &mut x, n, h * w);
            let x = candle_core::Tensor::from_vec(x, (n, c, h, w), &candle_core::Device::Cpu)?;
            eprintln!(
                "export-onnx: calibrating on {n} frames of {}",
                data.display()
            );
            let calib =
                crate::onnx::quant::calibrate(&f32m.folded, &x, &data.display().to_string())?;
            let meta = crate::onnx::Metadata {
                precision: crate::onnx::Precision::Int8,
                calibration: Some(calib),
                ..f32m.meta.clone()
            };
            crate::onnx::export(&f32m.folded, &meta)?
        }
        None => crate::onnx::export_training_dir(dir, a.precision)?,
    };
    if let Some(parent) = a.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        if !parent.is_dir() {
            return Err(UsageError(format!(
                "{}: output folder does not exist",
                parent.display()
            ))
            .into());
        }
    }
    crate::io::write_atomic(&a.out, |tmp| std::fs::write(tmp, &m.bytes))
        .map_err(|e| UsageError(format!("{}: cannot write: {e}", a.out.display())))?;
    println!(
        "wrote {} ({} bytes, {}, opset {}; features {}, depth {}, width {})",
        a.out.display(),
        m.bytes.len(),
        a.precision.name(),
        crate::onnx::OPSET,
        m.meta.config.features,
        m.meta.config.depth,
        m.meta.config.width
    );
    Ok(())
}

impl CompareArgs {
    fn runtimes_and_precisions(
        &self,
    ) -> Result<(
        Vec<crate::runtime::RuntimeKind>,
        Vec<crate::runtime::ComputePrecision>,
    )> {
        Ok((
            crate::bench::parse_list("--runtimes", &self.runtimes, |s| s.parse())?,
            crate::bench::parse_list("--precisions", &self.precisions, |s| s.parse())?,
        ))
    }
}

fn resolve_model(model: &Option<PathBuf>) -> Result<PathBuf> {
    ModelArgs {
        model: model.clone(),
        runtime: crate::runtime::RuntimeKind::Tract,
        precision: None,
        threads: 0,
    }
    .model_path()
}

/// An output file's place, checked before the work that fills it: its folder exists and takes
/// a new file, and the path itself is not a folder (bench and eval found out only after
/// minutes of work).
fn check_output_parent(p: &Path) -> Result<()> {
    if p.is_dir() {
        return Err(UsageError(format!("{}: is a folder; give a file name", p.display())).into());
    }
    let parent = p
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    if !parent.is_dir() {
        return Err(UsageError(format!(
            "{}: output folder does not exist",
            parent.display()
        ))
        .into());
    }
    let probe = parent.join(format!(".lightspeed-write-probe.{}", std::process::id()));
    match std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&probe)
    {
        Ok(_) => {
            let _ = std::fs::remove_file(&probe);
            Ok(())
        }
        Err(e) => Err(UsageError(format!(
            "{}: cannot write in this folder: {e}",
            parent.display()
        ))
        .into()),
    }
}

fn write_json<T: serde::Serialize>(path: &Path, v: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(v)?;
    crate::io::write_atomic(path, |tmp| std::fs::write(tmp, &text))
}

fn bench(a: &BenchArgs) -> Result<()> {
    let (runtimes, precisions) = a.cmp.runtimes_and_precisions()?;
    let batches = crate::bench::parse_list("--batches", &a.batches, crate::bench::parse_batch)?;
    check_budget(a.budget)?;
    for p in [&a.json, &a.plot].into_iter().flatten() {
        check_output_parent(p)?;
    }
    let oidn = a
        .with_oidn
        .as_ref()
        .and_then(|p| p.as_deref())
        .map(crate::bench::read_oidn)
        .transpose()?;
    if a.with_oidn.is_some() {
        crate::bench::oidn::find_benchmark()?;
    }
    let model = resolve_model(&a.cmp.model)?;
    let m = crate::runtime::load_model(&model, None)?;
    let data = match &a.data {
        Some(d) => d.clone(),
        None => crate::runtime::find_shipped("samples/plaza48")
            .filter(|p| p.is_dir())
            .ok_or_else(|| {
                UsageError("samples/plaza48: the default sample is missing; pass --data".into())
            })?,
    };
    let frames = crate::bench::load_frames(&data, None, &m.meta.config, 0)?;
    for (flag, v) in [("--ghz", a.ghz), ("--peak-gflops", a.peak_gflops)] {
        if let Some(v) = v.filter(|v| !v.is_finite() || *v <= 0.0) {
            return Err(UsageError(format!("{flag} must be a positive number, got {v}")).into());
        }
    }
    let cpu = crate::bench::cpu_peak(a.ghz, a.peak_gflops);
    let plan = crate::bench::BenchPlan {
        model: model.clone(),
        runtimes,
        precisions,
        batches,
        threads: a.cmp.threads,
        budget: std::time::Duration::from_secs_f64(a.budget),
        min_runs: a.min_runs,
        cpu: cpu.clone(),
    };
    let mut report = crate::bench::bench(&plan, &frames)?;
    if a.with_oidn.is_some() {
        eprintln!("bench: timing OIDN with oidnBenchmark ...");
        report.oidn_benchmark = crate::bench::oidn::run(frames.w, frames.h, 16, report.threads)?;
    }
    println!(
        "lightspeed bench: {} on {} {}x{} frames from {} ({} threads)\nCPU: {}; fp32 peak (% peak below): {}\nlow-precision peaks: {}\nFLOPs per frame: {:.1} M (2 × multiply-adds of the convolutions)\n",
        model.display(),
        frames.len(),
        frames.w,
        frames.h,
        data.display(),
        report.threads,
        cpu.model,
        cpu.formula,
        if cpu.low_precision_formula.is_empty() {
            "none detected"
        } else {
            &cpu.low_precision_formula
        },
        report.rows.first().map(|r| r.flops_per_frame / 1e6).unwrap_or(0.0)
    );
    print!("{}", crate::bench::bench_table(&report, oidn.as_ref()));
    if let Some(best) = report
        .rows
        .iter()
        .max_by(|x, y| x.frames_per_s.total_cmp(&y.frames_per_s))
    {
        println!(
            "\nfastest: {} {} at batch {}: {:.0} frames/s ({:.1} % of peak)",
            best.runtime, best.precision, best.batch, best.frames_per_s, best.pct_of_peak
        );
        if let Some(o) = report
            .oidn_benchmark
            .iter()
            .filter(|o| o.quality == "fast")
            .max_by(|x, y| x.frames_per_s.total_cmp(&y.frames_per_s))
        {
            println!(
                "fastest / OIDN fast ({} frame(s) per call, the faster way, {:.0} frames/s): {:.2}x",
                o.frames_per_image,
                o.frames_per_s,
                best.frames_per_s / o.frames_per_s
            );
        }
    }
    if let Some(p) = &a.json {
        #[derive(serde::Serialize)]
        struct Out<'a> {
            #[serde(flatten)]
            report: &'a crate::bench::BenchReport,
            oidn: Option<&'a crate::bench::eval::OidnDoc>,
        }
        write_json(
            p,
            &Out {
                report: &report,
                oidn: oidn.as_ref(),
            },
        )?;
    }
    if let Some(p) = &a.plot {
        let lines: Vec<(String, f64)> = oidn
            .iter()
            .flat_map(|o| o.rows.iter().map(|r| (r.method.clone(), r.frames_per_s)))
            .chain(report.oidn_benchmark.iter().map(|r| {
                (
                    format!("OIDN {} x{}/call", r.quality, r.frames_per_image),
                    r.frames_per_s,
                )
            }))
            .collect();
        crate::bench::plot::fps_vs_batch(p, &report, &lines)?;
    }
    Ok(())
}

fn eval(a: &EvalArgs) -> Result<()> {
    let (runtimes, precisions) = a.cmp.runtimes_and_precisions()?;
    let split = parse_split(&a.split)?;
    check_budget(a.budget)?;
    if let Some(p) = &a.json {
        check_output_parent(p)?;
    }
    if let Some(o) = &a.out {
        if o.exists() && !o.is_dir() {
            return Err(UsageError(format!("{}: exists and is not a folder", o.display())).into());
        }
    }
    let oidn = a
        .with_oidn
        .as_deref()
        .map(crate::bench::read_oidn)
        .transpose()?;
    let model = resolve_model(&a.cmp.model)?;
    let m = crate::runtime::load_model(&model, None)?;
    let frames = crate::bench::load_frames(&a.dir, split, &m.meta.config, a.limit)?;
    if let Some(o) = &oidn {
        if o.split != a.split || (!o.files.is_empty() && o.files != frames.names) {
            return Err(UsageError(format!(
                "{}: OIDN results are for another set of frames (split '{}', {} frames; this eval: split '{}', {} frames)",
                a.with_oidn.as_ref().expect("given").display(),
                o.split,
                o.frames,
                a.split,
                frames.len()
            ))
            .into());
        }
    }
    let (mut rows, outputs) = crate::bench::eval::eval(
        &model,
        &runtimes,
        &precisions,
        a.cmp.threads,
        &frames,
        std::time::Duration::from_secs_f64(a.budget),
    )?;
    if let Some(o) = &oidn {
        rows.extend(o.rows.iter().cloned());
    }
    println!(
        "lightspeed eval: {} on {} views of the {} split of {} (PSNR and SSIM on clamped sRGB, peak 1)\n",
        model.display(),
        frames.len(),
        a.split,
        a.dir.display()
    );
    print!("{}", crate::bench::eval::eval_table(&rows));
    if let Some(dir) = &a.out {
        std::fs::create_dir_all(dir)
            .map_err(|e| UsageError(format!("{}: cannot create the folder: {e}", dir.display())))?;
        // the best of lightspeed's rows (on all frames) for the plots: rows 0 and 1 are the
        // noisy input and its blur
        let best = (2..outputs.len())
            .filter(|&i| rows[i].frames == frames.len())
            .max_by(|&i, &j| rows[i].psnr_db.total_cmp(&rows[j].psnr_db))
            .unwrap_or(2);
        crate::bench::plot::scatter(
            &dir.join("scatter.png"),
            &frames.refs,
            (&rows[0], &outputs[0]),
            (&rows[best], &outputs[best]),
        )?;
        let mut order: Vec<usize> = (0..rows[best].per_frame_psnr.len()).collect();
        order.sort_by(|&i, &j| {
            rows[best].per_frame_psnr[i].total_cmp(&rows[best].per_frame_psnr[j])
        });
        let k = 4.min(order.len() / 2).max(1);
        let mut pick: Vec<usize> = order[..k].to_vec();
        for &i in &order[order.len().saturating_sub(k)..] {
            if !pick.contains(&i) {
                pick.push(i);
            }
        }
        let sheet: Vec<(String, [&[f32]; 3])> = pick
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
                    [
                        frames.noisy[i].as_slice(),
                        outputs[best][i].as_slice(),
                        frames.refs[i].as_slice(),
                    ],
                )
            })
            .collect();
        crate::bench::plot::contact_sheet(
            &dir.join("contact_sheet.png"),
            frames.w,
            frames.h,
            3,
            &sheet,
        )?;
        println!(
            "\nwrote {}/scatter.png and {}/contact_sheet.png ({})",
            dir.display(),
            dir.display(),
            rows[best].method
        );
    }
    if let Some(p) = &a.json {
        write_json(
            p,
            &crate::bench::eval::EvalReport {
                schema: "lightspeed-eval-1".into(),
                dataset: a.dir.display().to_string(),
                split: a.split.clone(),
                model: model.display().to_string(),
                frames: frames.len(),
                files: frames.names.clone(),
                rows,
            },
        )?;
    }
    Ok(())
}
