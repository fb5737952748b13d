//! A long fuzz campaign over the EXR reader (+ feature assembly) and the ONNX import (+ tract),
//! from the committed samples, models and `tests/fuzz_corpus/` (see `lightspeed::fuzz`):
//!
//!   cargo run --release --example fuzz -- [EXR_CASES [ONNX_CASES [SEED [SAVE_DIR]]]]
//!
//! defaults 20000 2000 1; crashing inputs go to SAVE_DIR (default: none). The address space is
//! capped at 4 GiB, so an allocation the size checks miss fails fast; a case running over
//! 60 s ends the campaign (a hang). Exit 0 only when no case panicked.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

fn files(dir: &Path, suffix: &str, max: usize) -> Vec<Vec<u8>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|d| d.filter_map(|e| e.ok().map(|e| e.path())).collect())
        .unwrap_or_default();
    v.retain(|p| p.to_string_lossy().ends_with(suffix));
    v.sort();
    v.truncate(max);
    v.iter().filter_map(|p| std::fs::read(p).ok()).collect()
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let arg = |i: usize, d: u64| args.get(i).and_then(|s| s.parse().ok()).unwrap_or(d);
    let (n_exr, n_onnx, seed) = (arg(0, 20_000) as usize, arg(1, 2_000) as usize, arg(2, 1));
    let save = args.get(3).map(PathBuf::from);
    if let Some(s) = &save {
        std::fs::create_dir_all(s).expect("create the save folder");
    }
    #[cfg(target_os = "linux")]
    // SAFETY: setrlimit only lowers this process's own address-space limit.
    unsafe {
        let lim = libc::rlimit {
            rlim_cur: 4 << 30,
            rlim_max: 4 << 30,
        };
        libc::setrlimit(libc::RLIMIT_AS, &lim);
    }
    // watchdog: a case that runs for a minute is a hang
    let started = Arc::new(AtomicU64::new(0));
    let t0 = Instant::now();
    {
        let started = started.clone();
        std::thread::spawn(move || loop {
            std::thread::sleep(Duration::from_secs(5));
            let s = started.load(Ordering::SeqCst);
            if s > 0 && t0.elapsed().as_secs().saturating_sub(s) > 60 {
                eprintln!("fuzz: a case ran for over 60 s (hang)");
                std::process::exit(3);
            }
        });
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut exr = files(&root.join("samples/plaza48"), ".exr", 6);
    exr.extend(files(&root.join("samples/random-test60"), ".exr", 4));
    exr.extend(files(&root.join("tests/fuzz_corpus"), ".exr", 100));
    let mut onnx = files(&root.join("models"), ".onnx", 4);
    onnx.extend(files(&root.join("tests/fuzz_corpus"), ".onnx", 100));
    let mut failed = false;
    for (name, corpus, n, target) in [
        (
            "EXR",
            &exr,
            n_exr,
            &lightspeed::fuzz::exr_target as &dyn Fn(&[u8]) -> bool,
        ),
        ("ONNX", &onnx, n_onnx, &lightspeed::fuzz::onnx_target),
    ] {
        let t = Instant::now();
        let tick = |input: &[u8]| {
            started.store(t0.elapsed().as_secs().max(1), Ordering::SeqCst);
            target(input)
        };
        let o = lightspeed::fuzz::campaign(corpus, n, seed, save.as_deref(), &tick);
        println!(
            "fuzz {name}: {} cases from {} corpus files in {:.0} s: {} read, {} refused with an error, {} panics",
            o.cases,
            corpus.len(),
            t.elapsed().as_secs_f64(),
            o.ok,
            o.errors,
            o.panics.len()
        );
        for (s, msg) in o.panics.iter().take(20) {
            println!("  case seed {s}: {msg}");
        }
        failed |= !o.panics.is_empty();
    }
    std::process::exit(if failed { 1 } else { 0 });
}
