//! Several models (or one model at several precisions) through lightspeed's whole runtime path,
//! timed in turns in one process so that a shared machine's drift cancels — the steadier
//! comparison where `lightspeed bench` runs a minute apart disagree:
//! `cargo run --release --example model_turns MODEL.onnx@RUNTIME@PRECISION ...` (e.g.
//! `models/rs-d3w16-k3s4-pooled-detail.int8.onnx@openvino@int8 M.onnx@openvino@bf16`). 32
//! frames of the committed plaza sample per run; 20 rounds, each running every entry 5 times
//! in turn; prints each entry's median ms per frame and the median over rounds of the first
//! entry's time over its own (above 1: faster than the first). `ROUNDS` in the environment
//! changes the number of rounds.

use std::path::Path;
use std::time::Instant;

use clap::ValueEnum;

use lightspeed::runtime::{self, ComputePrecision, RuntimeKind};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let specs: Vec<String> = std::env::args().skip(1).collect();
    anyhow::ensure!(
        !specs.is_empty(),
        "usage: model_turns MODEL.onnx@RUNTIME@PRECISION ..."
    );
    let rounds: usize = std::env::var("ROUNDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(20);
    let (n, threads) = (32usize, runtime::thread_count(0));
    let mut entries = vec![];
    for spec in &specs {
        let parts: Vec<&str> = spec.rsplitn(3, '@').collect();
        anyhow::ensure!(parts.len() == 3, "{spec}: MODEL@RUNTIME@PRECISION");
        let (path, rt, prec) = (parts[2], parts[1], parts[0]);
        let rt = RuntimeKind::from_str(rt, true).map_err(|e| anyhow::anyhow!("{spec}: {e}"))?;
        let prec =
            ComputePrecision::from_str(prec, true).map_err(|e| anyhow::anyhow!("{spec}: {e}"))?;
        let model = runtime::load_model(Path::new(path), Some(prec.file_precision()))?;
        let cfg = model.meta.config.clone();
        let f = lightspeed::bench::load_frames(&root.join("samples/plaza48"), None, &cfg, 0)?;
        let x = lightspeed::bench::tiled(&f, cfg.in_channels(), n);
        let den = runtime::open_as(&model, rt, threads, Some(prec))?;
        den.run(&x, n, f.h, f.w)?; // plans
        entries.push((spec.clone(), den, x, f.h, f.w));
    }
    let mut times = vec![vec![]; entries.len()];
    let mut ratios = vec![vec![]; entries.len()];
    for _ in 0..rounds {
        let mut round = vec![];
        for (den, x, h, w) in entries.iter().map(|e| (&e.1, &e.2, e.3, e.4)) {
            let mut v = vec![];
            for _ in 0..5 {
                let t = Instant::now();
                den.run(x, n, h, w)?;
                v.push(t.elapsed().as_secs_f64() * 1e3 / n as f64);
            }
            round.push(median(v));
        }
        for (i, &t) in round.iter().enumerate() {
            times[i].push(t);
            ratios[i].push(round[0] / t);
        }
    }
    println!("{rounds} rounds in turns, batch {n}, {threads} threads:");
    for (i, e) in entries.iter().enumerate() {
        let t = median(times[i].clone());
        println!(
            "{}: {t:.4} ms/frame ({:.0} frames/s), speed-up over the first {:.3}",
            e.0,
            1e3 / t,
            median(ratios[i].clone())
        );
    }
    Ok(())
}
