//! `lightspeed bench` (speed: latency, frames/s, model size, GFLOP/s, % of peak, memory) and
//! `lightspeed eval` (quality: PSNR, SSIM, R against the 512-spp reference), across runtimes ×
//! precisions, with Intel Open Image Denoise rows from python_check/oidn_baseline.py.

pub mod eval;
pub mod oidn;
pub mod plot;
pub mod report;
pub mod timing;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Result;

use crate::cpu::Capabilities;
use crate::data::{Dataset, Split};
use crate::error::UsageError;
use crate::model::ModelConfig;
use crate::runtime::ComputePrecision;
use crate::runtime::{self, RuntimeKind};

/// This CPU's fp32 peak: `cores × GHz × f32 lanes per vector × 2 (FMA) × FMA units`.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct CpuPeak {
    pub model: String,
    pub cores: usize,
    pub ghz: f64,
    pub f32_lanes: usize,
    pub fma_units: usize,
    pub gflops: f64,
    pub formula: String,
    /// What a loop of independent FMAs at the detected vector width reaches on all cores
    /// (the clock under load and the FMA ports, measured), GFLOP/s.
    pub measured_fma_gflops: Option<f64>,
    /// The bf16 peak (GFLOP/s) and int8 peak (GOP/s) of the CPU's matrix units, when it has
    /// them, and how they were computed.
    #[serde(default)]
    pub bf16_gflops: Option<f64>,
    #[serde(default)]
    pub int8_gops: Option<f64>,
    #[serde(default)]
    pub low_precision_formula: String,
}

/// Operations per cycle per core of a unit, and the unit's name.
type LowUnit = Option<(f64, &'static str)>;

/// bf16 and int8 operations per cycle per core of the best unit in `flags` (/proc/cpuinfo):
/// AMX's TDPBF16PS multiplies 16×32 by 32×16 bf16 tiles (8,192 multiply-adds) every 16 cycles
/// = 1,024 FLOP/cycle, TDPBSSD 16×64 by 64×16 int8 = 2,048 OP/cycle (Intel's optimisation
/// manual, AMX chapter); without AMX, AVX512-BF16's VDPBF16PS does 16 lanes × 2 pairs × 2 per
/// FMA unit (64 FLOP/cycle each) and VNNI's VPDPBUSD 16 lanes × 4 × 2 (128 OP/cycle each).
fn low_precision_ops_per_cycle(cpu: &Capabilities, fma_units: usize) -> (LowUnit, LowUnit) {
    let has = |f: &str| cpu.has(f);
    let bf16 = if has("amx_bf16") {
        Some((1024.0, "AMX-BF16"))
    } else if has("avx512_bf16") {
        Some((64.0 * fma_units as f64, "AVX512-BF16"))
    } else {
        None
    };
    let int8 = if has("amx_int8") {
        Some((2048.0, "AMX-INT8"))
    } else if has("avx512_vnni") {
        Some((128.0 * fma_units as f64, "AVX512-VNNI"))
    } else if has("avx2") {
        // no dot-product instruction: VPMADDUBSW multiplies 32 u8×s8 pairs and adds them in
        // pairs (64 OP) per 256-bit vector; an upper bound, since widening the 16-bit sums to
        // 32 bits (VPMADDWD, VPADDD) takes issue slots of the same pipes
        Some((64.0 * fma_units as f64, "AVX2 VPMADDUBSW, no VNNI"))
    } else {
        None
    };
    (bf16, int8)
}

/// The clock (GHz) the measured FMA loop implies, where it is above the nominal `ghz` that gave
/// `formula_gflops`: the loop's GFLOP/s over the formula's FLOP per cycle.
fn loop_clock(ghz: f64, formula_gflops: f64, measured: Option<f64>) -> Option<f64> {
    let g = measured? / (formula_gflops / ghz);
    (g > ghz).then_some(g)
}

/// GFLOP/s of one core running independent 512-bit FMAs for about `secs` seconds.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn fma512_gflops(secs: f64) -> f64 {
    use std::arch::x86_64::*;
    // 16 independent chains: enough to cover FMA latency (4 cycles) on 2 ports
    let a = _mm512_set1_ps(0.999_999);
    let b = _mm512_set1_ps(1e-7);
    let mut acc = [_mm512_set1_ps(1.0); 16];
    let iters = 1_000_000usize;
    let t = Instant::now();
    let mut rounds = 0usize;
    while t.elapsed().as_secs_f64() < secs {
        for _ in 0..iters {
            for v in acc.iter_mut() {
                *v = _mm512_fmadd_ps(*v, a, b);
            }
        }
        rounds += 1;
    }
    let el = t.elapsed().as_secs_f64();
    let mut sink = 0.0f32;
    for v in acc {
        sink += _mm512_reduce_add_ps(v);
    }
    std::hint::black_box(sink);
    (rounds * iters * 16 * 16 * 2) as f64 / el / 1e9
}

