//! OIDN's speed measured by OIDN's own C++ benchmark (`oidnBenchmark`, shipped in the PyPI
//! `pyoidn` wheel under `pyoidn/oidn/bin/`), run by `lightspeed bench --with-oidn` as a child
//! process in the same run as lightspeed's rows, on the same threads.
//!
//! Two ways to call OIDN on 64×64 frames: one frame per call (`RT.hdr_alb_nrm` at 64×64, the
//! way a renderer that denoises each frame as it finishes would), and the frames of a batch
//! tiled into one large image (16 × 16 frames = 1024×1024; per-frame time = image time / 256),
//! the way a user with many small frames would. OIDN's convolutions pad each tile's edges
//! into their neighbours, so tiling changes its output a little, never its speed.

use std::path::PathBuf;
use std::process::Command;

use anyhow::{Context, Result};

use crate::error::UsageError;

/// The one pip command that installs `oidnBenchmark`.
pub const INSTALL_HINT: &str = "python3 -m pip install pyoidn==2.5.1.0";

/// One OIDN timing.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct OidnSpeedRow {
    /// "fast" or "high".
    pub quality: String,
    /// The image OIDN denoised per call, and how many 64×64 frames it holds.
    pub image: String,
    pub frames_per_image: usize,
    pub runs: usize,
    pub ms_per_image: f64,
    pub ms_per_frame: f64,
    pub frames_per_s: f64,
}

/// Find `oidnBenchmark`: `LIGHTSPEED_OIDN_BENCHMARK`, else in Python's `pyoidn/oidn/bin`.
pub fn find_benchmark() -> Result<PathBuf, UsageError> {
    crate::runtime::wheel::find_wheel_library(&crate::runtime::wheel::WheelLibrary {
        runtime: "oidn",
        what: "OIDN's benchmark program (oidnBenchmark)",
        env_var: "LIGHTSPEED_OIDN_BENCHMARK",
        package: "pyoidn",
        subdir: "oidn/bin",
        prefix: "oidnBenchmark",
        install_hint: INSTALL_HINT,
    })
}

/// "RT.hdr_alb_nrm.64x64 ... 3.30574 msec/image (host 0.0098 msec/image)" → 3.30574.
fn parse_msec(stdout: &str) -> Option<f64> {
    stdout.lines().find_map(|l| {
        let (_, rest) = l.split_once(" ... ")?;
        rest.split_whitespace().next()?.parse().ok()
    })
}

/// Time OIDN on `w`×`h` frames: one frame per call and `tiles`×`tiles` frames per call, for
/// fast and high quality, `threads` threads.
pub fn run(w: usize, h: usize, tiles: usize, threads: usize) -> Result<Vec<OidnSpeedRow>> {
    let exe = find_benchmark()?;
    let mut rows = vec![];
    for quality in ["fast", "high"] {
        for (tw, th, frames) in [(w, h, 1), (w * tiles, h * tiles, tiles * tiles)] {
            // about 2 s of denoising per row at this machine's speed (64×64 fast ≈ 2–3 ms)
            let runs = (600 / frames).clamp(3, 600);
            let out = Command::new(&exe)
                .args(["-d", "cpu", "-r", r"RT\.hdr_alb_nrm\..*", "-s"])
                .arg(tw.to_string())
                .arg(th.to_string())
                .args(["-q", quality, "-n"])
                .arg(runs.to_string())
                .arg("--threads")
                .arg(threads.to_string())
                .output()
                .with_context(|| format!("running {}", exe.display()))?;
            let stdout = String::from_utf8_lossy(&out.stdout);
            anyhow::ensure!(
                out.status.success(),
                "{} failed ({}): {}{}",
                exe.display(),
                out.status,
                stdout.trim(),
                String::from_utf8_lossy(&out.stderr).trim()
            );
            let ms = parse_msec(&stdout).with_context(|| {
                format!(
                    "{}: no timing in its output: {}",
                    exe.display(),
                    stdout.trim()
                )
            })?;
            let per = ms / frames as f64;
            rows.push(OidnSpeedRow {
                quality: quality.into(),
                image: format!("{tw}x{th}"),
                frames_per_image: frames,
                runs,
                ms_per_image: ms,
                ms_per_frame: per,
                frames_per_s: 1000.0 / per,
            });
        }
    }
    Ok(rows)
}

/// The markdown rows of [`run`]'s timings, in the bench table's columns.
pub fn table_rows(rows: &[OidnSpeedRow], threads: usize) -> String {
    rows.iter()
        .map(|r| {
            let how = if r.frames_per_image == 1 {
                "one frame per call".to_string()
            } else {
                format!("{} frames tiled into one {} image", r.frames_per_image, r.image)
            };
            format!(
                "| OIDN 2.5 (oidnBenchmark) | {} | {} | {:.2} | {:.3} | {} | - | - | - | - | - | {how}, {threads} threads, {} runs |\n",
                r.quality,
                r.frames_per_image,
                r.ms_per_image,
                r.ms_per_frame,
                super::fmt_fps(r.frames_per_s),
                r.runs
            )
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_oidn_benchmark_output() {
        let s = "RT.hdr_alb_nrm.64x64 ... 3.30574 msec/image (host 0.00984827 msec/image)\n";
        assert_eq!(parse_msec(s), Some(3.30574));
        assert_eq!(parse_msec("Error: invalid data type\n"), None);
    }
}
