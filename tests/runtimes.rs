//! ONNX export and the four runtimes, cross-checked against Python onnxruntime
//! (python_check/ort_reference.py) and onnx.checker (python_check/check_model.py).
//!
//! Needs the checks' virtual environment: `python3 -m venv python_check/.venv &&
//! python_check/.venv/bin/pip install -r python_check/requirements.txt` (.ci/run does it), or
//! `LIGHTSPEED_CHECK_PYTHON` pointing at a Python with those packages.

mod common;

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use lightspeed::model::{self, Head, ModelConfig, Transform};
use lightspeed::onnx::{self, Metadata, Precision};
use lightspeed::runtime::{self, RuntimeKind};
use rand::{Rng, SeedableRng};

use common::*;

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn python(args: &[&str]) -> String {
    let out = std::process::Command::new(check_python())
        .args(args)
        .output()
        .expect("run python");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "python {args:?} failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

/// A freshly initialised model whose batch norms are far from identity (random running
/// statistics and affine parameters), so that folding is really exercised.
fn random_bn_model(depth: usize, width: usize, seed: u64) -> model::UNet {
    let cfg = ModelConfig {
        depth,
        width,
        features: "rgb,albedo,roughness,normal".parse().unwrap(),
        transform: Transform::Log1p,
        ..Default::default()
    };
    random_bn_model_of(&cfg, seed)
}

/// [`random_bn_model`] of any config.
fn random_bn_model_of(cfg: &ModelConfig, seed: u64) -> model::UNet {
    let (unet, vm) = model::build(cfg, seed, DType::F32, &Device::Cpu).unwrap();
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed + 100);
    let data = vm.data().lock().unwrap();
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        if !name.contains(".bn") {
            continue;
        }
        let var = &data[name];
        let n = var.elem_count();
        let (lo, hi) = if name.ends_with("running_mean") {
            (-0.5, 0.5)
        } else if name.ends_with("running_var") {
            (0.3, 2.0)
        } else if name.ends_with("weight") {
            (0.5, 1.5)
        } else {
            (-0.2, 0.2)
        };
        let v: Vec<f32> = (0..n).map(|_| rng.random_range(lo..hi)).collect();
        var.set(&Tensor::from_vec(v, n, &Device::Cpu).unwrap())
            .unwrap();
    }
    drop(data);
    unet
}

/// A kernel-head config: depth 2, width 8, the default features.
fn kernel_cfg(transform: Transform, k: usize, dilation: usize, scales: usize) -> ModelConfig {
    ModelConfig {
        depth: 2,
        width: 8,
        transform,
        head: Head::Kernel,
        kernel_size: k,
        kernel_dilation: dilation,
        kernel_scales: scales,
        ..Default::default()
    }
}

/// Raw features (before the transform): radiance in [0, 4], the rest in [−1, 1].
fn raw_input(cfg: &ModelConfig, n: usize, h: usize, w: usize, seed: u64) -> Vec<f32> {
    let c = cfg.in_channels();
    // radiance: the rgb feature and a recurrent model's history (its mask in [0, 1))
    let rad: Vec<usize> = cfg.transformed_channels().iter().map(|c| c.0).collect();
    let mask = cfg
        .recurrent
        .then(|| lightspeed::model::recurrent::prev_channel(cfg) + 3);
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut x = vec![0.0; n * c * h * w];
    for i in 0..n {
        for ch in 0..c {
            for v in &mut x[(i * c + ch) * h * w..(i * c + ch + 1) * h * w] {
                *v = if rad.contains(&ch) {
                    rng.random_range(0.0..4.0)
                } else if Some(ch) == mask {
                    rng.random_range(0.0..1.0)
                } else {
                    rng.random_range(-1.0..1.0)
                };
            }
        }
    }
    x
}

/// (max |a − b|, value range of b).
fn max_diff(a: &[f32], b: &[f32]) -> (f32, f32) {
    assert_eq!(a.len(), b.len());
    let d = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max);
    let (lo, hi) = b
        .iter()
        .fold((f32::MAX, f32::MIN), |(l, h), &v| (l.min(v), h.max(v)));
    (d, hi - lo)
}

fn meta(cfg: &ModelConfig, precision: Precision) -> Metadata {
    Metadata {
        config: cfg.clone(),
        precision,
        training_data: "test model".into(),
        test_psnr_db: None,
        calibration: None,
    }
}

#[test]
fn folding_batch_norm_matches_eval_mode() {
    for depth in [1, 2, 0] {
        // depth 0 stands for a kernel-head model (depth 2, demodulation, 5×5 dilated)
        let mut unet = match depth {
            0 => random_bn_model_of(&kernel_cfg(Transform::Demod, 5, 2, 1), 3),
            d => random_bn_model(d, 8, 3),
        };
        let cfg = unet.config.clone();
        let folded = unet.fold().unwrap();
        let (n, h, w) = (2, 16, 24);
        let mut x = raw_input(&cfg, n, h, w, 9);
        runtime::transform_input(&cfg, &mut x, n, h * w);
        let xt = Tensor::from_vec(x, (n, cfg.in_channels(), h, w), &Device::Cpu).unwrap();
        let got: Vec<f32> = folded
            .forward(&xt)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        for k in [model::Kernels::Fast, model::Kernels::Candle] {
            unet.kernels = k;
            let want: Vec<f32> = unet
                .forward_t(&xt, false)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let (d, range) = max_diff(&got, &want);
            assert!(range > 0.1, "degenerate output range {range}");
            assert!(
                d <= 1e-4 * range,
                "depth {depth} {k:?}: max |Δ| {d} of range {range}"
            );
        }
    }
}