/// GFLOP/s of one core running independent 256-bit FMAs for about `secs` seconds (AVX2 CPUs
/// such as AMD's Zen 3, whose two FMA pipes are 256 bits wide).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn fma256_gflops(secs: f64) -> f64 {
    use std::arch::x86_64::*;
    // 12 independent chains (AVX2 has 16 vector registers: 16 chains and the two constants
    // would spill; FMA latency 4 cycles × 2 pipes needs 8)
    let a = _mm256_set1_ps(0.999_999);
    let b = _mm256_set1_ps(1e-7);
    let mut acc = [_mm256_set1_ps(1.0); 12];
    let iters = 1_000_000usize;
    let t = Instant::now();
    let mut rounds = 0usize;
    while t.elapsed().as_secs_f64() < secs {
        for _ in 0..iters {
            for v in acc.iter_mut() {
                *v = _mm256_fmadd_ps(*v, a, b);
            }
        }
        rounds += 1;
    }
    let el = t.elapsed().as_secs_f64();
    let mut lanes = [0.0f32; 8];
    let mut sink = 0.0f32;
    for v in acc {
        _mm256_storeu_ps(lanes.as_mut_ptr(), v);
        sink += lanes.iter().sum::<f32>();
    }
    std::hint::black_box(sink);
    (rounds * iters * 12 * 8 * 2) as f64 / el / 1e9
}

/// All cores running [`fma512_gflops`] (or [`fma256_gflops`] on an AVX2 CPU without AVX-512)
/// at once; None without either.
pub fn measure_fma_peak(cores: usize) -> Option<f64> {
    #[cfg(target_arch = "x86_64")]
    {
        let wide = std::is_x86_feature_detected!("avx512f");
        let avx2 = std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
        if !(wide || avx2) {
            return None;
        }
        let per: Vec<f64> = std::thread::scope(|s| {
            let hs: Vec<_> = (0..cores)
                // SAFETY: AVX-512F, or AVX2 and FMA, presence checked above.
                .map(|_| {
                    s.spawn(move || unsafe {
                        if wide {
                            fma512_gflops(0.3)
                        } else {
                            fma256_gflops(0.3)
                        }
                    })
                })
                .collect();
            hs.into_iter().map(|h| h.join().unwrap_or(0.0)).collect()
        });
        Some(per.iter().sum())
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = cores;
        None
    }
}

