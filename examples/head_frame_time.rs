//! Time of `pooled_head::pooled_frame` on one thread for one 64×64 frame of a model:
//! `cargo run --release --example head_frame_time [MODEL]`.
use std::path::Path;
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let path = std::env::args().nth(1).map_or(
        root.join("models/rs-d3w16-k3s4-pooled-detail.onnx"),
        Into::into,
    );
    let model = lightspeed::runtime::load_model(&path, None)?;
    let cfg = &model.meta.config;
    let (h, w) = (64usize, 64usize);
    let hw = h * w;
    let (k2, ns) = (cfg.kernel_size * cfg.kernel_size, cfg.kernel_scales);
    let mut seed = 1u32;
    let mut rnd = |n: usize| -> Vec<f32> {
        (0..n)
            .map(|_| {
                seed = seed.wrapping_mul(1664525).wrapping_add(1013904223);
                (seed >> 8) as f32 / (1u32 << 24) as f32
            })
            .collect()
    };
    let x = rnd(cfg.in_channels() * hw);
    let scales: Vec<Vec<f32>> = (0..ns).map(|s| rnd(k2 * (hw >> (2 * s)))).collect();
    let blend = rnd(ns * hw);
    let detail = rnd(hw);
    let logits = lightspeed::model::pooled_head::FrameLogits {
        scales: scales.iter().map(|v| v.as_slice()).collect(),
        blend: &blend,
        detail: cfg.albedo_detail.then_some(detail.as_slice()),
    };
    let mut out = vec![0f32; 3 * hw];
    let reps = 2000;
    for _ in 0..3 {
        let t = Instant::now();
        for _ in 0..reps {
            lightspeed::model::pooled_head::pooled_frame(cfg, &x, &logits, h, w, &mut out);
        }
        std::hint::black_box(&out);
        println!(
            "{}: pooled_frame {:.4} ms per frame, one thread",
            path.display(),
            t.elapsed().as_secs_f64() * 1e3 / reps as f64
        );
    }
    Ok(())
}
