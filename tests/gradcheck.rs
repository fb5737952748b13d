//! Finite-difference gradient checks (f64) for every op the model and its losses use.
//! candle 0.11's `max_pool2d` backward returns 1/k² of the true gradient: the last test shows
//! that this check catches exactly that kind of bug.

use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{ModuleT, VarBuilder, VarMap};
use lightspeed::model::{self, max_pool2x2, ModelConfig, Transform};
use lightspeed::train::loss;
use rand::{Rng, SeedableRng};

fn rand_tensor(shape: &[usize], seed: u64, lo: f64, hi: f64) -> Tensor {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let v: Vec<f64> = (0..n).map(|_| rng.random_range(lo..hi)).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

/// Largest relative difference between the analytic gradient of `f` w.r.t. `x` and central
/// differences (step 1e-6), over all elements of `x`.
fn check(x: &Var, f: &dyn Fn(&Tensor) -> Result<Tensor>) -> f64 {
    let grads = f(x.as_tensor()).unwrap().backward().unwrap();
    let g = grads
        .get(x)
        .expect("gradient reaches x")
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap();
    let x0 = x
        .as_tensor()
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap();
    let shape = x.shape().clone();
    let eps = 1e-6;
    let mut worst: f64 = 0.0;
    for i in 0..x0.len() {
        let eval = |d: f64| {
            let mut v = x0.clone();
            v[i] += d;
            let t = Tensor::from_vec(v, shape.clone(), &Device::Cpu).unwrap();
            f(&t).unwrap().to_scalar::<f64>().unwrap()
        };
        let num = (eval(eps) - eval(-eps)) / (2.0 * eps);
        let err = (g[i] - num).abs() / (g[i].abs().max(num.abs()).max(1e-3));
        worst = worst.max(err);
    }
    worst
}

/// The 12-channel UNet of the training tests at base width 4.
fn unet_config(depth: usize) -> ModelConfig {
    ModelConfig {
        depth,
        width: 4,
        features: "rgb,albedo,roughness,normal".parse().unwrap(),
        transform: Transform::Log1p,
        ..Default::default()
    }
}

/// `rand_tensor` on [0, 1) as f32.
fn rand_f32(shape: &[usize], seed: u64) -> Tensor {
    rand_tensor(shape, seed, 0.0, 1.0)
        .to_dtype(DType::F32)
        .unwrap()
}

/// Weighted sum with fixed random weights, so that every output element matters differently.
fn wsum(y: &Tensor, seed: u64) -> Result<Tensor> {
    let w = rand_tensor(y.dims(), seed, -1.0, 1.0);
    (y * w)?.sum_all()
}

const TOL: f64 = 1e-4;

#[test]
fn conv3x3_input_and_weight() {
    let x = Var::from_tensor(&rand_tensor(&[2, 3, 6, 6], 1, -1.0, 1.0)).unwrap();
    let w = rand_tensor(&[4, 3, 3, 3], 2, -0.5, 0.5);
    assert!(check(&x, &|x| wsum(&x.conv2d(&w, 1, 1, 1, 1)?, 3)) < TOL);
    let wv = Var::from_tensor(&w).unwrap();
    let xt = x.as_tensor().clone();
    assert!(check(&wv, &|w| wsum(&xt.conv2d(w, 1, 1, 1, 1)?, 3)) < TOL);
}

#[test]
fn conv1x1_with_bias() {
    let x = Var::from_tensor(&rand_tensor(&[2, 4, 4, 4], 4, -1.0, 1.0)).unwrap();
    let w = rand_tensor(&[3, 4, 1, 1], 5, -0.5, 0.5);
    let b = Var::from_tensor(&rand_tensor(&[3], 6, -0.5, 0.5)).unwrap();
    let f = |x: &Tensor, b: &Tensor| {
        wsum(
            &x.conv2d(&w, 0, 1, 1, 1)?
                .broadcast_add(&b.reshape((1, 3, 1, 1))?)?,
            7,
        )
    };
    let bt = b.as_tensor().clone();
    assert!(check(&x, &|x| f(x, &bt)) < TOL);
    let xt = x.as_tensor().clone();
    assert!(check(&b, &|b| f(&xt, b)) < TOL);
}

#[test]
fn conv_transpose_2x2_stride2() {
    let x = Var::from_tensor(&rand_tensor(&[2, 4, 3, 3], 8, -1.0, 1.0)).unwrap();
    let w = rand_tensor(&[4, 2, 2, 2], 9, -0.5, 0.5);
    assert!(check(&x, &|x| wsum(&x.conv_transpose2d(&w, 0, 0, 2, 1)?, 10)) < TOL);
    let wv = Var::from_tensor(&w).unwrap();
    let xt = x.as_tensor().clone();
    assert!(check(&wv, &|w| wsum(&xt.conv_transpose2d(w, 0, 0, 2, 1)?, 10)) < TOL);
}

#[test]
fn batch_norm_train_mode() {
    let x = Var::from_tensor(&rand_tensor(&[3, 2, 3, 3], 11, -1.0, 2.0)).unwrap();
    let vm = VarMap::new();
    let bn = candle_nn::batch_norm(
        2,
        1e-5,
        VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu),
    )
    .unwrap();
    assert!(check(&x, &|x| wsum(&bn.forward_t(x, true)?, 12)) < TOL);
    // the shift's gradient is the upstream gradient summed over batch and pixels
    let bias = vm.data().lock().unwrap()["bias"].clone();
    let r = rand_tensor(&[3, 2, 3, 3], 12, -1.0, 1.0);
    let grads = (bn.forward_t(x.as_tensor(), true).unwrap() * &r)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let gb = grads.get(&bias).unwrap().to_vec1::<f64>().unwrap();
    let want = r.sum((0, 2, 3)).unwrap().to_vec1::<f64>().unwrap();
    for (a, b) in gb.iter().zip(&want) {
        assert!((a - b).abs() < 1e-9, "{gb:?} vs {want:?}");
    }
}

#[test]
fn relu_away_from_zero() {
    let mut v = rand_tensor(&[40], 14, 0.05, 1.0).to_vec1::<f64>().unwrap();
    for (i, x) in v.iter_mut().enumerate() {
        if i % 2 == 0 {
            *x = -*x;
        }
    }
    let x = Var::from_tensor(&Tensor::new(v, &Device::Cpu).unwrap()).unwrap();
    assert!(check(&x, &|x| wsum(&x.relu()?, 15)) < TOL);
}

#[test]
fn max_pool_reshape_formulation() {
    let x = Var::from_tensor(&rand_tensor(&[2, 2, 4, 6], 16, -1.0, 1.0)).unwrap();
    assert!(check(&x, &|x| wsum(&max_pool2x2(x)?, 17)) < TOL);
}

#[test]
fn concat_channels() {
    let a = Var::from_tensor(&rand_tensor(&[2, 2, 3, 3], 18, -1.0, 1.0)).unwrap();
    let b = rand_tensor(&[2, 3, 3, 3], 19, -1.0, 1.0);
    assert!(check(&a, &|a| wsum(&Tensor::cat(&[a, &b], 1)?, 20)) < TOL);
}