/// Detect the SIMD width and core count; the clock is /proc/cpuinfo's "cpu MHz" unless
/// `ghz` is given. Two FMA units per core (true of the AVX-512 Xeons this was measured on;
/// pass --peak-gflops for another CPU). The peak is the larger of that formula and a measured
/// loop of independent FMAs on every core (which runs at the turbo clock).
pub fn cpu_peak(ghz: Option<f64>, override_gflops: Option<f64>) -> CpuPeak {
    let cpu = Capabilities::detect();
    let model = cpu.model.clone();
    let mhz = cpu.mhz.unwrap_or(2000.0);
    let ghz = ghz.unwrap_or(mhz / 1000.0);
    let cores = runtime::thread_count(0);
    #[cfg(target_arch = "x86_64")]
    let lanes = if std::is_x86_feature_detected!("avx512f") {
        16
    } else if std::is_x86_feature_detected!("avx2") {
        8
    } else {
        4
    };
    #[cfg(not(target_arch = "x86_64"))]
    let lanes = 4;
    let fma_units = 2;
    let formula_gflops = cores as f64 * ghz * lanes as f64 * 2.0 * fma_units as f64;
    let measured = if override_gflops.is_some() {
        None
    } else {
        measure_fma_peak(cores)
    };
    // the larger of the formula (nominal clock) and the measured FMA loop (turbo clock):
    // a percentage of the lower one would flatter
    let gflops = override_gflops.unwrap_or(formula_gflops.max(measured.unwrap_or(0.0)));
    let (bf16, int8) = low_precision_ops_per_cycle(cpu, fma_units);
    // The bf16 and int8 units run at the clock the FMA loop ran at, where that is above the
    // nominal one: on an AMD EPYC Zen 5 the loop read 575 GFLOP/s, 4.49 GHz against /proc's
    // 2.60, and at 2.60 GHz OpenVINO's bf16 rows read 88 % of the "peak".
    let (low_ghz, clock) = match loop_clock(ghz, formula_gflops, measured) {
        Some(g) => (g, " (the FMA loop's clock)"),
        None => (ghz, ""),
    };
    let mut low = vec![];
    for (what, unit) in [("bf16 GFLOP/s", bf16), ("int8 GOP/s", int8)] {
        if let Some((per, name)) = unit {
            low.push(format!(
                "{what}: {cores} cores × {low_ghz:.2} GHz{clock} × {per:.0} per cycle ({name}) = {:.0}",
                cores as f64 * low_ghz * per
            ));
        }
    }
    CpuPeak {
        bf16_gflops: bf16.map(|(per, _)| cores as f64 * low_ghz * per),
        int8_gops: int8.map(|(per, _)| cores as f64 * low_ghz * per),
        low_precision_formula: low.join("; "),
        model,
        cores,
        ghz,
        f32_lanes: lanes,
        fma_units,
        gflops,
        measured_fma_gflops: measured,
        formula: if override_gflops.is_some() {
            format!("{gflops:.0} GFLOP/s, given with --peak-gflops")
        } else {
            format!(
                "max({cores} cores × {ghz:.2} GHz × {lanes} f32 lanes × 2 (FMA) × {fma_units} FMA units = {formula_gflops:.0}, \
                 a {}-bit FMA loop on all cores = {:.0}) = {gflops:.0} GFLOP/s",
                lanes * 32,
                measured.unwrap_or(0.0)
            )
        },
    }
}

pub use crate::data::Frames;

/// Up to `limit` views (0 = all, spread evenly) of `split` of the dataset in `dir`, with
/// their references, assembled for `config`'s features ([`crate::data::load_frames`]).
pub fn load_frames(
    dir: &Path,
    split: Option<Split>,
    config: &ModelConfig,
    limit: usize,
) -> Result<Frames> {
    let ds = Dataset::open(dir)?;
    Ok(crate::data::load_frames(
        &ds,
        split,
        &config.features,
        limit,
        1,
    )?)
}

/// Peak resident memory of this process since the last [`reset_peak_rss`] (Linux), MiB.
pub fn peak_rss_mib() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let kb: f64 = s
        .lines()
        .find(|l| l.starts_with("VmHWM:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()?;
    Some(kb / 1024.0)
}

/// Reset the kernel's peak-RSS counter (writing 5 to /proc/self/clear_refs).
pub fn reset_peak_rss() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

/// One benchmark row.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct BenchRow {
    pub runtime: String,
    pub precision: String,
    /// The batch asked for.
    pub batch: usize,
    /// The batch measured (smaller when the time budget did not allow the full one).
    pub measured_batch: usize,
    pub runs: usize,
    pub latency_ms_median: f64,
    pub latency_ms_p5: f64,
    pub latency_ms_p95: f64,
    /// 1000 / latency_ms × batch.
    pub frames_per_s: f64,
    pub ms_per_frame: f64,
    pub model_bytes: usize,
    pub flops_per_frame: f64,
    pub gflops: f64,
    pub pct_of_peak: f64,
    pub peak_rss_mib: Option<f64>,
    /// Mean PSNR on the quality frames (dB, clamped sRGB, peak 1), and on how many.
    pub psnr_db: Option<f64>,
    pub psnr_frames: usize,
    pub note: String,
}

