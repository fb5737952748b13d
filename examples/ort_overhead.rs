//! Where lightspeed's ort runtime spends time beyond ONNX Runtime itself, on the committed
//! sample and the shipped fp32 model: a raw `ort` session on the transformed input, the same
//! frames through `runtime::Denoiser`, and the transforms alone (the branch-free polynomials
//! against libm's `ln_1p` / `exp_m1`):
//! `cargo run --release --example ort_overhead [THREADS]`.

use std::path::Path;
use std::time::Instant;

use lightspeed::runtime::{self, RuntimeKind};

fn median_ms_per_frame(
    n: usize,
    reps: usize,
    mut f: impl FnMut() -> anyhow::Result<()>,
) -> anyhow::Result<f64> {
    for _ in 0..3 {
        f()?;
    }
    let mut ts = vec![];
    for _ in 0..reps {
        let t = Instant::now();
        f()?;
        ts.push(t.elapsed().as_secs_f64() * 1000.0 / n as f64);
    }
    ts.sort_by(f64::total_cmp);
    Ok(ts[ts.len() / 2])
}

fn main() -> anyhow::Result<()> {
    let threads = runtime::thread_count(
        std::env::args()
            .nth(1)
            .and_then(|s| s.parse().ok())
            .unwrap_or(0),
    );
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let model = runtime::load_model(&root.join("models/plaza-w16.onnx"), None)?;
    let cfg = model.meta.config.clone();
    let f = lightspeed::bench::load_frames(&root.join("samples/plaza48"), None, &cfg, 0)?;
    let (c, hw) = (cfg.in_channels(), f.w * f.h);
    let mut xg = f.inputs.clone();
    runtime::transform_input(&cfg, &mut xg, f.len(), hw);

    let (env, _) = runtime::ort::init()?;
    let mut session = ort::session::Session::builder(env)
        .map_err(|e| anyhow::anyhow!("{e}"))?
        .with_intra_threads(threads)
        .map_err(|e| anyhow::anyhow!("{e}"))?
        .commit_from_memory(&model.bytes)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let den = runtime::open(&model, RuntimeKind::Ort, threads)?;
    println!("threads {threads}; median ms per 64x64 frame");
    for n in [1usize, 8, 48] {
        let reps = (300 / n).max(5);
        let raw = median_ms_per_frame(n, reps, || {
            let t = ort::value::TensorRef::from_array_view(([n, c, f.h, f.w], &xg[..n * c * hw]))?;
            let out = session.run(ort::inputs!["input" => t])?;
            std::hint::black_box(out["output"].try_extract_tensor::<f32>()?.1[0]);
            Ok(())
        })?;
        let ours = median_ms_per_frame(n, reps, || {
            std::hint::black_box(den.run(&f.inputs[..n * c * hw], n, f.h, f.w)?);
            Ok(())
        })?;
        println!("batch {n:>2}: raw ort session {raw:.3}, lightspeed ort Denoiser {ours:.3}");
    }
    // the transforms alone, one frame's 3 radiance channels in and 3 out
    let rad: Vec<f32> = f.inputs[..3 * hw].to_vec();
    let fast = median_ms_per_frame(1, 200, || {
        let v: Vec<f32> = rad
            .iter()
            .map(|&x| lightspeed::model::fast_ln_1p(x))
            .collect();
        let y: Vec<f32> = v
            .iter()
            .map(|&x| lightspeed::model::fast_exp_m1_relu(x))
            .collect();
        std::hint::black_box(y);
        Ok(())
    })?;
    let libm = median_ms_per_frame(1, 200, || {
        let v: Vec<f32> = rad.iter().map(|&x| x.max(0.0).ln_1p()).collect();
        let y: Vec<f32> = v.iter().map(|&x| x.exp_m1().max(0.0)).collect();
        std::hint::black_box(y);
        Ok(())
    })?;
    println!("transforms of one frame (serial): polynomials {fast:.3}, libm {libm:.3}");
    Ok(())
}