#[test]
fn losses_l1_l2_hfen_and_output_transform() {
    let t = rand_tensor(&[2, 3, 10, 10], 21, 0.0, 1.0);
    // keep |out - target| away from 0 for L1's kink
    let out = (t.clone() + rand_tensor(&[2, 3, 10, 10], 22, 0.1, 0.5)).unwrap();
    let o = Var::from_tensor(&out).unwrap();
    assert!(check(&o, &|o| loss::l1(o, &t)) < TOL);
    assert!(check(&o, &|o| loss::l2(o, &t)) < TOL);
    assert!(check(&o, &|o| loss::hfen(o, &t)) < TOL);
    assert!(check(&o, &|o| loss::phase1(o, &t, 0.3, 0.0)) < TOL);
    // 1 − SSIM needs 11×11 pixels: 0 for identical images, larger for a noisier copy, and
    // its gradient (alone and in the phase-1 sum) by finite differences
    let ts = rand_tensor(&[2, 3, 13, 12], 25, 0.0, 1.0);
    assert!(loss::scalar(&loss::dssim(&ts, &ts).unwrap()).unwrap().abs() < 1e-12);
    let noise = rand_tensor(&[2, 3, 13, 12], 26, -0.1, 0.1);
    let d1 = loss::scalar(&loss::dssim(&(&ts + &noise).unwrap(), &ts).unwrap()).unwrap();
    let d2 = loss::scalar(&loss::dssim(&(&ts + (&noise * 3.0).unwrap()).unwrap(), &ts).unwrap())
        .unwrap();
    assert!(0.0 < d1 && d1 < d2, "{d1} {d2}");
    let outs = (ts.clone() + rand_tensor(&[2, 3, 13, 12], 27, 0.1, 0.5)).unwrap();
    let os = Var::from_tensor(&outs).unwrap();
    assert!(check(&os, &|o| loss::dssim(o, &ts)) < TOL);
    assert!(check(&os, &|o| loss::phase1(o, &ts, 0.6, 0.8)) < TOL);
    // the inverse transforms, log1p and albedo demodulation (whose albedo comes from the
    // input batch x: features rgb, albedo)
    let x = rand_tensor(&[2, 6, 10, 10], 24, 0.0, 1.0);
    for transform in [Transform::Log1p, Transform::Demod] {
        let cfg = ModelConfig {
            depth: 1,
            width: 2,
            features: "rgb,albedo".parse().unwrap(),
            transform,
            ..Default::default()
        };
        assert!(
            check(&o, &|o| wsum(&model::transform_out(&cfg, o, &x)?, 23)) < TOL,
            "{transform:?}"
        );
    }
}

#[test]
fn whole_unet_depth2() {
    let cfg = ModelConfig {
        depth: 2,
        width: 2,
        features: "rgb,depth".parse().unwrap(),
        transform: Transform::Log1p,
        ..Default::default()
    };
    let (net, _vm) = model::build(&cfg, 3, DType::F64, &Device::Cpu).unwrap();
    let x = Var::from_tensor(&rand_tensor(&[2, 4, 4, 4], 24, 0.0, 1.0)).unwrap();
    assert!(check(&x, &|x| wsum(&net.forward_t(x, true)?, 25)) < 1e-3);
}

#[test]
fn check_catches_candles_max_pool2d_gradient() {
    let x = Var::from_tensor(&rand_tensor(&[1, 1, 4, 4], 26, -1.0, 1.0)).unwrap();
    let err = check(&x, &|x| wsum(&x.max_pool2d(2)?, 27));
    assert!(
        err > 0.5,
        "candle's max_pool2d gradient now passes ({err}): the known bug is fixed, switch back"
    );
}

// --- lightspeed's fast kernels: finite differences, and agreement with candle's reference ops

use lightspeed::kernels;

fn max_rel(a: &Tensor, b: &Tensor) -> f64 {
    let a = a
        .flatten_all()
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap()
        .to_vec1::<f64>()
        .unwrap();
    let b = b
        .flatten_all()
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap()
        .to_vec1::<f64>()
        .unwrap();
    let scale = b.iter().fold(0.0f64, |m, v| m.max(v.abs())).max(1e-12);
    a.iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs() / scale)
        .fold(0.0, f64::max)
}

#[test]
fn fast_conv3x3_gradcheck_and_matches_candle() {
    let x = Var::from_tensor(&rand_tensor(&[2, 3, 5, 6], 30, -1.0, 1.0)).unwrap();
    let w = Var::from_tensor(&rand_tensor(&[4, 3, 3, 3], 31, -0.5, 0.5)).unwrap();
    let (xt, wt) = (x.as_tensor().clone(), w.as_tensor().clone());
    assert!(check(&x, &|x| wsum(&kernels::conv3x3(x, &wt)?, 32)) < TOL);
    assert!(check(&w, &|w| wsum(&kernels::conv3x3(&xt, w)?, 32)) < TOL);
    // f32, a realistic size: forward and both gradients against candle's conv2d
    conv3x3_vs_candle([4, 12, 16, 16], 8, 33);
}

/// The stem's 2×2 stride-2 convolution (space-to-depth and lightspeed's 1×1 op): finite
/// differences for the input and the weight, and candle's strided `conv2d` in f64.
#[test]
fn fast_stem_conv_matches_candle() {
    let x = Var::from_tensor(&rand_tensor(&[2, 3, 4, 6], 41, -1.0, 1.0)).unwrap();
    let w = Var::from_tensor(&rand_tensor(&[5, 3, 2, 2], 42, -0.5, 0.5)).unwrap();
    let b = rand_tensor(&[5], 43, -0.5, 0.5);
    let (xt, wt) = (x.as_tensor().clone(), w.as_tensor().clone());
    assert!(
        check(&x, &|x| wsum(
            &kernels::conv2x2_stride2(x, &wt, Some(&b))?,
            44
        )) < TOL
    );
    assert!(
        check(&w, &|w| wsum(
            &kernels::conv2x2_stride2(&xt, w, Some(&b))?,
            44
        )) < TOL
    );
    let ours = kernels::conv2x2_stride2(&xt, &wt, Some(&b)).unwrap();
    let theirs = xt
        .conv2d(&wt, 0, 2, 1, 1)
        .unwrap()
        .broadcast_add(&b.reshape((1, 5, 1, 1)).unwrap())
        .unwrap();
    assert_eq!(ours.dims(), [2, 5, 2, 3]);
    assert!(max_rel(&ours, &theirs) < 1e-12);
}

#[test]
fn fast_conv_transpose_and_1x1_match_candle() {
    let x = Var::from_tensor(&rand_tensor(&[2, 4, 3, 5], 36, -1.0, 1.0)).unwrap();
    let w = Var::from_tensor(&rand_tensor(&[4, 3, 2, 2], 37, -0.5, 0.5)).unwrap();
    let b = rand_tensor(&[3], 38, -0.5, 0.5);
    let (xt, wt) = (x.as_tensor().clone(), w.as_tensor().clone());
    assert!(
        check(&x, &|x| wsum(
            &kernels::conv_transpose2x2(x, &wt, Some(&b))?,
            39
        )) < TOL
    );
    assert!(
        check(&w, &|w| wsum(
            &kernels::conv_transpose2x2(&xt, w, Some(&b))?,
            39
        )) < TOL
    );
    let ours = kernels::conv_transpose2x2(&xt, &wt, Some(&b)).unwrap();
    let theirs = xt
        .conv_transpose2d(&wt, 0, 0, 2, 1)
        .unwrap()
        .broadcast_add(&b.reshape((1, 3, 1, 1)).unwrap())
        .unwrap();
    assert!(max_rel(&ours, &theirs) < 1e-12);
    let w1 = rand_tensor(&[3, 4, 1, 1], 40, -0.5, 0.5);
    let ours = kernels::conv1x1(&xt, &w1, Some(&b)).unwrap();
    let theirs = xt
        .conv2d(&w1, 0, 1, 1, 1)
        .unwrap()
        .broadcast_add(&b.reshape((1, 3, 1, 1)).unwrap())
        .unwrap();
    assert!(max_rel(&ours, &theirs) < 1e-12);
}

#[test]
fn fused_bn_relu_gradcheck_and_matches_candle() {
    let x = Var::from_tensor(&rand_tensor(&[3, 2, 3, 4], 41, -1.0, 2.0)).unwrap();
    let g = Var::from_tensor(&rand_tensor(&[2], 42, 0.5, 1.5)).unwrap();
    let b = Var::from_tensor(&rand_tensor(&[2], 43, -0.2, 0.2)).unwrap();
    let (xt, gt, bt) = (
        x.as_tensor().clone(),
        g.as_tensor().clone(),
        b.as_tensor().clone(),
    );
    let f = |x: &Tensor, g: &Tensor, b: &Tensor| kernels::bn_relu_train(x, g, b, 1e-5).map(|r| r.0);
    assert!(check(&x, &|x| wsum(&f(x, &gt, &bt)?, 44)) < TOL);
    assert!(check(&g, &|g| wsum(&f(&xt, g, &bt)?, 44)) < TOL);
    assert!(check(&b, &|b| wsum(&f(&xt, &gt, b)?, 44)) < TOL);
    // against candle's batch norm + relu
    let vm = VarMap::new();
    let bn = candle_nn::batch_norm(
        2,
        1e-5,
        VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu),
    )
    .unwrap();
    let (ours, mean, var) = kernels::bn_relu_train(
        &xt,
        &Tensor::ones(2, DType::F64, &Device::Cpu).unwrap(),
        &Tensor::zeros(2, DType::F64, &Device::Cpu).unwrap(),
        1e-5,
    )
    .unwrap();
    let theirs = bn.forward_t(&xt, true).unwrap().relu().unwrap();
    assert!(max_rel(&ours, &theirs) < 1e-10);
    // candle's running mean after one update: 0.9·0 + 0.1·mean
    let rm = bn.running_mean().to_vec1::<f64>().unwrap();
    assert!((rm[0] - 0.1 * mean[0]).abs() < 1e-12 && var[0] > 0.0);
}

