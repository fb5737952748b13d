//! `lightspeed bench`.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use lightspeed::error::UsageError;

use super::{
    check_budget, check_output_parent, parse_batch, resolve_model, write_json, CompareArgs,
};

#[derive(Args, Debug)]
pub struct BenchArgs {
    #[command(flatten)]
    pub cmp: CompareArgs,
    /// Batch sizes (frames per call), comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,32,256,1260", value_parser = parse_batch)]
    pub batches: Vec<usize>,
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

pub fn bench(a: &BenchArgs) -> Result<()> {
    let (runtimes, precisions) = a.cmp.runtimes_and_precisions();
    let batches = super::unique(&a.batches);
    check_budget(a.budget)?;
    for p in [&a.json, &a.plot].into_iter().flatten() {
        check_output_parent(p)?;
    }
    let oidn = a
        .with_oidn
        .as_ref()
        .and_then(|p| p.as_deref())
        .map(lightspeed::bench::read_oidn)
        .transpose()?;
    if a.with_oidn.is_some() {
        lightspeed::bench::oidn::find_benchmark()?;
    }
    let model = resolve_model(&a.cmp.model, a.cmp.quality, None)?;
    let m = lightspeed::runtime::load_model(&model, None)?;
    let data = match &a.data {
        Some(d) => d.clone(),
        None => lightspeed::runtime::find_shipped("samples/plaza48")
            .filter(|p| p.is_dir())
            .ok_or_else(|| {
                UsageError("samples/plaza48: the default sample is missing; pass --data".into())
            })?,
    };
    let frames = lightspeed::bench::load_frames(&data, None, &m.meta.config, 0)?;
    for (flag, v) in [("--ghz", a.ghz), ("--peak-gflops", a.peak_gflops)] {
        if let Some(v) = v.filter(|v| !v.is_finite() || *v <= 0.0) {
            return Err(UsageError(format!("{flag} must be a positive number, got {v}")).into());
        }
    }
    let cpu = lightspeed::bench::cpu_peak(a.ghz, a.peak_gflops);
    let plan = lightspeed::bench::BenchPlan {
        model: model.clone(),
        runtimes,
        precisions,
        batches,
        threads: a.cmp.threads,
        budget: std::time::Duration::from_secs_f64(a.budget),
        min_runs: a.min_runs,
        cpu: cpu.clone(),
    };
    let mut report = lightspeed::bench::bench(&plan, &frames)?;
    if a.with_oidn.is_some() {
        eprintln!("bench: timing OIDN with oidnBenchmark ...");
        report.oidn_benchmark =
            lightspeed::bench::oidn::run(frames.w, frames.h, 16, report.threads)?;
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
    print!("{}", lightspeed::bench::bench_table(&report, oidn.as_ref()));
    if let Some(best) = report
        .rows
        .iter()
        .max_by(|x, y| x.frames_per_s.total_cmp(&y.frames_per_s))
    {
        println!(
            "\nfastest: {} {} at batch {}: {:.0} frames/s ({:.1} % of the fp32 peak{})",
            best.runtime,
            best.precision,
            best.batch,
            best.frames_per_s,
            best.pct_of_peak,
            best.note
                .split("; ")
                .find(|n| n.ends_with(" peak"))
                .map(|n| format!(", {n}"))
                .unwrap_or_default()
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
            report: &'a lightspeed::bench::BenchReport,
            oidn: Option<&'a lightspeed::bench::eval::OidnDoc>,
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
        lightspeed::bench::plot::fps_vs_batch(p, &report, &lines)?;
    }
    Ok(())
}
