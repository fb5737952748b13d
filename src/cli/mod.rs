//! The command line, private to the binary: clap parses the arguments once into these
//! structs, each command's file checks them and hands typed values to the library's stage
//! modules, and prints. No business logic lives here (the dataset summary, frame selection
//! and split sampling are in `lightspeed::data` and `lightspeed::bench`).

mod bench;
mod dataset;
mod denoise;
mod eval;
mod export;
mod train;

use std::path::{Path, PathBuf};

use anyhow::Result;
use clap::{Args, Parser, Subcommand};

use lightspeed::data::Split;
use lightspeed::error::UsageError;
use lightspeed::runtime::{ComputePrecision, RuntimeKind};

use bench::BenchArgs;
use dataset::DatasetCommand;
use denoise::DenoiseArgs;
use eval::EvalArgs;
use export::ExportArgs;
use train::{StudyArgs, TrainArgs};

#[derive(Parser, Debug)]
#[command(name = "lightspeed", version, about = "Real-time denoising of low-resolution path-traced images with a tiny UNet", long_about = None)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
    /// Largest EXR part read, in pixels (width × height), checked on the headers before any
    /// pixel buffer exists; raise it for larger renders.
    #[arg(long, global = true, default_value_t = lightspeed::data::exr::MAX_PART_PIXELS)]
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
    /// Quality of each runtime × precision on a dataset split: PSNR, SSIM, FLIP and R against
    /// the 512-spp references, with the noisy input, its Gaussian blur (σ chosen on the
    /// dataset's val views, 1 to 6 px) and OIDN (--with-oidn) as baselines.
    Eval(EvalArgs),
    /// Train several configurations (a JSON plan) with one schedule and score each on held-out
    /// scenes: one table (OUT/study.md, study.json) and one plot (study.png); a rerun resumes.
    Study(StudyArgs),
}

/// Which model to run, and how: shared by every command that runs a model.
#[derive(Args, Debug, Clone)]
pub struct ModelArgs {
    /// Model: an ONNX file from `export-onnx`, or a training folder (config.json +
    /// model.safetensors). Default: models/rs-d3w16-k3s4-pooled-detail.onnx (its .fp16.onnx
    /// with --precision fp16), a multi-scale model trained on the random and the structured
    /// family, at or above OIDN high's PSNR and ꟻLIP on both families' held-out scenes;
    /// models/mixed-k9s2-w32.onnx is the previous default (slower, behind it there);
    /// models/plaza-w16.onnx is faster but a model of the plaza scene alone (models/README.md).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Quality tier instead of --model, as OIDN has them: `fast` is the fastest shipped model at
    /// OIDN high's PSNR and ꟻLIP on both families' held-out scenes (1-spp aux only), `high` the
    /// best at OIDN fast's speed or above: `fast` is the default model, `high` the same design
    /// with 5×5 kernel taps, models/rs-d3w16-k5s4-pooled-detail.onnx (with --aux clean, `high`
    /// is the clean-aux model; models/README.md).
    /// `bench` and `eval` take it too.
    #[arg(long, value_enum, conflicts_with = "model")]
    pub quality: Option<lightspeed::runtime::Quality>,
    /// Inference runtime: tract (pure Rust), ort (ONNX Runtime, loaded from the PyPI
    /// onnxruntime wheel or ORT_DYLIB_PATH), candle (lightspeed's kernels) or openvino
    /// (Intel's, loaded from the PyPI openvino wheel or LIGHTSPEED_OPENVINO_LIB).
    #[arg(long, value_enum, default_value_t = lightspeed::runtime::RuntimeKind::Tract)]
    pub runtime: lightspeed::runtime::RuntimeKind,
    /// Precision to run in: fp32, fp16, bf16 (fp32 weights, bfloat16 compute; openvino
    /// only, on CPUs with AMX or AVX512-BF16), or int8 (a file from `export-onnx --precision
    /// int8`; ort, openvino, tract; without --model, the default's or the tier's shipped int8
    /// file, calibrated on training frames of both families). Default: the model file's own.
    /// fp32/fp16 models are converted to each other in memory.
    #[arg(long, value_enum)]
    pub precision: Option<lightspeed::runtime::ComputePrecision>,
    /// Threads for the runtime (0 = all cores; at most 8 × the cores).
    #[arg(long, default_value_t = 0, value_parser = parse_threads)]
    pub threads: usize,
}

