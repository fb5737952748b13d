//! Time training steps of the default UNet with both kernel sets, side by side in one run:
//! `cargo run --release --example step_time -- [width] [batch] [steps] [fast|candle|both]`.
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use lightspeed::model::{self, Kernels, ModelConfig, Transform};
use lightspeed::train::{adam::Adam, loss};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let which = args.get(3).map(String::as_str).unwrap_or("both");
    let a: Vec<usize> = args
        .iter()
        .take(3)
        .map(|s| s.parse().expect("numbers"))
        .collect();
    let (width, batch, steps) = (
        *a.first().unwrap_or(&16),
        *a.get(1).unwrap_or(&32),
        *a.get(2).unwrap_or(&5),
    );
    let cfg = ModelConfig {
        depth: 1,
        width,
        features: "rgb,albedo,roughness,normal".parse().unwrap(),
        transform: Transform::Log1p,
        ..Default::default()
    };
    let dev = Device::Cpu;
    let x = Tensor::rand(0f32, 1f32, (batch, 12, 64, 64), &dev)?;
    let t = Tensor::rand(0f32, 1f32, (batch, 3, 64, 64), &dev)?;
    let l1 = loss::Objective::Phase1 {
        alpha: 1.0,
        ssim: 0.0,
    };
    let kernels = match which {
        "fast" => vec![Kernels::Fast],
        "candle" => vec![Kernels::Candle],
        _ => vec![Kernels::Fast, Kernels::Candle],
    };
    for k in kernels {
        let (mut net, vm) = model::build(&cfg, 0, DType::F32, &dev)?;
        net.kernels = k;
        let vars = lightspeed::train::adam::trainable_vars(&vm);
        let mut opt = Adam::new(vars, 1e-3)?;
        let mut times = vec![];
        let mut regions = 0;
        for _ in 0..steps + 1 {
            let (t0, r0) = (Instant::now(), lightspeed::kernels::parallel_regions());
            lightspeed::train::train_step(&net, &mut opt, &x, &t, l1, None)?;
            times.push(t0.elapsed().as_secs_f64());
            regions = lightspeed::kernels::parallel_regions() - r0;
        }
        times.remove(0);
        times.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let med = times[times.len() / 2];
        let flops = 3.0 * model::flops_per_pixel(&cfg) * (64 * 64 * batch) as f64;
        println!("{k:?}: width {width} batch {batch}: median step {med:.3} s, {:.1} img/s, {:.1} GFLOP/s (3x forward FLOPs), {regions} parallel regions per step", batch as f64 / med, flops / med / 1e9);
    }
    Ok(())
}