#[test]
fn exported_files_pass_the_onnx_checker() {
    let d = tempfile::tempdir().unwrap();
    let unet = random_bn_model(2, 8, 5);
    let folded = unet.fold().unwrap();
    let kernel = random_bn_model_of(&kernel_cfg(Transform::Demod, 5, 2, 1), 5)
        .fold()
        .unwrap();
    let mut files = vec![];
    for p in [Precision::Fp32, Precision::Fp16] {
        let m = onnx::export(&folded, &meta(&unet.config, p)).unwrap();
        let f = d.path().join(format!("random-{}.onnx", p.name()));
        std::fs::write(&f, &m.bytes).unwrap();
        files.push(f);
    }
    // the graph OpenVINO is given (built in memory, never written by export-onnx): no
    // Concat, one Add of two Convs per decoder level; its numbers are checked against
    // onnxruntime on the canonical file in `every_runtime_matches_python_onnxruntime`
    for p in [Precision::Fp32, Precision::Fp16] {
        let g = onnx::build_with(
            &folded,
            &meta(&unet.config, p),
            onnx::Layout::SplitSkipConcat,
        )
        .unwrap();
        let ops = |op: &str| {
            g.graph
                .as_ref()
                .unwrap()
                .node
                .iter()
                .filter(|n| n.op_type == op)
                .count()
        };
        assert_eq!(
            (ops("Concat"), ops("Add")),
            (0, 2),
            "depth 2: two decoder levels"
        );
        let canonical = onnx::build(&folded, &meta(&unet.config, p)).unwrap();
        let conv = |m: &tract_onnx::pb::ModelProto| {
            m.graph
                .as_ref()
                .unwrap()
                .node
                .iter()
                .filter(|n| n.op_type == "Conv")
                .count()
        };
        assert_eq!(conv(&g), conv(&canonical) + 2);
        let f = d.path().join(format!("random-split-{}.onnx", p.name()));
        std::fs::write(&f, prost::Message::encode_to_vec(&g)).unwrap();
        files.push(f);
    }
    for p in [Precision::Fp32, Precision::Fp16] {
        let m = onnx::export(&kernel, &meta(&kernel.config, p)).unwrap();
        assert_eq!(
            m.meta.config, kernel.config,
            "the kernel head survives the metadata"
        );
        let f = d.path().join(format!("kernel-{}.onnx", p.name()));
        std::fs::write(&f, &m.bytes).unwrap();
        files.push(f);
    }
    // the CLI export of the shipped model, and the committed files
    for (p, dir, name) in [
        ("fp32", "plaza-w16", "plaza-w16.onnx"),
        ("fp16", "plaza-w16", "plaza-w16.fp16.onnx"),
        ("fp32", "mixed-k9s2-w32", "mixed-k9s2-w32.onnx"),
        ("fp16", "mixed-k9s2-w32", "mixed-k9s2-w32.fp16.onnx"),
        (
            "fp32",
            "mixed-k9s2-w32-demod-clean",
            "mixed-k9s2-w32-demod-clean.onnx",
        ),
        (
            "fp16",
            "mixed-k9s2-w32-demod-clean",
            "mixed-k9s2-w32-demod-clean.fp16.onnx",
        ),
        (
            "fp32",
            "rs-d3w16-k3s4-pooled-detail",
            "rs-d3w16-k3s4-pooled-detail.onnx",
        ),
        (
            "fp16",
            "rs-d3w16-k3s4-pooled-detail",
            "rs-d3w16-k3s4-pooled-detail.fp16.onnx",
        ),
        (
            "fp32",
            "rs-d3w16-k5s4-pooled-detail",
            "rs-d3w16-k5s4-pooled-detail.onnx",
        ),
        (
            "fp16",
            "rs-d3w16-k5s4-pooled-detail",
            "rs-d3w16-k5s4-pooled-detail.fp16.onnx",
        ),
        (
            "fp32",
            "rs-d3w16-k5s4-pooled-rec",
            "rs-d3w16-k5s4-pooled-rec.onnx",
        ),
        (
            "fp16",
            "rs-d3w16-k5s4-pooled-rec",
            "rs-d3w16-k5s4-pooled-rec.fp16.onnx",
        ),
    ] {
        let f = d.path().join(name);
        let (rc, out, err) = run_cli(&[
            "export-onnx",
            "--checkpoint",
            repo().join("models").join(dir).to_str().unwrap(),
            "--out",
            f.to_str().unwrap(),
            "--precision",
            p,
        ]);
        assert_eq!(rc, 0, "{err}");
        assert!(out.contains("wrote"), "{out}");
        // export is deterministic: the committed file is this checkpoint's export
        assert_eq!(
            std::fs::read(&f).unwrap(),
            std::fs::read(repo().join("models").join(name)).unwrap(),
            "models/{name} is stale: re-export it from models/{dir}"
        );
        files.push(f);
    }
    // the shipped int8 files are their checkpoints quantized with the activation ranges they
    // record (calibrated on data/calib-mix, which CI does not have: the ranges are reused, as
    // `export-onnx --calibration-from` reuses them)
    for (file, dir) in [
        (runtime::DEFAULT_MODEL_INT8, "rs-d3w16-k3s4-pooled-detail"),
        (runtime::HIGH_MODEL_INT8, "rs-d3w16-k5s4-pooled-detail"),
    ] {
        let shipped = onnx::load(&repo().join(file)).unwrap();
        assert_eq!(shipped.meta.precision, Precision::Int8, "{file}");
        assert!(
            shipped
                .meta
                .calibration
                .as_ref()
                .is_some_and(|c| c.frames == 64 && c.weight_bits == 7),
            "{file}: calibrated on 64 frames, 7-bit weights"
        );
        let fresh =
            onnx::export_with_calibration_of(&repo().join("models").join(dir), &repo().join(file))
                .unwrap();
        assert!(
            fresh.bytes == shipped.bytes,
            "{file} is stale: export-onnx --checkpoint models/{dir} --precision int8 \
             --calibration-from {file} --out {file}.new, then move it over"
        );
        files.push(repo().join(file));
    }
    let args: Vec<&str> = std::iter::once("python_check/check_model.py")
        .chain(files.iter().map(|f| f.to_str().unwrap()))
        .collect();
    let out = {
        let o = std::process::Command::new(check_python())
            .current_dir(repo())
            .args(&args)
            .output()
            .unwrap();
        let s = String::from_utf8_lossy(&o.stdout).into_owned();
        assert!(o.status.success(), "onnx.checker failed:\n{s}");
        s
    };
    assert_eq!(out.matches(": ok").count(), files.len(), "{out}");
    // the metadata carries the config: read back, it rebuilds the same model
    let m = onnx::load(&files[0]).unwrap();
    assert_eq!(m.meta.config, unet.config);
    assert_eq!(m.meta.precision, Precision::Fp32);
    let shipped = onnx::load(&repo().join("models/plaza-w16.onnx")).unwrap();
    assert!(shipped.meta.test_psnr_db.is_some_and(|p| p > 15.0));
    assert!(
        shipped.meta.training_data.contains("train"),
        "{}",
        shipped.meta.training_data
    );
}

