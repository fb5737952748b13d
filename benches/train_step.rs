//! Training-step and forward benchmarks of the default 1-level UNet (12 input channels, 64×64),
//! with candle's built-in convolutions and with lightspeed's kernels:
//! `cargo bench --bench train_step` (or a filter, e.g. `-- width16`).
//!
//! Criterion reports time per step; images/s = batch / time. Width 64 with candle's built-in
//! ops takes ~12–20 s a step, so its group runs 10 samples only. The README's side-by-side
//! table (with PyTorch) comes from `python_check/train_side_by_side.sh`.

use candle_core::{DType, Device, Tensor};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use lightspeed::model::{self, Kernels, ModelConfig, Transform};
use lightspeed::train::{adam::Adam, loss};

fn config(width: usize) -> ModelConfig {
    ModelConfig {
        depth: 1,
        width,
        features: "rgb,albedo,roughness,normal".parse().unwrap(),
        transform: Transform::Log1p,
        ..Default::default()
    }
}

fn train_step(c: &mut Criterion) {
    let dev = Device::Cpu;
    let batch = 32;
    let x = Tensor::rand(0f32, 1f32, (batch, 12, 64, 64), &dev).unwrap();
    let t = Tensor::rand(0f32, 1f32, (batch, 3, 64, 64), &dev).unwrap();
    let mut g = c.benchmark_group("train_step_batch32");
    g.sample_size(10)
        .throughput(Throughput::Elements(batch as u64));
    for width in [16, 32, 64] {
        for k in [Kernels::Fast, Kernels::Candle] {
            let (mut net, vm) = model::build(&config(width), 0, DType::F32, &dev).unwrap();
            net.kernels = k;
            let vars = lightspeed::train::adam::trainable_vars(&vm);
            let mut opt = Adam::new(vars, 1e-3).unwrap();
            g.bench_function(
                BenchmarkId::new(format!("{k:?}"), format!("width{width}")),
                |b| {
                    b.iter(|| {
                        let l1 = loss::Objective::Phase1 {
                            alpha: 1.0,
                            ssim: 0.0,
                        };
                        lightspeed::train::train_step(&net, &mut opt, &x, &t, l1, None).unwrap()
                    })
                },
            );
        }
    }
    g.finish();
}

fn forward_batch256(c: &mut Criterion) {
    let dev = Device::Cpu;
    let batch = 256;
    let x = Tensor::rand(0f32, 1f32, (batch, 12, 64, 64), &dev).unwrap();
    let mut g = c.benchmark_group("forward_batch256");
    g.sample_size(10)
        .throughput(Throughput::Elements(batch as u64));
    for k in [Kernels::Fast, Kernels::Candle] {
        let (mut net, _vm) = model::build(&config(16), 0, DType::F32, &dev).unwrap();
        net.kernels = k;
        g.bench_function(BenchmarkId::new(format!("{k:?}"), "width16"), |b| {
            b.iter(|| net.forward_t(&x, false).unwrap())
        });
    }
    g.finish();
}

criterion_group!(benches, train_step, forward_batch256);
criterion_main!(benches);