#[test]
fn unet_fast_kernels_match_candle_kernels() {
    let cfg = unet_config(2);
    let (mut net, vm) = model::build(&cfg, 5, DType::F32, &Device::Cpu).unwrap();
    let x = rand_f32(&[3, 12, 16, 16], 45);
    let vars: Vec<Var> = vm.all_vars();
    let run = |net: &model::UNet| {
        let y = net.forward_t(&x, true).unwrap();
        let g = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let grads: Vec<Tensor> = vars.iter().filter_map(|v| g.get(v).cloned()).collect();
        (y, grads)
    };
    let (y1, g1) = run(&net);
    net.kernels = model::Kernels::Candle;
    let (y2, g2) = run(&net);
    assert!(max_rel(&y1, &y2) < 1e-4, "{}", max_rel(&y1, &y2));
    assert_eq!(g1.len(), g2.len());
    for (a, b) in g1.iter().zip(&g2) {
        assert!(max_rel(a, b) < 1e-4, "gradient differs: {}", max_rel(a, b));
    }
}

/// conv3x3 vs candle's conv2d in forward and both gradients, f32, at a size where the kernel
/// splits each image into several bands of rows (the last one shorter).
fn conv3x3_vs_candle(shape: [usize; 4], co: usize, seed: u64) {
    let x = Var::from_tensor(
        &rand_tensor(&shape, seed, -1.0, 1.0)
            .to_dtype(DType::F32)
            .unwrap(),
    )
    .unwrap();
    let w = Var::from_tensor(
        &rand_tensor(&[co, shape[1], 3, 3], seed + 1, -0.3, 0.3)
            .to_dtype(DType::F32)
            .unwrap(),
    )
    .unwrap();
    let r = rand_tensor(&[shape[0], co, shape[2], shape[3]], seed + 2, -1.0, 1.0)
        .to_dtype(DType::F32)
        .unwrap();
    let ours = kernels::conv3x3(x.as_tensor(), w.as_tensor()).unwrap();
    let theirs = x.as_tensor().conv2d(w.as_tensor(), 1, 1, 1, 1).unwrap();
    assert!(max_rel(&ours, &theirs) < 1e-4);
    let g1 = (ours * &r).unwrap().sum_all().unwrap().backward().unwrap();
    let g2 = (theirs * &r)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    assert!(max_rel(g1.get(&x).unwrap(), g2.get(&x).unwrap()) < 1e-4);
    assert!(max_rel(g1.get(&w).unwrap(), g2.get(&w).unwrap()) < 1e-4);
}

#[test]
fn fast_conv3x3_many_row_bands_match_candle() {
    conv3x3_vs_candle([2, 8, 64, 64], 5, 50); // 14-row bands: 4 full, one of 8 rows
    conv3x3_vs_candle([1, 40, 33, 7], 3, 53); // one-row bands, odd sizes
}

#[test]
fn fast_conv3x3_of_a_concatenation() {
    // finite differences for both inputs and the weights (f64)
    let a = Var::from_tensor(&rand_tensor(&[2, 2, 5, 6], 60, -1.0, 1.0)).unwrap();
    let b = Var::from_tensor(&rand_tensor(&[2, 3, 5, 6], 61, -1.0, 1.0)).unwrap();
    let w = Var::from_tensor(&rand_tensor(&[4, 5, 3, 3], 62, -0.5, 0.5)).unwrap();
    let (at, bt, wt) = (
        a.as_tensor().clone(),
        b.as_tensor().clone(),
        w.as_tensor().clone(),
    );
    assert!(check(&a, &|a| wsum(&kernels::conv3x3_cat(a, &bt, &wt)?, 63)) < TOL);
    assert!(check(&b, &|b| wsum(&kernels::conv3x3_cat(&at, b, &wt)?, 63)) < TOL);
    assert!(check(&w, &|w| wsum(&kernels::conv3x3_cat(&at, &bt, w)?, 63)) < TOL);
    // the same numbers as candle's cat + conv2d, forward and every gradient
    let ours = kernels::conv3x3_cat(&at, &bt, &wt).unwrap();
    let cat = Tensor::cat(&[&at, &bt], 1).unwrap();
    let theirs = cat.conv2d(&wt, 1, 1, 1, 1).unwrap();
    assert!(max_rel(&ours, &theirs) < 1e-12);
    let g1 = wsum(&ours, 64).unwrap().backward().unwrap();
    let g2 = wsum(&theirs, 64).unwrap().backward().unwrap();
    for v in [&a, &b, &w] {
        assert!(max_rel(g1.get(v).unwrap(), g2.get(v).unwrap()) < 1e-10);
    }
}

/// One tape forward/backward of `cfg` (seeds `net_seed` for the weights, 46/47 for the batch)
/// against candle's autograd of `forward_t(x, true)`: output within `tol_y`, the same loss,
/// and every trainable parameter's gradient within `tol_g` (relative to its largest value).
fn check_tape_against_autograd(
    cfg: &ModelConfig,
    net_seed: u64,
    objective: lightspeed::train::loss::Objective,
    (tol_y, tol_g): (f64, f64),
) {
    use lightspeed::train::adam::trainable_vars;
    let x = rand_f32(&[3, cfg.in_channels(), 16, 16], 46);
    let t = rand_f32(&[3, 3, 16, 16], 47);
    let (net, vm) = model::build(cfg, net_seed, DType::F32, &Device::Cpu).unwrap();
    assert!(net.tape_supported(&x));
    let y1 = net.forward_t(&x, true).unwrap();
    let l1 = objective.loss(&y1, &t).unwrap();
    let g1 = l1.backward().unwrap();
    let (y2, tape) = net.forward_tape(&x).unwrap();
    let (l2, dy) = objective.value_and_grad(&y2, &t).unwrap();
    let g2 = net.backward_tape(tape, &dy).unwrap();
    assert!(max_rel(&y1, &y2) < tol_y, "{}", max_rel(&y1, &y2));
    let l1 = loss::scalar(&l1).unwrap();
    assert!((l1 - l2).abs() <= 1e-5 * l1.abs(), "loss {l1} vs {l2}");
    let vars = trainable_vars(&vm);
    assert_eq!(g2.len(), vars.len(), "one gradient per trainable parameter");
    for (name, var) in &vars {
        let want = g1.get(var).expect("autograd gradient");
        let (_, got) = g2
            .iter()
            .find(|(p, _)| p.id() == var.as_tensor().id())
            .unwrap_or_else(|| panic!("no tape gradient for {name}"));
        let err = max_rel(want, got);
        assert!(err < tol_g, "{cfg:?} {objective:?} {name}: {err}");
    }
}

/// The hand-written backward of `model::tape` against candle's autograd over the same fast
/// kernels: the same output, loss and gradient for every trainable parameter, at depths 1 to
/// 4, for each training objective (HFEN's and SSIM's parts run through candle's autograd in
/// both).
#[test]
fn tape_backward_matches_autograd() {
    use lightspeed::train::loss::Objective;
    for (depth, objective) in [
        (
            1,
            Objective::Phase1 {
                alpha: 1.0,
                ssim: 0.0,
            },
        ),
        (
            1,
            Objective::Phase1 {
                alpha: 1.0,
                ssim: 0.5,
            },
        ),
        (2, Objective::L2),
        (
            2,
            Objective::Phase1 {
                alpha: 0.4,
                ssim: 0.0,
            },
        ),
        (3, Objective::L2),
        (
            4,
            Objective::Phase1 {
                alpha: 0.7,
                ssim: 0.0,
            },
        ),
    ] {
        check_tape_against_autograd(&unet_config(depth), 6, objective, (1e-6, 1e-5));
    }
}