/// A random model of `cfg` (batch norm with random statistics, folded) as fp32, fp16 and int8
/// files (int8 calibrated on random features), each named `{label} {precision}`; the config
/// survives each file's metadata.
fn float_and_int8_cases(
    label: &str,
    cfg: &ModelConfig,
    net_seed: u64,
    int8_seed: u64,
) -> Vec<(String, onnx::OnnxModel, usize, usize, usize)> {
    cfg.validate().unwrap();
    let km = random_bn_model_of(cfg, net_seed).fold().unwrap();
    let mut cases = vec![];
    for p in [Precision::Fp32, Precision::Fp16] {
        let m = onnx::export(&km, &meta(&km.config, p)).unwrap();
        assert_eq!(
            &m.meta.config, cfg,
            "{label}: the config survives the metadata"
        );
        cases.push((format!("{label} {}", p.name()), m, 2, 32, 24));
    }
    let d = tempfile::tempdir().unwrap();
    let f = d.path().join("model.onnx");
    let fp32 = onnx::export(&km, &meta(&km.config, Precision::Fp32)).unwrap();
    std::fs::write(&f, fp32.bytes).unwrap();
    let m = int8_on_random_features(&f, int8_seed);
    assert_eq!(
        &m.meta.config, cfg,
        "{label}: the config survives the metadata"
    );
    cases.push((format!("{label} int8"), m, 2, 32, 32));
    cases
}

/// Every runtime × precision against Python onnxruntime on the same file and input.
/// The int8 QDQ export of the ONNX file `path`, calibrated on 8 random 32×32 feature frames
/// (seed `seed`).
fn int8_on_random_features(path: &Path, seed: u64) -> onnx::OnnxModel {
    let f = runtime::load_model(path, None).unwrap();
    let cfg = &f.meta.config;
    let mut x = raw_input(cfg, 8, 32, 32, seed);
    runtime::transform_input(cfg, &mut x, 8, 32 * 32);
    let x = Tensor::from_vec(x, (8, cfg.in_channels(), 32, 32), &Device::Cpu).unwrap();
    let calib = onnx::quant::calibrate(
        &f.folded,
        &x,
        "random features",
        onnx::quant::DEFAULT_WEIGHT_BITS,
    )
    .unwrap();
    let meta = Metadata {
        precision: Precision::Int8,
        calibration: Some(calib),
        ..f.meta.clone()
    };
    onnx::export(&f.folded, &meta).unwrap()
}