/// The bench report (`--json`).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct BenchReport {
    pub schema: String,
    pub model: String,
    pub width: usize,
    pub height: usize,
    pub threads: usize,
    pub cpu: CpuPeak,
    pub budget_s: f64,
    pub rows: Vec<BenchRow>,
    /// OIDN timed by oidnBenchmark in the same run (`--with-oidn`).
    #[serde(default)]
    pub oidn_benchmark: Vec<oidn::OidnSpeedRow>,
}

/// Frames from `frames` tiled to `n` (the input of one benchmark call; the examples that
/// time runtimes feed the same).
pub fn tiled(frames: &Frames, c: usize, n: usize) -> Vec<f32> {
    let per = c * frames.w * frames.h;
    let mut x = Vec::with_capacity(n * per);
    for i in 0..n {
        let k = i % frames.len();
        x.extend_from_slice(&frames.inputs[k * per..(k + 1) * per]);
    }
    x
}

/// What to benchmark.
pub struct BenchPlan {
    pub model: PathBuf,
    pub runtimes: Vec<RuntimeKind>,
    pub precisions: Vec<ComputePrecision>,
    pub batches: Vec<usize>,
    pub threads: usize,
    /// Seconds per runtime × precision × batch (warm-up included).
    pub budget: Duration,
    /// Minimum timed runs per combination (when the budget allows).
    pub min_runs: usize,
    pub cpu: CpuPeak,
}

