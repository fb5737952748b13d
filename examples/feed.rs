//! How each runtime should be fed: ms per 64×64 frame of a model (fp32; default the plaza
//! model) for chunk sizes (frames per call into the engine), at batch 256 of the committed
//! sample: `cargo run --release --example feed [THREADS] [MODEL] [openvino]`. With `openvino`
//! last, only OpenVINO is measured (fp32 and bf16 compute). The chunk defaults in
//! src/runtime/ come from this measurement (README "Runtimes").

use std::path::Path;
use std::time::Instant;

use lightspeed::runtime::{
    self, candle::CandleDenoiser, openvino::OpenvinoDenoiser, ort::OrtDenoiser,
    tract::TractDenoiser, ComputePrecision,
};
use lightspeed::runtime::{Denoiser, Prepared};

fn main() -> anyhow::Result<()> {
    let threads: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    let threads = runtime::thread_count(threads);
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let model_path = std::env::args()
        .nth(2)
        .map_or(root.join("models/plaza-w16.onnx"), Into::into);
    let only_openvino = std::env::args().nth(3).as_deref() == Some("openvino");
    let model = runtime::load_model(&model_path, None)?;
    let f =
        lightspeed::bench::load_frames(&root.join("samples/plaza48"), None, &model.meta.config, 0)?;
    let per = model.meta.config.in_channels() * f.w * f.h;
    let n = 256;
    let x: Vec<f32> = (0..n)
        .flat_map(|i| {
            f.inputs[(i % f.len()) * per..(i % f.len() + 1) * per]
                .iter()
                .copied()
        })
        .collect();
    let time = |d: &dyn Denoiser| -> anyhow::Result<f64> {
        d.run(&x, n, f.h, f.w)?;
        let mut best = f64::MAX;
        for _ in 0..3 {
            let t = Instant::now();
            d.run(&x, n, f.h, f.w)?;
            best = best.min(t.elapsed().as_secs_f64() * 1000.0 / n as f64);
        }
        Ok(best)
    };
    println!(
        "{}: threads {threads}; ms per frame (best of 3) at batch {n}",
        model_path.display()
    );
    if only_openvino {
        for chunk in [1usize, 2, 4, 8, 16, 32, 64, 256] {
            let mut o = OpenvinoDenoiser::new(&model, threads, ComputePrecision::Fp32)?;
            o.chunk = chunk;
            let mut b = OpenvinoDenoiser::new(&model, threads, ComputePrecision::Bf16)?;
            b.chunk = chunk;
            println!(
                "chunk {chunk:>3}: openvino fp32 {:.3}  openvino bf16 {:.3}",
                time(&Prepared(o))?,
                time(&Prepared(b))?
            );
        }
        return Ok(());
    }
    for chunk in [1usize, 2, 4, 8, 16, 32, 64, 256] {
        let mut t = TractDenoiser::new(&model, threads)?;
        t.chunk = chunk;
        let mut tm = TractDenoiser::new(&model, threads)?;
        tm.chunk = chunk;
        tm.frame_parallel = false;
        let mut o = OrtDenoiser::new(&model, threads)?;
        o.chunk = chunk;
        let mut c = CandleDenoiser::new(&model, threads)?;
        c.chunk = chunk;
        let mut cs = CandleDenoiser::new(&model, threads)?;
        cs.chunk = chunk;
        cs.frame_parallel = false;
        println!(
            "chunk {chunk:>3}: tract frame-parallel {:.3}  tract multithread-mm {:.3}  ort {:.3}  candle frame-parallel {:.3}  candle serial {:.3}",
            time(&Prepared(t))?,
            time(&Prepared(tm))?,
            time(&Prepared(o))?,
            time(&Prepared(c))?,
            time(&Prepared(cs))?
        );
    }
    Ok(())
}