impl ModelArgs {
    /// The model path: --model, or the shipped default for the precision: the checkout's file
    /// (the working directory's, or the checkout this binary sits in), else the copy built
    /// into the binary (`runtime::BUILTIN`), so an installed binary runs anywhere.
    /// For the aux buffers the user has (`--aux`): without `--model`, `--aux clean` picks
    /// the shipped model trained on clean aux.
    pub fn model_path_for(&self, aux: Option<lightspeed::data::AuxSource>) -> Result<PathBuf> {
        let aux = aux.unwrap_or_default();
        if let Some(q) = self.quality {
            return lightspeed::runtime::tier_path_for(q, aux);
        }
        if let Some(m) = &self.model {
            if !m.exists() {
                return Err(
                    UsageError(format!("{}: no such model file or folder", m.display())).into(),
                );
            }
            return Ok(m.clone());
        }
        let fp16 = self.precision == Some(lightspeed::runtime::ComputePrecision::Fp16);
        let name = lightspeed::runtime::shipped_for(aux, fp16);
        lightspeed::runtime::shipped_path(name).ok_or_else(|| {
            UsageError(format!(
                "{name}: the default model is missing; pass --model"
            ))
            .into()
        })
    }

    /// [`Self::model_path_for`] for camera paths (`denoise --sequence`): without `--model`,
    /// `--quality` or `--aux clean`, the shipped recurrent model.
    pub fn sequence_path_for(&self, aux: Option<lightspeed::data::AuxSource>) -> Result<PathBuf> {
        let clean = aux == Some(lightspeed::data::AuxSource::Clean);
        if self.model.is_some() || self.quality.is_some() || clean {
            return self.model_path_for(aux);
        }
        let name = lightspeed::runtime::RECURRENT_MODEL;
        lightspeed::runtime::find_shipped(name)
            .filter(|p| p.is_file())
            .or_else(|| lightspeed::runtime::builtin_path(name))
            .ok_or_else(|| {
                UsageError(format!(
                    "{name}: the recurrent model is missing; pass --model"
                ))
                .into()
            })
    }

    /// The runtime opened on `path` with these options.
    pub fn open_path(&self, path: &Path) -> Result<Box<dyn lightspeed::runtime::Denoiser>> {
        lightspeed::runtime::open_path(
            path,
            &lightspeed::runtime::RunOptions {
                runtime: self.runtime,
                precision: self.precision,
                threads: self.threads,
            },
        )
    }

    /// The runtime opened on [`Self::model_path_for`] `aux`.
    pub fn open_for(
        &self,
        aux: Option<lightspeed::data::AuxSource>,
    ) -> Result<Box<dyn lightspeed::runtime::Denoiser>> {
        lightspeed::runtime::open_path(
            &self.model_path_for(aux)?,
            &lightspeed::runtime::RunOptions {
                runtime: self.runtime,
                precision: self.precision,
                threads: self.threads,
            },
        )
    }
}

/// The model and the runtimes × precisions to compare (`bench`, `eval`).
#[derive(Args, Debug)]
pub struct CompareArgs {
    /// Model (ONNX file or training folder); default models/rs-d3w16-k3s4-pooled-detail.onnx.
    /// Each precision is exported from it in memory.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Quality tier instead of --model: `fast` (the default model) or `high`
    /// (models/rs-d3w16-k5s4-pooled-detail.onnx; models/README.md).
    #[arg(long, value_enum, conflicts_with = "model")]
    pub quality: Option<lightspeed::runtime::Quality>,
    /// Runtimes, comma-separated: tract, ort, candle, openvino.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "tract,ort,candle,openvino"
    )]
    pub runtimes: Vec<RuntimeKind>,
    /// Precisions, comma-separated: fp32, fp16, bf16, int8 (bf16 runs on openvino only; the
    /// other runtimes' bf16 rows, openvino's on a CPU without bf16 and candle's int8 rows are
    /// skipped with a note; int8 needs an int8 --model).
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "fp32,fp16,bf16"
    )]
    pub precisions: Vec<ComputePrecision>,
    /// Threads per runtime (0 = all cores; at most 8 × the cores).
    #[arg(long, default_value_t = 0, value_parser = parse_threads)]
    pub threads: usize,
}

pub fn run(cli: Cli) -> Result<()> {
    lightspeed::data::exr::set_part_pixel_limit(cli.max_exr_pixels);
    match cli.command {
        Command::Dataset(DatasetCommand::Info(a)) => dataset::info(&a),
        Command::Dataset(DatasetCommand::Preview(a)) => dataset::preview(&a),
        Command::Dataset(DatasetCommand::Merge(a)) => dataset::merge(&a),
        Command::Train(a) => train::train(&a),
        Command::Denoise(a) => denoise::denoise(&a),
        Command::ExportOnnx(a) => export::export_onnx(&a),
        Command::Bench(a) => bench::bench(&a),
        Command::Eval(a) => eval::eval(&a),
        Command::Study(a) => train::study(&a),
    }
}

