//! Time the UNet's ops one by one (forward and backward): `cargo run --release --example op_time`.
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{ModuleT, VarBuilder, VarMap};
use lightspeed::model::{fastconv, max_pool2x2};

fn time(name: &str, f: &dyn Fn() -> candle_core::Result<Tensor>) {
    let _ = f().unwrap();
    let t0 = Instant::now();
    let n = 3;
    for _ in 0..n {
        let _ = f().unwrap();
    }
    println!(
        "{name:<40} {:>8.1} ms",
        t0.elapsed().as_secs_f64() * 1000.0 / n as f64
    );
}

fn main() {
    let dev = Device::Cpu;
    let x = Var::from_tensor(&Tensor::rand(0f32, 1f32, (32, 16, 64, 64), &dev).unwrap()).unwrap();
    let w = Var::from_tensor(&Tensor::rand(0f32, 0.1f32, (16, 16, 3, 3), &dev).unwrap()).unwrap();
    let xt = x.as_tensor().clone();
    let wt = w.as_tensor().clone();
    time("fast conv3x3 fwd", &|| fastconv::conv3x3(&xt, &wt));
    time("fast conv3x3 fwd+bwd", &|| {
        let y = fastconv::conv3x3(&xt, &wt)?;
        y.sum_all()?.backward()?;
        Ok(y)
    });
    time("candle conv2d fwd", &|| xt.conv2d(&wt, 1, 1, 1, 1));
    time("candle conv2d fwd+bwd", &|| {
        let y = xt.conv2d(&wt, 1, 1, 1, 1)?;
        y.sum_all()?.backward()?;
        Ok(y)
    });
    let cols = Tensor::rand(0f32, 1f32, (32, 144, 4096), &dev).unwrap();
    let wm = wt.reshape((16, 144)).unwrap();
    time("broadcast_matmul [16,144]x[32,144,4096]", &|| {
        wm.broadcast_matmul(&cols)
    });
    let cols2 = cols
        .permute((1, 0, 2))
        .unwrap()
        .contiguous()
        .unwrap()
        .reshape((144, 32 * 4096))
        .unwrap();
    time("matmul [16,144]x[144,131072]", &|| wm.matmul(&cols2));
    let vm = VarMap::new();
    let bn =
        candle_nn::batch_norm(16, 1e-5, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
    time("batchnorm train fwd", &|| bn.forward_t(&xt, true));
    time("batchnorm train fwd+bwd", &|| {
        let y = bn.forward_t(&xt, true)?;
        y.sum_all()?.backward()?;
        Ok(y)
    });
    time("relu fwd+bwd", &|| {
        let y = xt.relu()?;
        y.sum_all()?.backward()?;
        Ok(y)
    });
    time("maxpool reshape fwd+bwd", &|| {
        let y = max_pool2x2(&xt)?;
        y.sum_all()?.backward()?;
        Ok(y)
    });
    time("cat fwd+bwd", &|| {
        let y = Tensor::cat(&[&xt, &xt], 1)?;
        y.sum_all()?.backward()?;
        Ok(y)
    });
}