/// A tape step and an autograd step change the parameters and the batch-norm running
/// statistics alike.
#[test]
fn tape_train_step_matches_autograd_step() {
    use lightspeed::train::adam::{trainable_vars, Adam};
    use lightspeed::train::{loss::Objective, train_step};
    let cfg = unet_config(1);
    let x = rand_f32(&[4, 12, 8, 8], 48);
    let t = rand_f32(&[4, 3, 8, 8], 49);
    let run = |tape: bool| {
        let (mut net, vm) = model::build(&cfg, 7, DType::F32, &Device::Cpu).unwrap();
        if !tape {
            net.kernels = model::Kernels::Candle;
        }
        assert_eq!(net.tape_supported(&x), tape);
        let mut opt = Adam::new(trainable_vars(&vm), 1e-2).unwrap();
        for _ in 0..3 {
            train_step(&net, &mut opt, &x, &t, Objective::L2, None).unwrap();
        }
        let data = vm.data().lock().unwrap();
        let mut names: Vec<_> = data.keys().cloned().collect();
        names.sort();
        names
            .into_iter()
            .map(|k| (k.clone(), data[&k].as_tensor().clone()))
            .collect::<Vec<_>>()
    };
    for ((name, a), (_, b)) in run(true).iter().zip(&run(false)) {
        let err = max_rel(a, b);
        assert!(err < 1e-3, "{name} after 3 steps: {err}");
    }
}

/// The weight gradients are sums over the batch, computed in parallel: each image's partial
/// sum is added in image order, so repeated calls agree bit for bit whatever rayon's work
/// stealing does. (Summing per rayon piece did not: the pieces follow the stealing, and a
/// training run resumed from a checkpoint then differed from the uninterrupted one.)
#[test]
fn weight_gradients_are_bitwise_reproducible() {
    let grads = |x: &Tensor, dy: &Tensor, wup: &Var| -> Vec<Vec<f32>> {
        let dw3 = kernels::conv3x3_weight_grad(x, dy).unwrap();
        let y = kernels::conv_transpose2x2(x, wup.as_tensor(), None).unwrap();
        let r = rand_f32(y.dims(), 5);
        let g = (y * r).unwrap().sum_all().unwrap().backward().unwrap();
        let dwup = g.get(wup.as_tensor()).unwrap();
        [dw3, dwup.clone()]
            .iter()
            .map(|t| t.flatten_all().unwrap().to_vec1::<f32>().unwrap())
            .collect()
    };
    for (c, co) in [(12, 4), (16, 16)] {
        let x = rand_f32(&[8, c, 64, 64], 1);
        let dy = rand_f32(&[8, co, 64, 64], 2);
        let wup = Var::from_tensor(&rand_f32(&[c, co, 2, 2], 3)).unwrap();
        let first = grads(&x, &dy, &wup);
        for i in 0..8 {
            assert!(grads(&x, &dy, &wup) == first, "{c}→{co}: call {i} differs");
        }
    }
}

// --- the kernel-predicting head

use lightspeed::model::{kernel_head, Head};

fn kernel_cfg(transform: Transform, k: usize, dilation: usize, scales: usize) -> ModelConfig {
    ModelConfig {
        depth: 1,
        width: 4,
        features: "rgb,albedo,roughness,normal".parse().unwrap(),
        transform,
        head: Head::Kernel,
        kernel_size: k,
        kernel_dilation: dilation,
        kernel_scales: scales,
        ..Default::default()
    }
}

/// The reference head (candle ops) by finite differences in f64, for each transform and a
/// dilated kernel whose reach (4 px) exceeds the 5×6 frame, so the edge padding is exercised;
/// and two scales (the coarse taps reach 2 and 4 px).
#[test]
fn kernel_head_reference_gradcheck() {
    for (transform, k, dil, sc) in [
        (Transform::Log1p, 3, 1, 1),
        (Transform::Demod, 5, 2, 1),
        (Transform::None, 3, 2, 1),
        (Transform::Log1p, 3, 1, 2),
        (Transform::Demod, 3, 2, 2),
        (Transform::Log1p, 3, 1, 3),
        (Transform::None, 3, 1, 4),
    ] {
        let cfg = kernel_cfg(transform, k, dil, sc);
        let x = rand_tensor(&[2, 12, 5, 6], 70, 0.0, 1.5);
        let l = Var::from_tensor(&rand_tensor(&[2, sc * k * k, 5, 6], 71, -2.0, 2.0)).unwrap();
        let err = check(&l, &|l| wsum(&kernel_head::reference(&cfg, l, &x)?, 72));
        assert!(
            err < TOL,
            "{transform:?} k {k} dilation {dil} scales {sc}: {err}"
        );
    }
}

/// [`kernel_cfg`] with the pooled pyramid (depth `scales − 1` so that the frame halves enough).
fn pooled_cfg(transform: Transform, k: usize, dilation: usize, scales: usize) -> ModelConfig {
    ModelConfig {
        depth: (scales - 1).max(1),
        kernel_pyramid: lightspeed::model::Pyramid::Pooled,
        ..kernel_cfg(transform, k, dilation, scales)
    }
}

/// The pooled pyramid's reference head by finite differences (f64): 2, 3 and 4 scales, a
/// frame whose coarsest level is 1×1 or 2×1, kernels that reach past every level's edge.
#[test]
fn kernel_head_pooled_reference_gradcheck() {
    for (transform, k, dil, sc, h, w) in [
        (Transform::Log1p, 3, 1, 2, 4, 6),
        (Transform::Demod, 3, 2, 3, 8, 4),
        (Transform::None, 3, 1, 4, 8, 16),
    ] {
        let cfg = pooled_cfg(transform, k, dil, sc);
        cfg.validate().unwrap();
        let x = rand_tensor(&[2, 12, h, w], 90, 0.0, 1.5);
        let nl = sc * k * k + sc;
        let l = Var::from_tensor(&rand_tensor(&[2, nl, h, w], 91, -2.0, 2.0)).unwrap();
        let err = check(&l, &|l| wsum(&kernel_head::reference(&cfg, l, &x)?, 92));
        assert!(
            err < TOL,
            "{transform:?} k {k} dilation {dil} scales {sc}: {err}"
        );
    }
}

/// The pooled pyramid written out by hand: one-hot logits on scale 1's centre tap and its
/// blend logit return the frame's 2×2 means doubled back bilinearly (¾ / ¼ per axis, edge
/// pixels repeated) at every pixel, on both implementations; a constant frame comes back
/// unchanged whatever the logits.
#[test]
fn kernel_head_pooled_scale_is_the_pooled_frame_doubled_back() {
    let cfg = pooled_cfg(Transform::None, 3, 1, 2);
    let (n, h, w) = (1, 6, 8);
    let x = rand_f32(&[n, 12, h, w], 93);
    let nl = 2 * 9 + 2;
    let mut onehot = vec![-30.0f32; nl * h * w];
    onehot[13 * h * w..14 * h * w].fill(30.0); // scale 1's centre tap (9 + 4)
    onehot[19 * h * w..20 * h * w].fill(30.0); // blend: all on scale 1
    let l = Tensor::from_vec(onehot, (n, nl, h, w), &Device::Cpu).unwrap();
    let f = x.narrow(1, 0, 1).unwrap().flatten_all().unwrap();
    let f = f.to_vec1::<f32>().unwrap();
    let (ph, pw) = (h / 2, w / 2);
    let pooled = |r: isize, c: isize| {
        let (r, c) = (
            r.clamp(0, ph as isize - 1) as usize,
            c.clamp(0, pw as isize - 1) as usize,
        );
        0.25 * (f[2 * r * w + 2 * c]
            + f[2 * r * w + 2 * c + 1]
            + f[(2 * r + 1) * w + 2 * c]
            + f[(2 * r + 1) * w + 2 * c + 1])
    };
    // output pixel o reads pooled pixel o / 2 (¾) and its neighbour on o's side (¼)
    let side = |o: usize| -> (isize, isize) {
        let i = (o / 2) as isize;
        (i, if o.is_multiple_of(2) { i - 1 } else { i + 1 })
    };
    for y in [
        kernel_head::apply(&cfg, &l, &x).unwrap(),
        kernel_head::reference(&cfg, &l, &x).unwrap(),
    ] {
        let got = y.narrow(1, 0, 1).unwrap().flatten_all().unwrap();
        let got = got.to_vec1::<f32>().unwrap();
        for r in 0..h {
            for c in 0..w {
                let ((r0, r1), (c0, c1)) = (side(r), side(c));
                let want = 0.5625 * pooled(r0, c0)
                    + 0.1875 * (pooled(r0, c1) + pooled(r1, c0))
                    + 0.0625 * pooled(r1, c1);
                let g = got[r * w + c];
                assert!((g - want).abs() < 1e-5, "pixel ({r}, {c}): {g} vs {want}");
            }
        }
    }
    let rest = x.narrow(1, 3, 9).unwrap();
    let rgb = Tensor::full(0.3f32, (n, 3, h, w), &Device::Cpu).unwrap();
    let x = Tensor::cat(&[&rgb, &rest], 1).unwrap();
    let l = rand_f32(&[n, nl, h, w], 94).affine(10.0, -5.0).unwrap();
    let y = kernel_head::apply(&cfg, &l, &x).unwrap();
    assert!(max_rel(&y, &rgb) < 1e-5, "constant: {}", max_rel(&y, &rgb));
}