#[test]
fn every_runtime_matches_python_onnxruntime() {
    let d = tempfile::tempdir().unwrap();
    let random = random_bn_model(2, 8, 7).fold().unwrap();
    let mut cases: Vec<(String, onnx::OnnxModel, usize, usize, usize)> = vec![];
    for p in [Precision::Fp32, Precision::Fp16] {
        let shipped = runtime::load_model(&repo().join("models/plaza-w16.onnx"), Some(p)).unwrap();
        cases.push((format!("shipped {}", p.name()), shipped, 2, 64, 64));
        let default =
            runtime::load_model(&repo().join("models/mixed-k9s2-w32.onnx"), Some(p)).unwrap();
        cases.push((format!("mixed-k9s2-w32 {}", p.name()), default, 2, 64, 64));
        let m = onnx::export(&random, &meta(&random.config, p)).unwrap();
        cases.push((format!("random depth 2 {}", p.name()), m, 3, 32, 40));
        // albedo demodulation: the runtimes divide rgb by albedo going in, multiply coming out
        let mut demod = random.clone();
        demod.config.transform = Transform::Demod;
        let m = onnx::export(&demod, &meta(&demod.config, p)).unwrap();
        assert_eq!(m.meta.config.transform, Transform::Demod);
        cases.push((format!("random depth 2 demod {}", p.name()), m, 2, 32, 32));
        // kernel heads: the softmax-weighted mean of the shifted noisy rgb, in the graph
        // (two scales: the tent-blurred copy as a depthwise Conv, its taps twice as far apart)
        for (t, k, dil, sc) in [
            (Transform::Demod, 5, 1, 1),
            (Transform::Log1p, 3, 2, 1),
            (Transform::Log1p, 5, 1, 2),
        ] {
            let km = random_bn_model_of(&kernel_cfg(t, k, dil, sc), 9)
                .fold()
                .unwrap();
            let m = onnx::export(&km, &meta(&km.config, p)).unwrap();
            let name = format!(
                "kernel {k}x{k} dilation {dil} scales {sc} {t:?} {}",
                p.name()
            );
            cases.push((name, m, 2, 32, 24));
        }
    }
    // 9 frames of the previous default (a kernel head): OpenVINO runs two chunks of 4 on
    // parallel streams and one frame alone (a direct head's chunk is 32: one request); last, so that the cases
    // above keep their inputs' seeds
    for p in [Precision::Fp32, Precision::Fp16] {
        let m = runtime::load_model(&repo().join("models/mixed-k9s2-w32.onnx"), Some(p)).unwrap();
        cases.push((format!("mixed-k9s2-w32 {} batch 9", p.name()), m, 9, 32, 32));
    }
    // int8 QDQ of the previous default, calibrated on random features
    let default = repo().join("models/mixed-k9s2-w32.onnx");
    cases.push((
        "mixed-k9s2-w32 int8".into(),
        int8_on_random_features(&default, 77),
        2,
        32,
        32,
    ));
    // a width table (not the doubling) and the four-level à-trous pyramid (its tents as
    // depthwise Convs with dilations 1, 2, 4; the last scale's taps 8 px apart); last, so that
    // the cases above keep their inputs' seeds
    for p in [Precision::Fp32, Precision::Fp16] {
        let table = ModelConfig {
            widths: vec![8, 12, 6],
            ..kernel_cfg(Transform::Log1p, 3, 1, 4)
        };
        let km = random_bn_model_of(&table, 10).fold().unwrap();
        let m = onnx::export(&km, &meta(&km.config, p)).unwrap();
        assert_eq!(
            m.meta.config.widths,
            [8, 12, 6],
            "the table survives the metadata"
        );
        cases.push((
            format!("widths 8,12,6 kernel scales 4 {}", p.name()),
            m,
            2,
            32,
            24,
        ));
    }
    // the tiers (depth 3, widths 16..128, four scales; fast, the default: 3×3 taps, high: 5×5):
    // fp32, fp16 and an int8 file calibrated as above; last, so that the cases above keep their inputs' seeds
    for (tier, file) in [("fast", runtime::FAST_MODEL), ("high", runtime::HIGH_MODEL)] {
        let path = repo().join(file);
        for p in [Precision::Fp32, Precision::Fp16] {
            let m = runtime::load_model(&path, Some(p)).unwrap();
            cases.push((format!("{tier} tier {}", p.name()), m, 2, 64, 64));
        }
        cases.push((
            format!("{tier} tier int8"),
            int8_on_random_features(&path, 78),
            2,
            32,
            32,
        ));
    }
    // the pooled pyramid (each scale filtered at its own resolution: AveragePool, Resize
    // linear doublings, a blend softmax) with a width table, three scales on a depth-2 trunk;
    // last, so that the cases above keep their inputs' seeds
    let pooled = ModelConfig {
        widths: vec![8, 12, 6],
        kernel_pyramid: lightspeed::model::Pyramid::Pooled,
        ..kernel_cfg(Transform::Log1p, 3, 1, 3)
    };
    cases.extend(float_and_int8_cases("pooled", &pooled, 11, 79));
    // the shipped recurrent model, fp32 and fp16 (its history channels random, its mask in
    // [0, 1)); last, so that the cases above keep their inputs' seeds
    for p in [Precision::Fp32, Precision::Fp16] {
        let m = runtime::load_model(&repo().join(runtime::RECURRENT_MODEL), Some(p)).unwrap();
        cases.push((format!("recurrent model {}", p.name()), m, 2, 64, 64));
    }
    // the recurrent model: the pooled pyramid with four more inputs (the warped history and
    // its mask) and the blend after the head (Slice, Exp, Sigmoid, Mul, Add, Log)
    let rec = ModelConfig {
        recurrent: true,
        ..pooled.clone()
    };
    cases.extend(float_and_int8_cases("recurrent pooled", &rec, 12, 80));
    // the albedo detail: the pooled pyramid filtering rgb and albedo concatenated, then the
    // ratio (Slice, Relu, Add, Div, Sigmoid, Mul, Log)
    let detail = ModelConfig {
        albedo_detail: true,
        ..pooled
    };
    cases.extend(float_and_int8_cases("albedo detail", &detail, 13, 81));
    // the stem: a strided 2×2 Conv in, a ConvTranspose head out (its coarse scales' parts
    // 1×1 Convs at half resolution in the split graphs), nothing else at full resolution
    let stem = ModelConfig {
        stem: true,
        ..detail
    };
    cases.extend(float_and_int8_cases("stem", &stem, 14, 82));
    for (i, (name, m, n, h, w)) in cases.iter().enumerate() {
        let cfg = &m.meta.config;
        let x = raw_input(cfg, *n, *h, *w, i as u64);
        let mut xg = x.clone();
        runtime::transform_input(cfg, &mut xg, *n, h * w);
        let (mf, xf, yf) = (
            d.path().join(format!("m{i}.onnx")),
            d.path().join(format!("x{i}.f32")),
            d.path().join(format!("y{i}.f32")),
        );
        std::fs::write(&mf, &m.bytes).unwrap();
        std::fs::write(
            &xf,
            xg.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>(),
        )
        .unwrap();
        let shape = format!("{n},{},{h},{w}", cfg.in_channels());
        let printed = python(&[
            repo()
                .join("python_check/ort_reference.py")
                .to_str()
                .unwrap(),
            mf.to_str().unwrap(),
            xf.to_str().unwrap(),
            &shape,
            yf.to_str().unwrap(),
        ]);
        assert_eq!(printed.trim(), format!("{n},3,{h},{w}"));
        let mut want: Vec<f32> = std::fs::read(&yf)
            .unwrap()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        runtime::transform_output(cfg, &mut want, &x, h * w);
        // fp16 under demodulation: zero albedos (half of these random inputs) put the network's
        // output near ln(1 + 1/0.01) ≈ 4.6, where one fp16 step (2^-8) is 0.4 % of the linear
        // value after exp, against 2^-11 near log1p's typical 0.5; measured 1.5 % of the range
        // here, so its bound is 3 %
        let tol = match (m.meta.precision, cfg.transform) {
            (Precision::Fp32, _) => 1e-4,
            (Precision::Fp16, Transform::Demod) => 3e-2,
            (Precision::Fp16, _) => 1e-2,
            // int8: tract and OpenVINO may round an activation to the neighbouring uint8 level
            // where ORT does not; through a kernel head's softmax one such step in a logit moves
            // that pixel's weights: measured on the default, 3–5 of 6,144 outputs 1.2–1.4 % of
            // the range off, the mean 0.09 %, so a max bound of 3 % and a mean bound below
            (Precision::Int8, _) => 3e-2,
        };
        for rt in [
            RuntimeKind::Tract,
            RuntimeKind::Ort,
            RuntimeKind::Candle,
            RuntimeKind::Openvino,
        ] {
            let compute = runtime::ComputePrecision::of_file(m.meta.precision);
            if !rt.supports(compute) {
                continue; // candle has no int8
            }
            let refused = runtime::unsupported(rt, compute).unwrap();
            let has_units = rt != RuntimeKind::Openvino || cpu_has_openvino_units(compute.name());
            assert_eq!(
                refused.is_none(),
                has_units,
                "{name} on {}: {refused:?}",
                rt.name()
            );
            if !has_units {
                // OpenVINO's f16 compute on a CPU without AVX512-FP16: refused in one line
                let err = runtime::open(m, rt, 2).err().expect(name).to_string();
                let want = format!("this CPU has no {} compute", compute.name());
                assert!(err.contains(&want), "{name} on {}: {err}", rt.name());
                continue;
            }
            let den = runtime::open(m, rt, 2).unwrap();
            let got = den.run(&x, *n, *h, *w).unwrap();
            let (dmax, range) = max_diff(&got, &want);
            assert!(range > 0.01, "{name}: degenerate output range {range}");
            assert!(
                dmax <= tol * range,
                "{name} on {}: max |Δ| {dmax} > {tol} of the output range {range}",
                rt.name()
            );
            if m.meta.precision == Precision::Int8 {
                // a wrong scale or zero point moves every output, not a few
                let mean = got
                    .iter()
                    .zip(&want)
                    .map(|(a, b)| (a - b).abs())
                    .sum::<f32>()
                    / got.len() as f32;
                assert!(
                    mean <= 2e-3 * range,
                    "{name} on {}: mean |Δ| {mean} > 0.002 of the output range {range}",
                    rt.name()
                );
            }
        }
    }
}

