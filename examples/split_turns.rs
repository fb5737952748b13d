//! The tract and ONNX Runtime runtimes on a pooled kernel head's graph cut at its logits (the
//! head run by lightspeed, `model::pooled_head`) against the file's own graph, timed in turns
//! in one process: `cargo run --release --example split_turns RUNTIME [MODEL] [BATCH]`
//! (`tract` or `ort`; defaults: the default tier's fp32 file, 32 frames of the committed
//! plaza sample). Prints ms per frame of each, the median of 20 interleaved rounds of 5 runs,
//! and the median per-round speed-up.

use std::path::Path;
use std::time::Instant;

use lightspeed::onnx::Layout;
use lightspeed::runtime::{self, ort::OrtDenoiser, tract::TractDenoiser, Denoiser, Prepared};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let arg = |i: usize| std::env::args().nth(i);
    let rt = arg(1).unwrap_or_else(|| "tract".into());
    let model_path = arg(2).map_or(
        root.join("models/rs-d3w16-k3s4-pooled-detail.onnx"),
        Into::into,
    );
    let n: usize = arg(3).and_then(|s| s.parse().ok()).unwrap_or(32);
    let model = runtime::load_model(&model_path, None)?;
    let cfg = model.meta.config.clone();
    let f = lightspeed::bench::load_frames(&root.join("samples/plaza48"), None, &cfg, 0)?;
    let x = lightspeed::bench::tiled(&f, cfg.in_channels(), n);
    let threads = runtime::thread_count(0);
    let make = |layout: Layout| -> anyhow::Result<Box<dyn Denoiser>> {
        Ok(match rt.as_str() {
            "ort" => Box::new(Prepared(OrtDenoiser::with_layout(&model, threads, layout)?)),
            "tract" => Box::new(Prepared(TractDenoiser::with_layout(
                &model, threads, layout,
            )?)),
            other => anyhow::bail!("runtime {other}: tract or ort"),
        })
    };
    let (file, split) = (make(Layout::Canonical)?, make(Layout::SplitHeadLogits)?);
    let (h, w) = (f.h, f.w);
    let (ya, yb) = (file.run(&x, n, h, w)?, split.run(&x, n, h, w)?);
    let diff = ya
        .iter()
        .zip(&yb)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    let (mut a, mut b, mut ratio) = (vec![], vec![], vec![]);
    for _ in 0..20 {
        let time = |den: &dyn Denoiser| -> anyhow::Result<f64> {
            let mut v = vec![];
            for _ in 0..5 {
                let t = Instant::now();
                den.run(&x, n, h, w)?;
                v.push(t.elapsed().as_secs_f64() * 1e3 / n as f64);
            }
            Ok(median(v))
        };
        let (ta, tb) = (time(file.as_ref())?, time(split.as_ref())?);
        a.push(ta);
        b.push(tb);
        ratio.push(ta / tb);
    }
    let (a, b) = (median(a), median(b));
    println!(
        "{rt} {} batch {n}, threads {threads}, max |Δ| {diff:.2e}: the file's graph {a:.4} ms/frame \
         ({:.0} frames/s), cut at the logits {b:.4} ({:.0} frames/s); speed-up, median per \
         round {:.3}",
        model_path.display(),
        1e3 / a,
        1e3 / b,
        median(ratio)
    );
    Ok(())
}
