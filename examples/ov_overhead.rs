//! Where the OpenVINO runtime's time goes around OpenVINO itself (the 12×-OIDN-fast speed target): ms per 64×64
//! frame at one batch of the committed sample, median of repeated runs, split into the input
//! transform (`prepare_input`), the engine call (`Network::forward`: copies into and out of
//! OpenVINO's tensors and the inference) and the output transform, against the whole
//! `Denoiser::run` (which applies the transforms in OpenVINO's copies: `Network::run_fused`). `cargo run --release --example ov_overhead [MODEL] [BATCH] [PRECISION]
//! [CHUNK] [layouts|whole]` (defaults: the plaza model, 32, bf16, the runtime's own chunk; a
//! fifth argument `layouts` also times the file's own graph against the one OpenVINO is given
//! by default, with the decoder Concat split away, see `onnx::Layout`; `whole` times the
//! whole graph without the decoder Concat, at the runtime's chunk for it, against the default,
//! which for a pooled kernel head ends at the logits and runs the head in lightspeed).

use std::path::Path;
use std::time::Instant;

use lightspeed::runtime::{self, openvino::OpenvinoDenoiser, ComputePrecision, Network};
use lightspeed::runtime::{Denoiser, Prepared};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let arg = |i: usize| std::env::args().nth(i);
    let model_path = arg(1).map_or(root.join("models/plaza-w16.onnx"), Into::into);
    let n: usize = arg(2).and_then(|s| s.parse().ok()).unwrap_or(32);
    let prec = match arg(3).as_deref() {
        Some("fp32") => ComputePrecision::Fp32,
        _ => ComputePrecision::Bf16,
    };
    let model = runtime::load_model(&model_path, None)?;
    let cfg = model.meta.config.clone();
    let f = lightspeed::bench::load_frames(&root.join("samples/plaza48"), None, &cfg, 0)?;
    let per = cfg.in_channels() * f.w * f.h;
    let x = lightspeed::bench::tiled(&f, cfg.in_channels(), n);
    let threads = runtime::thread_count(0);
    // one frame's transforms on this thread: the runtime's (AVX-512 where the CPU has it)
    // against the same loops compiled for the x86-64 baseline here
    {
        use lightspeed::model::{transform_in, transform_out_value};
        let hw = f.h * f.w;
        let frame0 = x[..per].to_vec();
        let mut buf = frame0.clone();
        let reps = 4000;
        let t_in = |fun: &mut dyn FnMut(&mut [f32])| {
            let mut buf2 = frame0.clone();
            let t = Instant::now();
            for _ in 0..reps {
                buf2.copy_from_slice(&frame0);
                fun(&mut buf2);
            }
            std::hint::black_box(&buf2);
            t.elapsed().as_secs_f64() * 1e3 / reps as f64
        };
        let rad = cfg.radiance_channels();
        let tr = cfg.transform;
        let base_in = t_in(&mut |b: &mut [f32]| {
            for &ch in &rad {
                for v in &mut b[ch * hw..(ch + 1) * hw] {
                    *v = transform_in(tr, *v, 0.0);
                }
            }
        });
        let rt_in = t_in(&mut |b: &mut [f32]| runtime::transform_input_frame(&cfg, b, hw));
        let y1 = vec![0.5f32; 3 * hw];
        let base_out = t_in(&mut |_| {
            buf[..3 * hw].copy_from_slice(&y1);
            for v in &mut buf[..3 * hw] {
                *v = transform_out_value(tr, *v, 0.0);
            }
        });
        let rt_out = t_in(&mut |_| {
            buf[..3 * hw].copy_from_slice(&y1);
            runtime::transform_output_frame(&cfg, &mut buf[..3 * hw], &frame0, hw);
        });
        println!(
            "one frame on one thread (copy included, ms): input transform baseline {base_in:.4} runtime {rt_in:.4}; output transform baseline {base_out:.4} runtime {rt_out:.4}"
        );
    }
    // the transforms alone, before OpenVINO's threads exist
    let (mut prep0, mut post0) = (vec![], vec![]);
    let y0 = vec![0.5f32; n * 3 * f.h * f.w];
    for _ in 0..60 {
        let t = Instant::now();
        let xi = runtime::prepare_input(&cfg, &x, n, f.h, f.w)?;
        prep0.push(t.elapsed().as_secs_f64() * 1e3 / n as f64);
        std::hint::black_box(&xi);
        let mut y = y0.clone();
        let t = Instant::now();
        runtime::transform_output(&cfg, &mut y, &x, f.h * f.w);
        post0.push(t.elapsed().as_secs_f64() * 1e3 / n as f64);
        std::hint::black_box(&y);
    }
    let mut ov = OpenvinoDenoiser::new(&model, threads, prec)?;
    if let Some(c) = arg(4).and_then(|s| s.parse().ok()) {
        ov.chunk = c;
    }
    let chunk = ov.chunk;
    let d = Prepared(ov);
    let (h, w) = (f.h, f.w);
    let reps = 60;
    let ms = |t: Instant| t.elapsed().as_secs_f64() * 1e3 / n as f64;
    d.run(&x, n, h, w)?; // plans
    let (mut full, mut prep, mut fwd, mut post) = (vec![], vec![], vec![], vec![]);
    for _ in 0..reps {
        let t = Instant::now();
        d.run(&x, n, h, w)?;
        full.push(ms(t));
        let t = Instant::now();
        let xi = runtime::prepare_input(&cfg, &x, n, h, w)?;
        prep.push(ms(t));
        let t = Instant::now();
        let mut y = d.0.forward(&xi, n, h, w)?;
        fwd.push(ms(t));
        let t = Instant::now();
        runtime::transform_output(&cfg, &mut y, &x, h * w);
        post.push(ms(t));
    }
    println!(
        "{} {} batch {n} chunk {chunk}, threads {threads}: ms per frame (median of {reps})",
        model_path.display(),
        prec.name()
    );
    let (full, prep, fwd, post) = (median(full), median(prep), median(fwd), median(post));
    println!(
        "run (fused) {full:.4} ({:.0} frames/s); unfused {:.4} ({:.0} frames/s) = prepare_input {prep:.4} + forward {fwd:.4} + transform_output {post:.4}",
        1e3 / full,
        prep + fwd + post,
        1e3 / (prep + fwd + post)
    );
    println!(
        "alone, before OpenVINO runs: prepare_input {:.4} transform_output {:.4}",
        median(prep0),
        median(post0)
    );
    // the graph OpenVINO reads: the file's own against the default (decoder Concat split
    // away, see `onnx::Layout`), whole `run`s of the batch in interleaved rounds so that
    // drift cancels
    let other = match arg(5).as_deref() {
        Some("layouts") => Some((lightspeed::onnx::Layout::Canonical, "the file's")),
        Some("whole") => Some((
            lightspeed::onnx::Layout::SplitSkipConcat,
            "the whole graph (no decoder Concat)",
        )),
        _ => None,
    };
    if let Some((layout, label)) = other {
        let canon = Prepared({
            let mut o = OpenvinoDenoiser::with_layout(&model, threads, prec, layout)?;
            // the file's graph at the same chunk; the whole graph at the runtime's own
            if layout == lightspeed::onnx::Layout::Canonical {
                o.chunk = chunk;
            }
            o
        });
        canon.run(&x, n, h, w)?;
        let (mut a, mut b, mut ratio) = (vec![], vec![], vec![]);
        for _ in 0..30 {
            let time = |den: &dyn Denoiser| -> anyhow::Result<f64> {
                let mut v = vec![];
                for _ in 0..7 {
                    let t = Instant::now();
                    den.run(&x, n, h, w)?;
                    v.push(ms(t));
                }
                Ok(median(v))
            };
            let (tc, ts) = (time(&canon)?, time(&d)?);
            a.push(tc);
            b.push(ts);
            ratio.push(tc / ts);
        }
        let (a, b) = (median(a), median(b));
        println!(
            "graph OpenVINO reads, 30 interleaved rounds of 7 runs: {label} {a:.4} ms/frame \
             ({:.0} frames/s), the default {b:.4} ({:.0} frames/s); speed-up, median per \
             round {:.3}",
            1e3 / a,
            1e3 / b,
            median(ratio)
        );
    }
    Ok(())
}