/// candle run natively from the training folder (batch norm folded at load) against the
/// shipped ONNX file run by tract and ort.
#[test]
fn candle_from_the_checkpoint_matches_the_onnx_file() {
    let dir = runtime::load_model(&repo().join("models/plaza-w16"), None).unwrap();
    let file = runtime::load_model(&repo().join("models/plaza-w16.onnx"), None).unwrap();
    let native = runtime::open(&dir, RuntimeKind::Candle, 2).unwrap();
    let (n, h, w) = (2, 64, 64);
    let x = raw_input(native.config(), n, h, w, 11);
    let want = native.run(&x, n, h, w).unwrap();
    for rt in [
        RuntimeKind::Tract,
        RuntimeKind::Ort,
        RuntimeKind::Candle,
        RuntimeKind::Openvino,
    ] {
        let got = runtime::open(&file, rt, 2)
            .unwrap()
            .run(&x, n, h, w)
            .unwrap();
        let (d, range) = max_diff(&got, &want);
        assert!(
            d <= 1e-4 * range,
            "{}: max |Δ| {d} of range {range}",
            rt.name()
        );
    }
}

/// `denoise` `input` (PNG only, into a fresh folder) with `model` (None: the default) on
/// `runtime` × `precision`: exit code, the denoised PSNR it printed, stderr.
fn denoise_cli(
    input: &Path,
    model: Option<&Path>,
    runtime: &str,
    precision: &str,
) -> (i32, Option<f64>, String) {
    let out = tempfile::tempdir().unwrap();
    let mut args = vec![
        "denoise",
        input.to_str().unwrap(),
        "--out",
        out.path().to_str().unwrap(),
        "--runtime",
        runtime,
        "--precision",
        precision,
        "--format",
        "png",
    ];
    if let Some(m) = model {
        args.extend(["--model", m.to_str().unwrap()]);
    }
    let (rc, stdout, err) = run_cli(&args);
    let psnr = stdout
        .split("denoised ")
        .last()
        .and_then(|t| t.split_whitespace().next())
        .and_then(|v| v.parse().ok());
    (rc, psnr, err)
}

fn denoise_psnr(input: &Path, runtime: &str, precision: &str) -> f64 {
    let (rc, psnr, err) = denoise_cli(input, None, runtime, precision);
    assert_eq!(rc, 0, "{runtime} {precision}: {err}");
    psnr.unwrap_or_else(|| panic!("no PSNR printed: {err}"))
}