/// Run the benchmark on `frames` (64×64 frames of the committed sample by default).
pub fn bench(plan: &BenchPlan, frames: &Frames) -> Result<BenchReport> {
    let (w, h) = (frames.w, frames.h);
    let total = plan.runtimes.len() * plan.precisions.len() * plan.batches.len();
    let pb = crate::progress_bar(total as u64, "benchmarking");
    let mut rows = vec![];
    let threads = runtime::thread_count(plan.threads);
    let budget = plan.budget.as_secs_f64();
    for &p in &plan.precisions {
        let model = runtime::load_model(&plan.model, Some(p.file_precision()))?;
        let cfg = model.meta.config.clone();
        let c = cfg.in_channels();
        let flops_frame = crate::model::flops_per_pixel(&cfg) * (w * h) as f64;
        // a recurrent model is timed on stills (the history its first frame gets: the noisy
        // rgb, a zero mask); its per-frame cost is the same along a path
        let widened;
        let frames = if cfg.recurrent {
            let per = cfg.features.channels() * w * h;
            widened = Frames {
                inputs: frames
                    .inputs
                    .chunks(per)
                    .flat_map(|f| crate::model::recurrent::widen(&cfg, f.to_vec(), w * h))
                    .collect(),
                ..frames.clone()
            };
            &widened
        } else {
            frames
        };
        for &rt in &plan.runtimes {
            pb.set_message(format!("{} {}", rt.name(), p.name()));
            if let Some(why) = runtime::unsupported(rt, p)? {
                pb.suspend(|| eprintln!("bench: {} {}: skipped ({why})", rt.name(), p.name()));
                pb.inc(plan.batches.len() as u64);
                continue;
            }
            reset_peak_rss();
            let den = runtime::open_as(&model, rt, threads, Some(p))?;
            // probe: one frame, twice (the first builds plans), for the per-frame cost
            let x1 = tiled(frames, c, 1);
            let per_frame = timing::probe(|| den.run(&x1, 1, h, w).map(drop))?;
            // quality on the frames the budget allows
            let qn = frames
                .len()
                .min(((budget / 2.0) / per_frame).floor().max(1.0) as usize);
            let y = den.run(&frames.inputs[..qn * c * w * h], qn, h, w)?;
            let views: Vec<&[f32]> = y.chunks(3 * w * h).collect();
            let psnr = crate::metrics::mean_psnr(&views, &frames.refs[..qn]);
            for &batch in &plan.batches {
                // a warm-up and one run of the measured batch must fit the budget
                let fit = ((budget / 2.0) / per_frame).floor() as usize;
                let mb = batch.min(fit.max(1));
                let x = tiled(frames, c, mb);
                let times: Vec<f64> = timing::repeat(plan.min_runs, budget * 0.25, budget, || {
                    den.run(&x, mb, h, w).map(drop)
                })?
                .into_iter()
                .map(|s| s * 1000.0)
                .collect();
                let med = timing::percentile(&times, 50.0);
                let fps = 1000.0 / med * mb as f64;
                let gflops = flops_frame * fps / 1e9;
                let mut note = String::new();
                if mb < batch {
                    note = format!("budget: measured at batch {mb}");
                }
                // a bf16 or int8 row's share of that precision's peak too (an int8 file's
                // convolutions run in int8 except the float ConvTranspose: the share counts
                // all of its operations against the int8 peak, as the fp32 column counts them
                // against the fp32 one)
                let low = match p {
                    ComputePrecision::Bf16 => plan.cpu.bf16_gflops.map(|v| (v, "bf16")),
                    ComputePrecision::Int8 => plan.cpu.int8_gops.map(|v| (v, "int8")),
                    _ => None,
                };
                if let Some((peak, what)) = low {
                    note = [
                        note,
                        format!("{:.1} % of the {what} peak", 100.0 * gflops / peak),
                    ]
                    .into_iter()
                    .filter(|s| !s.is_empty())
                    .collect::<Vec<_>>()
                    .join("; ");
                }
                if let Some(c) = runtime::caveat(rt, p) {
                    note = [note.as_str(), c]
                        .iter()
                        .filter(|s| !s.is_empty())
                        .copied()
                        .collect::<Vec<_>>()
                        .join("; ");
                }
                rows.push(BenchRow {
                    runtime: rt.name().into(),
                    precision: p.name().into(),
                    batch,
                    measured_batch: mb,
                    runs: times.len(),
                    latency_ms_median: med,
                    latency_ms_p5: timing::percentile(&times, 5.0),
                    latency_ms_p95: timing::percentile(&times, 95.0),
                    frames_per_s: fps,
                    ms_per_frame: med / mb as f64,
                    model_bytes: model.bytes.len(),
                    flops_per_frame: flops_frame,
                    gflops,
                    pct_of_peak: 100.0 * gflops / plan.cpu.gflops,
                    peak_rss_mib: peak_rss_mib(),
                    psnr_db: Some(psnr),
                    psnr_frames: qn,
                    note,
                });
                pb.inc(1);
            }
            drop(den);
        }
    }
    pb.finish_and_clear();
    Ok(BenchReport {
        schema: "lightspeed-bench-1".into(),
        model: plan.model.display().to_string(),
        width: w,
        height: h,
        threads,
        cpu: plan.cpu.clone(),
        budget_s: budget,
        rows,
        oidn_benchmark: vec![],
    })
}

/// OIDN rows from python_check/oidn_baseline.py's JSON.
pub fn read_oidn(path: &Path) -> Result<eval::OidnDoc> {
    let text = std::fs::read_to_string(path).map_err(|e| {
        UsageError(format!(
            "{}: cannot read the OIDN results: {e}",
            path.display()
        ))
    })?;
    let doc: eval::OidnDoc = serde_json::from_str(&text).map_err(|e| {
        UsageError(format!(
            "{}: not an oidn_baseline.py JSON file: {e}",
            path.display()
        ))
    })?;
    if doc.rows.is_empty() {
        return Err(UsageError(format!("{}: no OIDN rows", path.display())).into());
    }
    Ok(doc)
}

/// frames/s with 3 significant digits below 10 (a slow path is 0.2, not 0).
pub fn fmt_fps(v: f64) -> String {
    if v >= 10.0 {
        format!("{v:.0}")
    } else {
        format!("{v:.2}")
    }
}

