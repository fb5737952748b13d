//! Each runtime (fp32, the shipped model) at batch 1 and 256 on 64×64 frames of the committed
//! sample: `cargo bench --bench runtimes`. `lightspeed bench` is the full table (precisions,
//! batches, GFLOP/s, memory, PSNR); this is the criterion view of the same calls.

use std::path::Path;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use lightspeed::runtime::{self, RuntimeKind};

fn runtimes(c: &mut Criterion) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let model = runtime::load_model(&root.join("models/plaza-w16.onnx"), None).unwrap();
    let frames =
        lightspeed::bench::load_frames(&root.join("samples/plaza48"), None, &model.meta.config, 0)
            .unwrap();
    let (w, h) = (frames.w, frames.h);
    let per = model.meta.config.in_channels() * w * h;
    let mut g = c.benchmark_group("denoise_64x64_fp32");
    g.sample_size(10);
    for rt in [RuntimeKind::Tract, RuntimeKind::Ort, RuntimeKind::Candle] {
        let den = match runtime::open(&model, rt, 0) {
            Ok(d) => d,
            Err(e) => {
                eprintln!("skipping {}: {e}", rt.name());
                continue;
            }
        };
        for batch in [1usize, 256] {
            let x: Vec<f32> = (0..batch)
                .flat_map(|i| {
                    let k = i % frames.len();
                    frames.inputs[k * per..(k + 1) * per].iter().copied()
                })
                .collect();
            g.throughput(Throughput::Elements(batch as u64));
            g.bench_with_input(BenchmarkId::new(rt.name(), batch), &x, |b, x| {
                b.iter(|| den.run(x, batch, h, w).unwrap())
            });
        }
    }
    g.finish();
}

criterion_group!(benches, runtimes);
criterion_main!(benches);