/// The shipped model on the committed sample: PSNR of any two fp32 runtimes within 0.01 dB,
/// fp16 and bf16 (OpenVINO's bfloat16 compute) within 0.1 dB of each other and of fp32. tract's
/// fp16 path is slow on x86 (a scalar kernel), so it runs on the first 6 frames and is
/// compared with ort fp16 on the same frames. OpenVINO's fp16 and bf16 need the CPU's units
/// (AVX512-FP16; AMX or AVX512-BF16): on a CPU without them (an AVX2 EPYC, say) `denoise`
/// refuses them with one line and exit code 2, and that is what is checked there instead.
#[test]
fn sample_psnr_agrees_across_runtimes() {
    let sample = sample_dir();
    let fp32: Vec<(&str, f64)> = ["tract", "ort", "candle", "openvino"]
        .iter()
        .map(|r| (*r, denoise_psnr(&sample, r, "fp32")))
        .collect();
    let mut fp16: Vec<(&str, f64)> = ["ort", "candle"]
        .iter()
        .map(|r| (*r, denoise_psnr(&sample, r, "fp16")))
        .collect();
    for (p, label) in [
        (runtime::ComputePrecision::Fp16, "openvino fp16"),
        (runtime::ComputePrecision::Bf16, "openvino bf16"),
    ] {
        let has_units = cpu_has_openvino_units(p.name());
        assert_eq!(
            runtime::unsupported(RuntimeKind::Openvino, p)
                .unwrap()
                .is_none(),
            has_units,
            "{label}"
        );
        if has_units {
            fp16.push((label, denoise_psnr(&sample, "openvino", p.name())));
        } else {
            let (rc, _, err) = denoise_cli(&sample, None, "openvino", p.name());
            assert_eq!(rc, 2, "{label}: {err}");
            let want = format!("this CPU has no {} compute", p.name());
            assert!(
                err.contains(&want) && err.trim().lines().count() == 1,
                "{label}: {err}"
            );
        }
    }
    for (set, tol) in [(&fp32, 0.01), (&fp16, 0.1)] {
        for a in set.iter() {
            for b in set.iter() {
                assert!((a.1 - b.1).abs() < tol, "{fp32:?} {fp16:?}");
            }
        }
    }
    assert!((fp32[0].1 - fp16[0].1).abs() < 0.1, "{fp32:?} {fp16:?}");
    assert!(
        fp32[0].1 > 15.0,
        "the shipped model should denoise: {fp32:?}"
    );
    // tract fp16 on a subset
    let sub = tempfile::tempdir().unwrap();
    let mut noisy: Vec<PathBuf> = std::fs::read_dir(&sample)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.to_str().unwrap().ends_with(".noisy.exr"))
        .collect();
    noisy.sort();
    for f in noisy.iter().take(6) {
        let name = f.file_name().unwrap().to_str().unwrap();
        let r = name.replace(".noisy.exr", ".ref.exr");
        std::fs::copy(f, sub.path().join(name)).unwrap();
        std::fs::copy(sample.join(&r), sub.path().join(&r)).unwrap();
    }
    let t16 = denoise_psnr(sub.path(), "tract", "fp16");
    let o16 = denoise_psnr(sub.path(), "ort", "fp16");
    assert!(
        (t16 - o16).abs() < 0.1,
        "tract fp16 {t16} vs ort fp16 {o16}"
    );
}

/// A kernel head config in an ONNX file's metadata that is out of range (an even or oversized
/// kernel, an unknown head): one error line naming the file, exit 2, from every command that
/// reads models.
#[test]
fn onnx_metadata_with_a_bad_head_is_refused() {
    use prost::Message;
    let d = tempfile::tempdir().unwrap();
    let km = random_bn_model_of(&kernel_cfg(Transform::Log1p, 3, 1, 1), 4)
        .fold()
        .unwrap();
    let good = onnx::export(&km, &meta(&km.config, Precision::Fp32)).unwrap();
    let frame = repo().join("samples/plaza48/view_00263.noisy.exr");
    for (from, to, want) in [
        (
            "\"head\":\"kernel\"",
            "\"head\":\"kernels\"",
            "unknown variant `kernels`",
        ),
        (
            "\"kernel_size\":3",
            "\"kernel_size\":4",
            "kernel size must be odd and 3..=15, got 4",
        ),
        (
            "\"kernel_size\":3",
            "\"kernel_size\":17",
            "kernel size must be odd and 3..=15, got 17",
        ),
        (
            "\"kernel_size\":3",
            "\"kernel_size\":3,\"kernel_dilation\":0",
            "kernel dilation",
        ),
        (
            "\"kernel_size\":3",
            "\"kernel_size\":3,\"kernel_scales\":5",
            "kernel scales must be 1..=4, got 5",
        ),
    ] {
        let mut proto = tract_onnx::pb::ModelProto::decode(good.bytes.as_slice()).unwrap();
        let prop = proto
            .metadata_props
            .iter_mut()
            .find(|p| p.key == "lightspeed.config")
            .unwrap();
        assert!(prop.value.contains(from), "{}", prop.value);
        prop.value = prop.value.replace(from, to);
        let f = d.path().join("bad.onnx");
        std::fs::write(&f, proto.encode_to_vec()).unwrap();
        let err = onnx::load(&f).err().expect("refused").to_string();
        assert!(
            err.contains(want) && err.contains("bad.onnx"),
            "{to}: {err}"
        );
        let out = d.path().join("out");
        let (rc, _, err) = run_cli(&[
            "denoise",
            frame.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--model",
            f.to_str().unwrap(),
        ]);
        assert_eq!(rc, 2, "{to}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{to}: {err}");
        assert!(!out.exists(), "{to}: wrote output");
    }
}

