//! Time the UNet's ops one by one (forward and backward) at base width `w` (default 16), batch
//! 32, 64×64: `cargo run --release --example op_time -- [w]`.
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use lightspeed::kernels;
use lightspeed::model::{self, max_pool2x2, ModelConfig, Transform};

/// Median and fastest of 9 calls after a warm-up one (the machine is shared: the fastest is
/// the steadier figure).
fn time(name: &str, f: &dyn Fn() -> candle_core::Result<Tensor>) {
    let _ = f().unwrap();
    let mut ms: Vec<f64> = (0..9)
        .map(|_| {
            let t0 = Instant::now();
            let _ = f().unwrap();
            t0.elapsed().as_secs_f64() * 1000.0
        })
        .collect();
    ms.sort_by(|a, b| a.total_cmp(b));
    println!("{name:<40} {:>8.1} ms (fastest {:.1})", ms[4], ms[0]);
}

fn main() {
    let dev = Device::Cpu;
    let c: usize = std::env::args()
        .nth(1)
        .map(|s| s.parse().expect("a width"))
        .unwrap_or(16);
    println!("width {c}, batch 32, 64x64, ms per call:");
    let x = Var::from_tensor(&Tensor::rand(0f32, 1f32, (32, c, 64, 64), &dev).unwrap()).unwrap();
    let w = Var::from_tensor(&Tensor::rand(0f32, 0.1f32, (c, c, 3, 3), &dev).unwrap()).unwrap();
    let xt = x.as_tensor().clone();
    let wt = w.as_tensor().clone();
    let g = Tensor::ones(c, DType::F32, &dev).unwrap();
    let b = Tensor::zeros(c, DType::F32, &dev).unwrap();
    time("fast conv3x3 fwd", &|| kernels::conv3x3(&xt, &wt));
    time("fast conv3x3 fwd+bwd", &|| {
        let y = kernels::conv3x3(&xt, &wt)?;
        y.sum_all()?.backward()?;
        Ok(y)
    });
    time("fused bn+relu fwd+bwd", &|| {
        let y = kernels::bn_relu_train(&xt, &g, &b, 1e-5)?.0;
        y.sum_all()?.backward()?;
        Ok(y)
    });
    time("maxpool 2x2 fwd+bwd", &|| {
        let y = max_pool2x2(&xt)?;
        y.sum_all()?.backward()?;
        Ok(y)
    });
    let x32 =
        Var::from_tensor(&Tensor::rand(0f32, 1f32, (32, 2 * c, 32, 32), &dev).unwrap()).unwrap();
    let x32t = x32.as_tensor().clone();
    let wup =
        Var::from_tensor(&Tensor::rand(0f32, 0.1f32, (2 * c, c, 2, 2), &dev).unwrap()).unwrap();
    let wupt = wup.as_tensor().clone();
    time("fast conv_transpose2x2 2w->w fwd+bwd", &|| {
        let y = kernels::conv_transpose2x2(&x32t, &wupt, Some(&b))?;
        y.sum_all()?.backward()?;
        Ok(y)
    });
    let wh = Var::from_tensor(&Tensor::rand(0f32, 0.1f32, (3, c, 1, 1), &dev).unwrap()).unwrap();
    let wht = wh.as_tensor().clone();
    let bh = Tensor::zeros(3, DType::F32, &dev).unwrap();
    time("fast conv1x1 w->3 fwd+bwd", &|| {
        let y = kernels::conv1x1(&xt, &wht, Some(&bh))?;
        y.sum_all()?.backward()?;
        Ok(y)
    });
    time("cat fwd+bwd", &|| {
        let y = Tensor::cat(&[&xt, &xt], 1)?;
        y.sum_all()?.backward()?;
        Ok(y)
    });
    time("sum_all fwd+bwd (baseline)", &|| {
        let y = xt.sum_all()?;
        y.backward()?;
        Ok(y)
    });
    // the UNet's 3×3 convolutions at this width (in → out channels, resolution)
    for (ci, co, r) in [
        (12, c, 64),
        (c, c, 64),
        (2 * c, c, 64),
        (c, 2 * c, 32),
        (2 * c, 2 * c, 32),
    ] {
        let x = Tensor::rand(0f32, 1f32, (32, ci, r, r), &dev).unwrap();
        let w = Tensor::rand(0f32, 0.1f32, (co, ci, 3, 3), &dev).unwrap();
        let dy = Tensor::rand(0f32, 1f32, (32, co, r, r), &dev).unwrap();
        time(&format!("conv3x3 {ci}->{co} {r}x{r} fwd"), &|| {
            kernels::conv3x3(&x, &w)
        });
        time(&format!("conv3x3 {ci}->{co} {r}x{r} weight grad"), &|| {
            kernels::conv3x3_weight_grad(&x, &dy)
        });
    }
    let cfg = ModelConfig {
        depth: 1,
        width: c,
        features: "rgb,albedo,roughness,normal".parse().unwrap(),
        transform: Transform::Log1p,
        ..Default::default()
    };
    let (net, _vm) = model::build(&cfg, 0, DType::F32, &dev).unwrap();
    let inp = Tensor::rand(0f32, 1f32, (32, 12, 64, 64), &dev).unwrap();
    time("unet fwd (train)", &|| net.forward_t(&inp, true));
    time("unet fwd+bwd", &|| {
        let y = net.forward_t(&inp, true)?;
        y.mean_all()?.backward()?;
        Ok(y)
    });
}