/// The markdown table of a bench report (plus OIDN rows when given).
pub fn bench_table(r: &BenchReport, oidn: Option<&eval::OidnDoc>) -> String {
    let mut s = String::new();
    s += "| runtime | precision | batch | latency ms (median [p5, p95]) | ms/frame | frames/s | GFLOP/s | % peak | model bytes | peak RSS MiB | PSNR dB (frames) | note |\n";
    s += "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|\n";
    for x in &r.rows {
        s += &format!(
            "| {} | {} | {} | {:.2} [{:.2}, {:.2}] | {:.3} | {} | {:.1} | {:.1} | {} | {} | {} | {} |\n",
            x.runtime,
            x.precision,
            x.batch,
            x.latency_ms_median,
            x.latency_ms_p5,
            x.latency_ms_p95,
            x.ms_per_frame,
            fmt_fps(x.frames_per_s),
            x.gflops,
            x.pct_of_peak,
            x.model_bytes,
            x.peak_rss_mib.map(|m| format!("{m:.0}")).unwrap_or_else(|| "-".into()),
            x.psnr_db
                .map(|p| format!("{p:.3} ({})", x.psnr_frames))
                .unwrap_or_else(|| "-".into()),
            x.note
        );
    }
    s += &oidn::table_rows(&r.oidn_benchmark, r.threads);
    if let Some(o) = oidn {
        for x in &o.rows {
            s += &format!(
                "| {} | {} | 1 | {:.2} | {:.3} | {:.0} | - | - | - | - | {:.3} ({}) | from {} split, {} threads |\n",
                x.method, x.precision, x.ms_per_frame, x.ms_per_frame, x.frames_per_s, x.psnr_db, x.frames, o.split, o.threads
            );
        }
    }
    s
}

#[cfg(test)]
mod peaks {
    use super::{loop_clock, low_precision_ops_per_cycle};
    use crate::cpu::Capabilities;
    fn caps(flags: &str) -> Capabilities {
        Capabilities::from_cpuinfo(&format!("flags\t: {flags}\n"))
    }

    /// The bf16 / int8 peaks use the clock the FMA loop ran at when it is above the nominal one
    /// (an AMD EPYC Zen 5: 575 GFLOP/s measured against 332 at /proc's 2.60 GHz), never a lower one.
    #[test]
    fn low_precision_peaks_take_the_fma_loops_clock_when_higher() {
        let g = loop_clock(2.6, 332.8, Some(575.0)).unwrap();
        assert!((g - 4.492).abs() < 1e-3, "{g}");
        assert_eq!(loop_clock(2.6, 332.8, Some(300.0)), None);
        assert_eq!(loop_clock(2.6, 332.8, None), None);
    }

    /// The unit picked for each CPU's flags: AMX where present, then AVX-512, then AVX2 (an
    /// AMD EPYC of the Zen 3 kind has no bf16 unit and no VNNI).
    #[test]
    fn low_precision_units_follow_the_cpu_flags() {
        let spr = "fpu avx2 avx512f avx512_vnni avx512_bf16 amx_bf16 amx_tile amx_int8";
        let (b, i) = low_precision_ops_per_cycle(&caps(spr), 2);
        assert_eq!(b, Some((1024.0, "AMX-BF16")));
        assert_eq!(i, Some((2048.0, "AMX-INT8")));
        let (b, i) = low_precision_ops_per_cycle(&caps("avx2 avx512f avx512_vnni avx512_bf16"), 2);
        assert_eq!(b, Some((128.0, "AVX512-BF16")));
        assert_eq!(i, Some((256.0, "AVX512-VNNI")));
        let zen3 = "fpu sse4_2 avx f16c fma avx2 bmi2 vaes vpclmulqdq";
        let (b, i) = low_precision_ops_per_cycle(&caps(zen3), 2);
        assert_eq!(b, None);
        assert_eq!(i, Some((128.0, "AVX2 VPMADDUBSW, no VNNI")));
        assert_eq!(
            low_precision_ops_per_cycle(&caps("fpu sse2"), 2),
            (None, None)
        );
    }
}