/// `export-onnx --precision int8 --calibrate`: a checker-clean QDQ file that records its
/// calibration, runs on ort, openvino and tract within 0.1 dB of fp32 on the committed sample
/// (candle refuses it), reads back to the same graph, and re-exports to fp32; bad flags and
/// an empty calibration folder are one line, exit 2, nothing written.
#[test]
fn int8_export_is_calibrated_checked_and_close_to_fp32() {
    let d = tempfile::tempdir().unwrap();
    let f = d.path().join("plaza-w16.int8.onnx");
    let ckpt = repo().join("models/plaza-w16");
    let sample = sample_dir();
    // plaza-w16's int8 export to `out`, with `how` (its calibration) and other flags
    let export = |out: &Path, how: &[&str]| {
        let mut args = vec![
            "export-onnx",
            "--checkpoint",
            ckpt.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--precision",
            "int8",
        ];
        args.extend(how);
        run_cli(&args)
    };
    // calibrated on 16 sample frames, with `extra` flags
    let export_int8 = |out: &Path, extra: &[&str]| {
        let mut how = vec![
            "--calibrate",
            sample.to_str().unwrap(),
            "--calib-frames",
            "16",
        ];
        how.extend(extra);
        export(out, &how)
    };
    let (rc, out, err) = export_int8(&f, &[]);
    assert_eq!(rc, 0, "{err}");
    assert!(out.contains("int8"), "{out}");
    let printed = python(&[
        repo().join("python_check/check_model.py").to_str().unwrap(),
        f.to_str().unwrap(),
    ]);
    assert!(
        printed.contains("QuantizeLinear") && printed.contains("ok"),
        "{printed}"
    );
    let m = onnx::load(&f).unwrap();
    assert_eq!(m.meta.precision, Precision::Int8);
    let c = m
        .meta
        .calibration
        .as_ref()
        .expect("calibration in the metadata");
    assert_eq!(c.frames, 16);
    assert_eq!(c.weight_bits, onnx::quant::DEFAULT_WEIGHT_BITS);
    assert!(c.method.contains("7-bit weights"), "{}", c.method);
    // every 3×3 conv's input and output, and the head's input, has a range holding 0
    let layers = lightspeed::model::folded::layers(&m.meta.config);
    for (name, kind) in &layers {
        if *kind == lightspeed::model::folded::LayerKind::Up2x2 {
            continue;
        }
        let (lo, hi) = c.ranges[name.as_str()];
        assert!(lo <= 0.0 && hi > 0.0, "{name}: [{lo}, {hi}]");
    }
    // dequantized weights are within half a quantization step of the fp32 ones
    let fp32 = runtime::load_model(&repo().join("models/plaza-w16.onnx"), None).unwrap();
    let (w8, _) = &m.folded.params["enc0.conv1"];
    let (w32, _) = &fp32.folded.params["enc0.conv1"];
    let (d8, range) = max_diff(
        &w8.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        &w32.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
    );
    let levels = onnx::quant::weight_levels(c.weight_bits);
    assert!(d8 <= range / 2.0 / levels + 1e-6, "{d8} of {range}");
    // the sample's PSNR on each int8 runtime against fp32 on ort
    let psnr = |rt: &str, model: &Path, p: &str| -> (i32, f64, String) {
        let (rc, v, err) = denoise_cli(&sample, Some(model), rt, p);
        (rc, v.unwrap_or(f64::NAN), err)
    };
    let (_, base, _) = psnr("ort", &repo().join("models/plaza-w16.onnx"), "fp32");
    for rt in ["ort", "openvino", "tract"] {
        let (rc, v, err) = psnr(rt, &f, "int8");
        assert_eq!(rc, 0, "{rt}: {err}");
        assert!((v - base).abs() < 0.1, "{rt} int8 {v} against fp32 {base}");
        // 7-bit weights (the default) never warn
        if rt == "ort" {
            assert!(!err.contains("warning"), "{err}");
        }
    }
    // 8-bit weights: recorded, and run on ort with a warning exactly where the CPU has no
    // int8 dot product (VPMADDUBSW's int16 sums can saturate there)
    let f8 = d.path().join("plaza-w16.int8-8bit.onnx");
    let (rc, _, err) = export_int8(&f8, &["--weight-bits", "8"]);
    assert_eq!(rc, 0, "{err}");
    let c8 = onnx::load(&f8).unwrap().meta.calibration.unwrap();
    assert_eq!(c8.weight_bits, 8);
    let (rc, v8, err) = psnr("ort", &f8, "int8");
    assert_eq!(rc, 0, "{err}");
    assert!(v8 > 15.0, "{v8}");
    assert_eq!(
        err.contains("8-bit weights and this CPU no VNNI"),
        cfg!(target_arch = "x86_64")
            && cpuinfo_has_any(&["avx512_vnni", "avx_vnni", "amx_int8"]) == Some(false),
        "{err}"
    );
    // fp32 from the int8 file (its dequantized weights) runs anywhere
    let (rc, v, err) = psnr("candle", &f, "fp32");
    assert_eq!(rc, 0, "{err}");
    assert!((v - base).abs() < 0.1, "{v} {base}");
    let (rc, _, err) = psnr("candle", &f, "int8");
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("no int8 compute"), "{err}");
    // int8 asked of an fp32 file: it needs a calibrated export
    let (rc, _, err) = psnr("ort", &repo().join("models/plaza-w16.onnx"), "int8");
    assert_eq!(rc, 2, "{err}");
    assert!(
        err.contains("--calibrate") && err.trim().lines().count() == 1,
        "{err}"
    );
    // --calibration-from: the same file again from its recorded ranges, no frames read
    let again = d.path().join("again.int8.onnx");
    let from =
        |out: &Path, file: &Path| export(out, &["--calibration-from", file.to_str().unwrap()]);
    let (rc, _, err) = from(&again, &f);
    assert_eq!(rc, 0, "{err}");
    assert!(err.contains("reused"), "{err}");
    assert!(std::fs::read(&again).unwrap() == std::fs::read(&f).unwrap());
    // its file is never the output, and an fp32 file or another model's int8 has no
    // calibration to give
    let before = std::fs::read(&f).unwrap();
    for (out, file) in [
        (&f, f.clone()),
        (&again, repo().join("models/plaza-w16.onnx")),
        (&again, repo().join(runtime::DEFAULT_MODEL_INT8)),
    ] {
        std::fs::remove_file(&again).ok();
        let (rc, _, err) = from(out, &file);
        assert_eq!(rc, 2, "{file:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{file:?}: {err}");
        assert!(
            err.contains(&*file.file_name().unwrap().to_string_lossy()),
            "{err}"
        );
        assert!(!again.exists(), "{file:?}");
    }
    assert!(
        std::fs::read(&f).unwrap() == before,
        "the source file changed"
    );
    // an int8 file as the exporter wrote them before its transposed convolutions' weights were
    // int8 (float weights read straight by the ConvTranspose): refused with the way to
    // re-export it, which --calibration-from then takes, to the current file
    let earlier = d.path().join("earlier.int8.onnx");
    {
        use prost::Message;
        use tract_onnx::pb;
        let mut p = pb::ModelProto::decode(before.as_slice()).unwrap();
        let g = p.graph.as_mut().unwrap();
        let key = "dec0.up.weight";
        let t = g
            .initializer
            .iter()
            .find(|t| t.name == key)
            .unwrap()
            .clone();
        let scales: Vec<f32> = g
            .initializer
            .iter()
            .find(|t| t.name == format!("{key}_scale"))
            .unwrap()
            .raw_data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        let dims: Vec<usize> = t.dims.iter().map(|&v| v as usize).collect();
        let q: Vec<i8> = t.raw_data.iter().map(|&v| v as i8).collect();
        let w = onnx::quant::dequantize_weights_on(&q, &scales, &dims, 1);
        g.initializer
            .retain(|t| !t.name.starts_with(&format!("{key}_")) && t.name != key);
        g.initializer.push(pb::TensorProto {
            name: key.into(),
            dims: t.dims.clone(),
            data_type: pb::tensor_proto::DataType::Float as i32,
            raw_data: w.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ..Default::default()
        });
        g.node.retain(|n| n.output[0] != format!("{key}_dq"));
        for n in &mut g.node {
            for i in &mut n.input {
                if *i == format!("{key}_dq") {
                    *i = key.into();
                }
            }
        }
        std::fs::write(&earlier, p.encode_to_vec()).unwrap();
    }
    let (rc, _, err) = psnr("ort", &earlier, "int8");
    assert_eq!(rc, 2, "{err}");
    assert!(
        err.contains("--calibration-from") && err.trim().lines().count() == 1,
        "{err}"
    );
    let (rc, _, err) = from(&again, &earlier);
    assert_eq!(rc, 0, "{err}");
    assert!(
        std::fs::read(&again).unwrap() == before,
        "the earlier file's re-export"
    );
    // bad flags and an empty calibration folder
    let empty = d.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let bad = d.path().join("bad.onnx");
    let (c, b, e, s) = (
        ckpt.to_str().unwrap(),
        bad.to_str().unwrap(),
        empty.to_str().unwrap(),
        sample.to_str().unwrap(),
    );
    for args in [
        vec!["--precision", "int8"],
        vec!["--calibrate", s],
        vec![
            "--precision",
            "int8",
            "--calibrate",
            s,
            "--calib-frames",
            "0",
        ],
        vec!["--precision", "int8", "--calibrate", e],
        vec![
            "--precision",
            "int8",
            "--calibrate",
            s,
            "--weight-bits",
            "9",
        ],
        vec!["--calibration-from", f.to_str().unwrap()],
        vec![
            "--precision",
            "int8",
            "--calibration-from",
            f.to_str().unwrap(),
            "--calibrate",
            s,
        ],
    ] {
        let mut all = vec!["export-onnx", "--checkpoint", c, "--out", b];
        all.extend(args.iter());
        let (rc, _, err) = run_cli(&all);
        assert_eq!(rc, 2, "{args:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
        assert!(!bad.exists(), "{args:?}");
    }
}