/// A clap error as one line (the message and the valid values, without the blank line and
/// the "For more information" hint clap adds), so that every bad input is one line; None for
/// `--help`, `--version` and a bare `lightspeed` (the help), which print as clap prints them.
pub fn clap_error_line(e: &clap::Error) -> Option<String> {
    use clap::error::ErrorKind;
    if matches!(
        e.kind(),
        ErrorKind::DisplayHelp
            | ErrorKind::DisplayVersion
            | ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand
    ) {
        return None;
    }
    let text = e.render().to_string();
    let parts: Vec<&str> = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with("For more information"))
        .collect();
    // the valid values stay on the message's line; a tip or the usage follows after "; "
    let mut msg = String::new();
    for p in parts {
        if !msg.is_empty() {
            let same_line = p.starts_with('[') || msg.ends_with(':');
            msg.push_str(if same_line { " " } else { "; " });
        }
        msg.push_str(p);
    }
    Some(msg.strip_prefix("error: ").unwrap_or(&msg).to_string())
}

/// A split flag's value: one split, or all of them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SplitArg {
    Train,
    Val,
    Test,
    All,
}

impl SplitArg {
    /// `all` → None, else that split.
    pub fn split(self) -> Option<Split> {
        match self {
            SplitArg::Train => Some(Split::Train),
            SplitArg::Val => Some(Split::Val),
            SplitArg::Test => Some(Split::Test),
            SplitArg::All => None,
        }
    }
    pub fn name(self) -> &'static str {
        self.split().map_or("all", |s| s.name())
    }
}

/// The items of a list flag in the order given, repeats dropped (`--runtimes tract,tract`).
pub fn unique<T: PartialEq + Copy>(v: &[T]) -> Vec<T> {
    let mut out: Vec<T> = vec![];
    for &x in v {
        if !out.contains(&x) {
            out.push(x);
        }
    }
    out
}

/// `--batches` items: a whole number of frames, at least 1.
pub fn parse_batch(s: &str) -> std::result::Result<usize, String> {
    match s.trim().parse::<usize>() {
        Ok(0) => Err("a batch size of 0 is not allowed".into()),
        Ok(b) => Ok(b),
        Err(_) => Err(format!("'{s}' is not a batch size")),
    }
}

/// An output folder (`denoise --out`, `eval --out`, `study --out`): missing (it will be
/// created) or a folder, never a file.
pub fn check_out_folder(dir: &Path) -> Result<()> {
    if dir.exists() && !dir.is_dir() {
        return Err(UsageError(format!("{}: exists and is not a folder", dir.display())).into());
    }
    Ok(())
}

/// `--budget`: a positive, finite number of seconds, at most a million (`inf` or `1e300` would
/// overflow the Duration it becomes).
pub fn check_budget(b: f64) -> Result<()> {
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
pub fn parse_threads(s: &str) -> std::result::Result<usize, String> {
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

impl CompareArgs {
    /// The runtimes and precisions, each in the order given, repeats dropped.
    pub fn runtimes_and_precisions(&self) -> (Vec<RuntimeKind>, Vec<ComputePrecision>) {
        (unique(&self.runtimes), unique(&self.precisions))
    }
}

pub fn resolve_model(
    model: &Option<PathBuf>,
    quality: Option<lightspeed::runtime::Quality>,
    aux: Option<lightspeed::data::AuxSource>,
) -> Result<PathBuf> {
    ModelArgs {
        model: model.clone(),
        quality,
        runtime: lightspeed::runtime::RuntimeKind::Tract,
        precision: None,
        threads: 0,
    }
    .model_path_for(aux)
}

/// An output file's place (every command that writes one file: `--json`, `--plot`,
/// `dataset preview --out`, `export-onnx --out`), checked before the work that fills it: its
/// folder exists and takes a new file, and the path itself is not a folder (bench and eval
/// found out only after minutes of work).
pub fn check_output_parent(p: &Path) -> Result<()> {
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

pub fn write_json<T: serde::Serialize>(path: &Path, v: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(v)?;
    lightspeed::io::write_atomic(path, |tmp| std::fs::write(tmp, &text))
}