/// The fast head (plain f32 loops) against the reference: forward, and the logits' gradient
/// against the reference's autograd, at a training size.
#[test]
fn kernel_head_fast_matches_reference() {
    for cfg in [
        (Transform::Demod, 5, 1, 1),
        (Transform::Log1p, 3, 3, 1),
        (Transform::Log1p, 5, 1, 2),
        (Transform::Demod, 3, 2, 2),
        (Transform::Log1p, 5, 1, 3),
        (Transform::Demod, 3, 1, 4),
    ]
    .into_iter()
    .map(|(t, k, d, s)| kernel_cfg(t, k, d, s))
    .chain([
        pooled_cfg(Transform::Log1p, 5, 1, 2),
        pooled_cfg(Transform::Demod, 3, 2, 3),
        pooled_cfg(Transform::Log1p, 5, 1, 4),
    ]) {
        let (sc, nl) = (cfg.kernel_scales, cfg.head_channels());
        let (n, h, w) = (3, 16, 24);
        let x = rand_f32(&[n, 12, h, w], 73).affine(2.0, 0.0).unwrap();
        let l = Var::from_tensor(
            &rand_tensor(&[n, nl, h, w], 74, -3.0, 3.0)
                .to_dtype(DType::F32)
                .unwrap(),
        )
        .unwrap();
        let want = kernel_head::reference(&cfg, l.as_tensor(), &x).unwrap();
        let got = kernel_head::apply(&cfg, l.as_tensor(), &x).unwrap();
        let py = cfg.kernel_pyramid;
        assert!(
            max_rel(&got, &want) < 1e-5,
            "scales {sc} {py:?}: {}",
            max_rel(&got, &want)
        );
        let r = rand_f32(&[n, 3, h, w], 75);
        let g = (want * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let want_dl = g.get(&l).unwrap();
        let g = kernel_head::Geom::of(&cfg, n, h, w);
        let xv = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let lin = kernel_head::linear_rgb(&xv, 12, 0, &g);
        let lv = l
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let f = kernel_head::forward(&lv, &lin, &g);
        let rv = r.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let dl = kernel_head::backward(&rv, &lin, &f, &g);
        let dl = Tensor::from_vec(dl, (n, nl, h, w), &Device::Cpu).unwrap();
        assert!(
            max_rel(&dl, want_dl) < 1e-5,
            "scales {sc} {py:?}: {}",
            max_rel(&dl, want_dl)
        );
    }
}

/// The head is a weighted mean of the frame's own samples: a constant frame comes back
/// unchanged whatever the logits, and one-hot logits on the centre tap return the frame.
#[test]
fn kernel_head_averages_the_frame() {
    let cfg = kernel_cfg(Transform::Log1p, 5, 1, 1);
    let (n, h, w) = (1, 8, 8);
    let mut x = rand_f32(&[n, 12, h, w], 76);
    let rgb = Tensor::full(0.7f32, (n, 3, h, w), &Device::Cpu).unwrap();
    x = Tensor::cat(&[&rgb, &x.narrow(1, 3, 9).unwrap()], 1).unwrap();
    let l = rand_f32(&[n, 25, h, w], 77).affine(10.0, -5.0).unwrap();
    let y = kernel_head::apply(&cfg, &l, &x).unwrap();
    assert!(
        max_rel(&y, &rgb) < 1e-5,
        "constant frame: {}",
        max_rel(&y, &rgb)
    );
    let x = rand_f32(&[n, 12, h, w], 78);
    let mut onehot = vec![-30.0f32; 25 * h * w];
    onehot[12 * h * w..13 * h * w].fill(30.0);
    let l = Tensor::from_vec(onehot, (n, 25, h, w), &Device::Cpu).unwrap();
    let y = kernel_head::apply(&cfg, &l, &x).unwrap();
    let want = x.narrow(1, 0, 3).unwrap();
    assert!(
        max_rel(&y, &want) < 1e-5,
        "centre tap: {}",
        max_rel(&y, &want)
    );
}

/// The whole kernel-head UNet: the hand-written tape (fast head forward and backward) gives
/// the autograd gradients of the reference head, for demodulation.
#[test]
fn tape_backward_matches_autograd_with_a_kernel_head() {
    let objective = lightspeed::train::loss::Objective::Phase1 {
        alpha: 0.7,
        ssim: 0.0,
    };
    let cfg = kernel_cfg(Transform::Demod, 5, 1, 1);
    check_tape_against_autograd(&cfg, 8, objective, (1e-5, 1e-4));
    let cfg = kernel_cfg(Transform::Log1p, 3, 1, 2);
    check_tape_against_autograd(&cfg, 8, objective, (1e-5, 1e-4));
    // a width table (thin at full resolution, wider below, a narrow bottleneck) and the
    // four-scale pyramid
    let cfg = ModelConfig {
        depth: 2,
        width: 3,
        widths: vec![3, 7, 5],
        ..kernel_cfg(Transform::Log1p, 3, 1, 4)
    };
    cfg.validate().unwrap();
    check_tape_against_autograd(&cfg, 8, objective, (1e-5, 1e-4));
    // the pooled pyramid: three scales on a depth-2 trunk with a width table
    let cfg = ModelConfig {
        depth: 2,
        width: 3,
        widths: vec![3, 7, 5],
        kernel_pyramid: lightspeed::model::Pyramid::Pooled,
        ..kernel_cfg(Transform::Log1p, 3, 1, 3)
    };
    cfg.validate().unwrap();
    check_tape_against_autograd(&cfg, 8, objective, (1e-5, 1e-4));
}

/// The pyramid's third level: one-hot logits on scale 2's centre tap return the frame blurred
/// by the step-1 tent and then by the step-2 tent (taps 2 px apart, edge pixels repeated),
/// checked against that blur written out, at every pixel, on both implementations.
#[test]
fn kernel_head_pyramid_levels_are_a_trous_tents() {
    let cfg = kernel_cfg(Transform::None, 3, 1, 3);
    let (n, h, w) = (1, 7, 9);
    let x = rand_f32(&[n, 12, h, w], 82);
    let mut onehot = vec![-30.0f32; 27 * h * w];
    onehot[22 * h * w..23 * h * w].fill(30.0); // tap 18 + 4: scale 2's centre
    let l = Tensor::from_vec(onehot, (n, 27, h, w), &Device::Cpu).unwrap();
    let f = x.narrow(1, 0, 1).unwrap().flatten_all().unwrap();
    let f = f.to_vec1::<f32>().unwrap();
    let blur = |src: &[f32], step: isize| -> Vec<f32> {
        let at = |r: isize, c: isize| {
            src[(r.clamp(0, h as isize - 1) * w as isize + c.clamp(0, w as isize - 1)) as usize]
        };
        let t = [0.25f32, 0.5, 0.25];
        let mut out = vec![0.0; h * w];
        for r in 0..h as isize {
            for c in 0..w as isize {
                let mut v = 0.0;
                for a in 0..3isize {
                    for b in 0..3isize {
                        v += t[a as usize]
                            * t[b as usize]
                            * at(r + (a - 1) * step, c + (b - 1) * step);
                    }
                }
                out[(r * w as isize + c) as usize] = v;
            }
        }
        out
    };
    let want = blur(&blur(&f, 1), 2);
    for y in [
        kernel_head::apply(&cfg, &l, &x).unwrap(),
        kernel_head::reference(&cfg, &l, &x).unwrap(),
    ] {
        let got = y.narrow(1, 0, 1).unwrap().flatten_all().unwrap();
        let got = got.to_vec1::<f32>().unwrap();
        for (i, (g, e)) in got.iter().zip(&want).enumerate() {
            assert!((g - e).abs() < 1e-5, "pixel {i}: {g} vs {e}");
        }
    }
}

/// Two scales: a constant frame still comes back unchanged; one-hot logits on the coarse
/// scale's centre tap return the frame blurred by the 1-2-1 tent (checked at an interior
/// pixel and a corner, where the edge pixels repeat).
#[test]
fn kernel_head_coarse_scale_reads_the_tent_blurred_frame() {
    let cfg = kernel_cfg(Transform::None, 3, 1, 2);
    let (n, h, w) = (1, 6, 7);
    let rest = rand_f32(&[n, 9, h, w], 79);
    let rgb = Tensor::full(0.4f32, (n, 3, h, w), &Device::Cpu).unwrap();
    let x = Tensor::cat(&[&rgb, &rest], 1).unwrap();
    let l = rand_f32(&[n, 18, h, w], 80).affine(10.0, -5.0).unwrap();
    let y = kernel_head::apply(&cfg, &l, &x).unwrap();
    assert!(max_rel(&y, &rgb) < 1e-5, "constant: {}", max_rel(&y, &rgb));
    let x = Tensor::cat(&[&rand_f32(&[n, 3, h, w], 81), &rest], 1).unwrap();
    let mut onehot = vec![-30.0f32; 18 * h * w];
    onehot[13 * h * w..14 * h * w].fill(30.0); // tap 9 + 4: the coarse scale's centre
    let l = Tensor::from_vec(onehot, (n, 18, h, w), &Device::Cpu).unwrap();
    for y in [
        kernel_head::apply(&cfg, &l, &x).unwrap(),
        kernel_head::reference(&cfg, &l, &x).unwrap(),
    ] {
        let f = x.narrow(1, 0, 1).unwrap().flatten_all().unwrap();
        let f = f.to_vec1::<f32>().unwrap();
        let at = |r: usize, c: usize| f[r * w + c];
        let got = y.narrow(1, 0, 1).unwrap().flatten_all().unwrap();
        let got = got.to_vec1::<f32>().unwrap();
        // interior pixel (2, 3): Σ t_a t_b f(2 + a, 3 + b), t = (1/4, 1/2, 1/4)
        let t = [0.25f32, 0.5, 0.25];
        let mut want = 0.0;
        for a in 0..3 {
            for b in 0..3 {
                want += t[a] * t[b] * at(1 + a, 2 + b);
            }
        }
        assert!(
            (got[2 * w + 3] - want).abs() < 1e-5,
            "{} vs {want}",
            got[2 * w + 3]
        );
        // corner (0, 0): row −1 and column −1 repeat row 0 and column 0
        let rows = |r: usize| 0.75 * at(r, 0) + 0.25 * at(r, 1);
        let want = 0.75 * rows(0) + 0.25 * rows(1);
        assert!((got[0] - want).abs() < 1e-5, "corner {} vs {want}", got[0]);
    }
}

/// FLOPs per pixel counted from the ONNX graph alone: every Conv and ConvTranspose node's
/// weight initializer, at the resolution the graph has reached there (each MaxPool halves
/// it, each ConvTranspose doubles it; nodes are in evaluation order).
fn onnx_flops_per_pixel(bytes: &[u8]) -> f64 {
    use prost::Message;
    let m = tract_onnx::pb::ModelProto::decode(bytes).unwrap();
    let g = m.graph.unwrap();
    let dims = |name: &str| -> Vec<i64> {
        g.initializer
            .iter()
            .find(|t| t.name == name)
            .map(|t| t.dims.clone())
            .unwrap_or_else(|| panic!("no initializer {name}"))
    };
    let mut level = 0i32;
    let mut macs = 0.0;
    for n in &g.node {
        match n.op_type.as_str() {
            "MaxPool" => level += 1,
            // the kernel head's pyramid tents: fixed depthwise blurs, not network layers
            "Conv" if n.name.starts_with("kernel.tent") => {}
            "Conv" | "ConvTranspose" => {
                let strided = n
                    .attribute
                    .iter()
                    .any(|a| a.name == "strides" && a.ints == [2, 2]);
                match n.op_type.as_str() {
                    "ConvTranspose" => level -= 1,
                    // a stem: its output is at half the resolution
                    _ if strided => level += 1,
                    _ => {}
                }
                let d = dims(&n.input[1]);
                let area = 1.0 / 4f64.powi(level);
                macs += area * d.iter().product::<i64>() as f64
                    / if n.op_type == "ConvTranspose" {
                        4.0
                    } else {
                        1.0
                    };
            }
            _ => {}
        }
    }
    2.0 * macs
}

/// The layer table is the one description of the architecture: for depth 1, 2, 3 and 4 the
/// trainable UNet, its folded form, the exported ONNX graph run by tract, the training tape
/// and the FLOP count all agree — with the doubling widths and a direct or kernel head, with
/// a width table that is not the doubling one and a kernel head of `depth` scales, and with
/// the 2×2 stride-2 stem and transposed head in place of the full-resolution level.
#[test]
fn every_form_of_the_unet_agrees_at_depths_1_to_4() {
    use lightspeed::model::Head;
    use lightspeed::onnx::{Metadata, Precision};
    let (h, w) = (32, 32);
    for depth in 1..=4 {
        let table = ModelConfig {
            head: Head::Kernel,
            kernel_size: 3,
            kernel_scales: depth,
            width: 3,
            widths: (0..=depth).map(|i| [3, 6, 4, 9, 5][i]).collect(),
            ..unet_config(depth)
        };
        let plain = [Head::Direct, Head::Kernel].map(|head| ModelConfig {
            head,
            kernel_size: 3,
            ..unet_config(depth)
        });
        // the pooled pyramid: as many scales as the frame halves (depth + 1, at most 4)
        let pooled = ModelConfig {
            kernel_scales: (depth + 1).min(4),
            kernel_pyramid: lightspeed::model::Pyramid::Pooled,
            ..table.clone()
        };
        // and recurrent: four more inputs, one more logit, the blend after the head
        let recurrent = ModelConfig {
            recurrent: true,
            ..pooled.clone()
        };
        // and the albedo detail: one more logit, the albedo filtered beside the frame
        let detail = ModelConfig {
            albedo_detail: true,
            ..pooled.clone()
        };
        // and the stem: nothing at full resolution but the head's filter
        let stem = ModelConfig {
            stem: true,
            ..detail.clone()
        };
        let stem_direct = ModelConfig {
            stem: true,
            ..plain[0].clone()
        };
        for cfg in plain
            .into_iter()
            .chain([table, pooled, recurrent, detail, stem, stem_direct])
        {
            let head = cfg.head;
            cfg.validate().unwrap();
            let c = cfg.in_channels();
            let x = rand_f32(&[2, c, h, w], 50 + depth as u64);
            let (net, _vm) = model::build(&cfg, 8, DType::F32, &Device::Cpu).unwrap();
            // a training step's batch statistics move the running ones off their (0, 1) start,
            // so that folding has something to fold; the tape's output is the training one
            let y_train = net.forward_t(&x, true).unwrap();
            let (y_tape, _) = net.forward_tape(&x).unwrap();
            assert!(max_rel(&y_train, &y_tape) < 1e-5, "depth {depth} tape");
            let y = net.forward_t(&x, false).unwrap();
            let folded = net.fold().unwrap();
            let yf = folded.forward(&x).unwrap();
            assert!(
                max_rel(&y, &yf) < 1e-4,
                "depth {depth} folded: {}",
                max_rel(&y, &yf)
            );
            // ONNX, run by tract on the raw features: compare in linear radiance
            let meta = Metadata {
                config: cfg.clone(),
                precision: Precision::Fp32,
                training_data: String::new(),
                test_psnr_db: None,
                calibration: None,
            };
            let m = lightspeed::onnx::export(&folded, &meta).unwrap();
            let xv = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let mut raw = xv.clone();
            // the features above are already "transformed"; invert log1p on rgb so the runtime
            // sees raw radiance and applies the transform itself
            let hw = h * w;
            for f in 0..2 {
                for (ch, _) in cfg.transformed_channels() {
                    for v in &mut raw[(f * c + ch) * hw..(f * c + ch + 1) * hw] {
                        *v = v.exp_m1();
                    }
                }
            }
            let rt =
                lightspeed::runtime::open(&m, lightspeed::runtime::RuntimeKind::Tract, 1).unwrap();
            let got = rt.run(&raw, 2, h, w).unwrap();
            let want = model::transform_out(&cfg, &y, &x).unwrap();
            let got = Tensor::from_vec(got, (2, 3, h, w), &Device::Cpu).unwrap();
            let err = max_rel(&want, &got);
            assert!(err < 1e-3, "depth {depth} {head:?} ONNX on tract: {err}");
            // FLOPs: the table's count against the graph's own
            let table = model::flops_per_pixel(&cfg);
            // the graph has no Conv for the head's weighted sum (3 channels × its taps)
            let extra = if head == Head::Kernel {
                2.0 * kernel_head::macs_per_pixel(&cfg)
            } else {
                0.0
            };
            let graph = onnx_flops_per_pixel(&m.bytes) + extra;
            assert!(
                (table - graph).abs() < 1e-9 * table,
                "depth {depth} {head:?}: table {table} vs graph {graph}"
            );
        }
    }
}

// --- the recurrent model's blend

/// The blend of the head's output with the warped history (candle ops) by finite differences
/// in f64, with respect to the head's output and the blend logit, for a log-space and the
/// linear transform; the mask is fractional here so that every term is exercised.
#[test]
fn recurrent_blend_reference_gradcheck() {
    use lightspeed::model::recurrent;
    for transform in [Transform::Log1p, Transform::None, Transform::Demod] {
        let cfg = ModelConfig {
            recurrent: true,
            ..kernel_cfg(transform, 3, 1, 1)
        };
        let x = rand_tensor(&[2, cfg.in_channels(), 4, 5], 80, 0.0, 1.5);
        let y = Var::from_tensor(&rand_tensor(&[2, 3, 4, 5], 81, 0.0, 2.0)).unwrap();
        let l = Var::from_tensor(&rand_tensor(&[2, 1, 4, 5], 82, -2.0, 2.0)).unwrap();
        let lt = l.as_tensor().clone();
        let err = check(&y, &|y| {
            wsum(&recurrent::apply_tensor(&cfg, y, &lt, &x)?, 83)
        });
        assert!(err < TOL, "{transform:?} d/dy: {err}");
        let yt = y.as_tensor().clone();
        let err = check(&l, &|l| {
            wsum(&recurrent::apply_tensor(&cfg, &yt, l, &x)?, 84)
        });
        assert!(err < TOL, "{transform:?} d/dlogit: {err}");
    }
}

/// The blend never lets invalid history through: where the mask is 0 the output is the
/// head's, whatever the history and the logit; where it is 1 and the logit large, the
/// history's.
#[test]
fn recurrent_blend_follows_the_mask() {
    use lightspeed::model::recurrent;
    let cfg = ModelConfig {
        recurrent: true,
        ..kernel_cfg(Transform::Log1p, 3, 1, 1)
    };
    let (h, w) = (2, 3);
    let hw = h * w;
    let c = cfg.in_channels();
    let p0 = recurrent::prev_channel(&cfg);
    let mut x = vec![0.3f32; c * hw];
    for k in 0..3 * hw {
        x[p0 * hw + k] = 1.7; // the history (transformed)
    }
    for j in 0..hw {
        x[(p0 + 3) * hw + j] = if j % 2 == 0 { 0.0 } else { 1.0 };
    }
    let y = vec![0.4f32; 3 * hw];
    let logit = vec![30.0f32; hw];
    let (out, _) = recurrent::forward(&cfg, &y, &logit, &x, 1, hw);
    for ch in 0..3 {
        for j in 0..hw {
            let want = if j % 2 == 0 { 0.4 } else { 1.7 };
            assert!(
                (out[ch * hw + j] - want).abs() < 1e-5,
                "{j}: {}",
                out[ch * hw + j]
            );
        }
    }
}

/// The whole recurrent UNet: the hand-written tape (the blend's forward and backward after
/// the pooled head) gives candle's autograd gradients, for each transform.
#[test]
fn tape_backward_matches_autograd_with_the_recurrent_blend() {
    let objective = lightspeed::train::loss::Objective::Phase1 {
        alpha: 0.7,
        ssim: 0.0,
    };
    for transform in [Transform::Log1p, Transform::Demod] {
        let cfg = ModelConfig {
            depth: 2,
            width: 3,
            widths: vec![3, 7, 5],
            kernel_pyramid: lightspeed::model::Pyramid::Pooled,
            recurrent: true,
            ..kernel_cfg(transform, 3, 1, 3)
        };
        cfg.validate().unwrap();
        check_tape_against_autograd(&cfg, 8, objective, (1e-5, 1e-4));
    }
}

// --- the albedo detail

/// The albedo detail (candle ops) by finite differences in f64, with respect to the head's
/// output, the filtered albedo and the logit, for the log1p and the linear transform.
#[test]
fn albedo_detail_reference_gradcheck() {
    use lightspeed::model::detail;
    for transform in [Transform::Log1p, Transform::None] {
        let cfg = ModelConfig {
            albedo_detail: true,
            ..pooled_cfg(transform, 3, 1, 2)
        };
        cfg.validate().unwrap();
        let x = rand_tensor(&[2, cfg.in_channels(), 4, 5], 90, 0.0, 1.0);
        let y = Var::from_tensor(&rand_tensor(&[2, 3, 4, 5], 91, 0.0, 2.0)).unwrap();
        let t = Var::from_tensor(&rand_tensor(&[2, 3, 4, 5], 92, 0.05, 1.0)).unwrap();
        let l = Var::from_tensor(&rand_tensor(&[2, 1, 4, 5], 93, -2.0, 2.0)).unwrap();
        let (yt, tt, lt) = (
            y.as_tensor().clone(),
            t.as_tensor().clone(),
            l.as_tensor().clone(),
        );
        let err = check(&y, &|y| {
            wsum(&detail::apply_tensor(&cfg, y, &tt, &lt, &x)?, 94)
        });
        assert!(err < TOL, "{transform:?} d/dy: {err}");
        let err = check(&t, &|t| {
            wsum(&detail::apply_tensor(&cfg, &yt, t, &lt, &x)?, 95)
        });
        assert!(err < TOL, "{transform:?} d/dt: {err}");
        let err = check(&l, &|l| {
            wsum(&detail::apply_tensor(&cfg, &yt, &tt, l, &x)?, 96)
        });
        assert!(err < TOL, "{transform:?} d/dlogit: {err}");
    }
}

/// What the detail does: with the logit low the output is the head's; with it high, where
/// the filter averaged a two-colour albedo to its mean, the output follows the albedo pixel
/// by pixel (s · a / t).
#[test]
fn albedo_detail_puts_the_albedo_back() {
    use lightspeed::model::detail;
    let cfg = ModelConfig {
        albedo_detail: true,
        ..pooled_cfg(Transform::None, 3, 1, 2)
    };
    let (h, w) = (2, 3);
    let hw = h * w;
    let c = cfg.in_channels();
    let a0 = cfg.albedo_channel().unwrap();
    let mut x = vec![0.3f32; c * hw];
    for k in 0..3 * hw {
        x[a0 * hw + k] = if k % 2 == 0 { 0.2 } else { 0.8 };
    }
    let s = vec![0.5f32; 3 * hw];
    let t = vec![0.5f32; 3 * hw];
    let eps = detail::DETAIL_EPS;
    for (logit, follows) in [(-30.0f32, false), (30.0, true)] {
        let (out, _) = detail::forward(&cfg, &s, &t, &vec![logit; hw], &x, 1, hw);
        for k in 0..3 * hw {
            let a = x[a0 * hw + k];
            let want = if follows {
                0.5 * (a + eps) / (0.5 + eps)
            } else {
                0.5
            };
            assert!((out[k] - want).abs() < 1e-5, "{logit} {k}: {}", out[k]);
        }
    }
}

/// The whole albedo-detail UNet: the hand-written tape (the head's filter run on the frame
/// and on the albedo, the detail's forward and backward) gives candle's autograd gradients.
#[test]
fn tape_backward_matches_autograd_with_the_albedo_detail() {
    let objective = lightspeed::train::loss::Objective::Phase1 {
        alpha: 0.7,
        ssim: 0.0,
    };
    for transform in [Transform::Log1p, Transform::None] {
        let cfg = ModelConfig {
            depth: 2,
            width: 3,
            widths: vec![3, 7, 5],
            kernel_pyramid: lightspeed::model::Pyramid::Pooled,
            albedo_detail: true,
            ..kernel_cfg(transform, 3, 1, 3)
        };
        cfg.validate().unwrap();
        check_tape_against_autograd(&cfg, 9, objective, (1e-5, 1e-4));
    }
}

/// A stem model (2×2 stride-2 stem, transposed head, the pooled pyramid and the albedo
/// detail): the tape's stem and head gradients, and every other one, are autograd's, at
/// depth 1 (the stem straight into the bottleneck) and 2.
#[test]
fn tape_backward_matches_autograd_with_the_stem() {
    let objective = lightspeed::train::loss::Objective::Phase1 {
        alpha: 0.7,
        ssim: 0.0,
    };
    for (depth, widths) in [(1, vec![4, 6]), (2, vec![4, 7, 5])] {
        let cfg = ModelConfig {
            depth,
            width: 4,
            widths,
            kernel_pyramid: lightspeed::model::Pyramid::Pooled,
            albedo_detail: true,
            stem: true,
            ..kernel_cfg(Transform::Log1p, 3, 1, 2)
        };
        cfg.validate().unwrap();
        check_tape_against_autograd(&cfg, 9, objective, (1e-5, 1e-4));
    }
}

// --- the pooled head at inference

/// `pooled_head::pooled_frame` (the OpenVINO runtime's head, from per-scale logits already at
/// their resolution) against the training forms on full-resolution logits (candle's ops:
/// the head, and for a detail model the albedo detail after it), frame by frame: 3×3 and
/// 5×5 kernels, dilation 2, two to four scales, with and without the detail, each transform;
/// a frame whose rows are wider than the head's 32-pixel blocks and one whose coarsest level
/// is 2×2.
#[test]
fn pooled_frame_equals_the_training_forms() {
    use lightspeed::model::detail;
    for (transform, k, dil, sc, with_detail, h, w) in [
        (Transform::Log1p, 3, 1, 4, true, 16, 72),
        (Transform::Log1p, 5, 1, 3, false, 8, 40),
        (Transform::None, 3, 2, 2, true, 4, 6),
        (Transform::Demod, 3, 1, 4, false, 16, 16),
    ] {
        let cfg = ModelConfig {
            albedo_detail: with_detail,
            ..pooled_cfg(transform, k, dil, sc)
        };
        cfg.validate().unwrap();
        let n = 2;
        let (k2, hw, c) = (k * k, h * w, cfg.in_channels());
        let x = rand_f32(&[n, c, h, w], 97);
        let nl = sc * k2 + sc + usize::from(with_detail);
        let all = rand_tensor(&[n, nl, h, w], 98, -3.0, 3.0)
            .to_dtype(DType::F32)
            .unwrap();
        let want = if with_detail {
            detail::head_then_detail(&cfg, &all, &x, true, |l| {
                kernel_head::reference(&cfg, l, &x)
            })
        } else {
            kernel_head::reference(&cfg, &all, &x)
        }
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
        let xv = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let lv = all.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        // a plane `p` of frame `i` average-pooled `times` times
        let pooled = |i: usize, p: usize, times: usize| -> Vec<f32> {
            let mut v = lv[(i * nl + p) * hw..(i * nl + p + 1) * hw].to_vec();
            for t in 0..times {
                v = kernel_head::pool2(&v, h >> t, w >> t);
            }
            v
        };
        for i in 0..n {
            let scales: Vec<Vec<f32>> = (0..sc)
                .map(|s| (0..k2).flat_map(|j| pooled(i, s * k2 + j, s)).collect())
                .collect();
            let blend: Vec<f32> = (0..sc).flat_map(|j| pooled(i, sc * k2 + j, 0)).collect();
            let logit = with_detail.then(|| pooled(i, sc * k2 + sc, 0));
            let logits = lightspeed::model::pooled_head::FrameLogits {
                scales: scales.iter().map(|v| v.as_slice()).collect(),
                blend: &blend,
                detail: logit.as_deref(),
            };
            let mut out = vec![0.0f32; 3 * hw];
            let xi = &xv[i * c * hw..(i + 1) * c * hw];
            lightspeed::model::pooled_head::pooled_frame(&cfg, xi, &logits, h, w, &mut out);
            let exp = &want[i * 3 * hw..(i + 1) * 3 * hw];
            let err = out
                .iter()
                .zip(exp)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(
                err < 2e-5,
                "{transform:?} k {k} dilation {dil} scales {sc} detail {with_detail}: {err}"
            );
        }
        // the batch form, as a runtime calls it: each output holds the n frames' planes
        let mut outputs: Vec<Vec<f32>> = vec![vec![]; sc + 1 + usize::from(with_detail)];
        for i in 0..n {
            for (s, o) in outputs.iter_mut().enumerate().take(sc) {
                o.extend((0..k2).flat_map(|j| pooled(i, s * k2 + j, s)));
            }
            outputs[sc].extend((0..sc).flat_map(|j| pooled(i, sc * k2 + j, 0)));
            if with_detail {
                outputs[sc + 1].extend(pooled(i, sc * k2 + sc, 0));
            }
        }
        // planes of 16 channels or more (the 5x5 kernels' scales) come in NHWC
        use lightspeed::model::pooled_head::{logit_planes, PlaneOrder};
        let nhwc = |v: &[f32], c: usize, lhw: usize| -> Vec<f32> {
            let t = Tensor::from_vec(v.to_vec(), (n, c, lhw), &Device::Cpu).unwrap();
            let t = t.permute((0, 2, 1)).unwrap().contiguous().unwrap();
            t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        };
        let ordered = |cfg: &ModelConfig, planes: &[Vec<f32>]| -> Vec<Vec<f32>> {
            let orders = logit_planes(cfg, h, w);
            assert_eq!(orders.len(), planes.len());
            planes
                .iter()
                .zip(orders)
                .map(|(v, (c, lhw, order))| match order {
                    PlaneOrder::Nhwc => nhwc(v, c, lhw),
                    _ => v.clone(),
                })
                .collect()
        };
        let in_order = ordered(&cfg, &outputs);
        assert_eq!(
            in_order != outputs,
            k2 >= 16,
            "k {k}: NHWC planes exactly where there are 16 channels or more"
        );
        let views: Vec<&[f32]> = in_order.iter().map(|v| v.as_slice()).collect();
        let mut out = vec![0.0f32; n * 3 * hw];
        use lightspeed::model::pooled_head::pooled_batch;
        pooled_batch(&cfg, "test", &views, &xv, n, h, w, &mut out).unwrap();
        let err = out
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(err < 2e-5, "batch of {n}, {transform:?} k {k}: {err}");
        // an output of the wrong size, or one missing, is an error, not a panic
        let mut short = views.clone();
        short[0] = &short[0][1..];
        let e = pooled_batch(&cfg, "test", &short, &xv, n, h, w, &mut out).unwrap_err();
        assert!(e.to_string().contains("logits have"), "{e}");
        let e = pooled_batch(&cfg, "test", &views[1..], &xv, n, h, w, &mut out).unwrap_err();
        assert!(e.to_string().contains("outputs"), "{e}");
        // a stem model's graph gives its full-resolution logits (scale 0's, the blend's, the
        // detail's) in sub-pixel order, 4x the channels at half the resolution, NHWC: the
        // same output once the head puts them back
        let stem = ModelConfig {
            stem: true,
            ..cfg.clone()
        };
        let s2d = |v: &[f32], c: usize| -> Vec<f32> {
            let t = Tensor::from_vec(v.to_vec(), (n, c, h, w), &Device::Cpu).unwrap();
            kernels::space_to_depth2(&t)
                .unwrap()
                .permute((0, 2, 3, 1))
                .unwrap()
                .contiguous()
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        let mut sub = ordered(&stem, &outputs);
        sub[0] = s2d(&outputs[0], k2);
        sub[sc] = s2d(&outputs[sc], sc);
        if with_detail {
            sub[sc + 1] = s2d(&outputs[sc + 1], 1);
        }
        let views: Vec<&[f32]> = sub.iter().map(|v| v.as_slice()).collect();
        let mut out_stem = vec![0.0f32; n * 3 * hw];
        pooled_batch(&stem, "test", &views, &xv, n, h, w, &mut out_stem).unwrap();
        assert_eq!(out_stem, out, "stem: {transform:?} k {k}");
    }
}