/// The one capability check (`lightspeed::cpu`) agrees with /proc/cpuinfo read here, and
/// OpenVINO's own report agrees with both: a wrong "no" cannot pass as a refusal.
#[test]
fn cpu_capabilities_agree_with_proc_cpuinfo_and_openvino() {
    use runtime::ComputePrecision;
    let caps = lightspeed::cpu::Capabilities::detect();
    assert_eq!(
        caps.bf16_units(),
        cpu_has_openvino_units("bf16"),
        "{caps:?}"
    );
    assert_eq!(
        caps.fp16_units(),
        cpu_has_openvino_units("fp16"),
        "{caps:?}"
    );
    if let (true, Some(dot)) = (
        cfg!(target_arch = "x86_64"),
        cpuinfo_has_any(&["avx512_vnni", "avx_vnni", "amx_int8"]),
    ) {
        assert_eq!(caps.int8_dot_product(), dot, "{caps:?}");
    }
    for (p, has) in [
        (ComputePrecision::Bf16, caps.bf16_units()),
        (ComputePrecision::Fp16, caps.fp16_units()),
        (ComputePrecision::Fp32, true),
        (ComputePrecision::Int8, true),
    ] {
        let why = runtime::unsupported(RuntimeKind::Openvino, p).unwrap();
        assert_eq!(why.is_none(), has, "openvino {}: {why:?}", p.name());
    }
    let why = runtime::unsupported(RuntimeKind::Ort, ComputePrecision::Bf16).unwrap();
    assert_eq!(why.as_deref(), Some("ort has no bf16 compute"));
}
