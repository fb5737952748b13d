//! Training correctness: steps reduce the loss, eval is deterministic, seeds reproduce,
//! checkpoints reload exactly, resume equals an uninterrupted run, and bad input exits 2.

mod common;

use candle_core::{DType, Device, Tensor};
use common::*;
use lightspeed::model::{self, ModelConfig, Transform};
use lightspeed::train::{adam::Adam, loss};

fn tiny() -> ModelConfig {
    ModelConfig {
        depth: 1,
        width: 4,
        features: "rgb,albedo,roughness,normal".parse().unwrap(),
        transform: Transform::Log1p,
        ..Default::default()
    }
}

/// The model's eval-mode output, flattened.
fn eval_out(net: &model::UNet, x: &Tensor) -> Vec<f32> {
    net.forward_t(x, false)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
}

fn batch(seed: u64) -> (Tensor, Tensor) {
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let v: Vec<f32> = (0..4 * 12 * 8 * 8)
        .map(|_| rng.random_range(0.0..1.0))
        .collect();
    let x = Tensor::from_vec(v, (4, 12, 8, 8), &Device::Cpu).unwrap();
    let t = x.narrow(1, 0, 3).unwrap().affine(0.5, 0.1).unwrap();
    (x, t)
}

use lightspeed::train::adam::trainable_vars as trainable;

#[test]
fn optimizer_steps_reduce_the_loss_on_a_fixed_batch() {
    let (net, vm) = model::build(&tiny(), 1, DType::F32, &Device::Cpu).unwrap();
    let mut opt = Adam::new(trainable(&vm), 1e-2).unwrap();
    let (x, t) = batch(0);
    let first = loss::scalar(&loss::l2(&net.forward_t(&x, true).unwrap(), &t).unwrap()).unwrap();
    for _ in 0..30 {
        let l = loss::phase1(&net.forward_t(&x, true).unwrap(), &t, 0.5, 0.0).unwrap();
        opt.backward_step(&l).unwrap();
    }
    let last = loss::scalar(&loss::l2(&net.forward_t(&x, true).unwrap(), &t).unwrap()).unwrap();
    assert!(last < first * 0.5, "loss {first} -> {last}");
}

#[test]
fn eval_mode_is_deterministic_and_seeds_reproduce() {
    let (x, t) = batch(0);
    let run = |seed: u64| {
        let (net, vm) = model::build(&tiny(), seed, DType::F32, &Device::Cpu).unwrap();
        let mut opt = Adam::new(trainable(&vm), 1e-3).unwrap();
        for _ in 0..3 {
            opt.backward_step(&loss::l1(&net.forward_t(&x, true).unwrap(), &t).unwrap())
                .unwrap();
        }
        let a = eval_out(&net, &x);
        let b = eval_out(&net, &x);
        assert_eq!(a, b, "eval mode changed between two calls");
        a
    };
    assert_eq!(run(7), run(7), "same seed, different result");
    assert_ne!(run(7), run(8), "different seeds gave the same model");
}

#[test]
fn reloaded_checkpoint_gives_identical_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let (x, t) = batch(0);
    let (net, vm) = model::build(&tiny(), 3, DType::F32, &Device::Cpu).unwrap();
    let mut opt = Adam::new(trainable(&vm), 1e-3).unwrap();
    for _ in 0..2 {
        opt.backward_step(&loss::l2(&net.forward_t(&x, true).unwrap(), &t).unwrap())
            .unwrap();
    }
    vm.save(dir.path().join("model.safetensors")).unwrap();
    std::fs::write(
        dir.path().join("config.json"),
        serde_json::to_string(&tiny()).unwrap(),
    )
    .unwrap();
    let again = lightspeed::checkpoint::load_model(dir.path(), &Device::Cpu).unwrap();
    let a = eval_out(&net, &x);
    let b = eval_out(&again, &x);
    assert_eq!(a, b);
}

fn train_cli(out: &std::path::Path, extra: &[&str]) -> (i32, String, String) {
    let sample = sample_dir();
    let mut args = vec![
        "train",
        "--data",
        sample.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--batch",
        "8",
        "--max-train-views",
        "16",
    ];
    if !extra.contains(&"--width") && !extra.contains(&"--widths") {
        args.extend_from_slice(&["--width", "4"]);
    }
    args.extend_from_slice(extra);
    let a: Vec<String> = args.iter().map(|s| s.to_string()).collect();
    let r: Vec<&str> = a.iter().map(|s| s.as_str()).collect();
    run_cli(&r)
}

#[test]
fn cli_train_resume_matches_an_uninterrupted_run() {
    let d = tempfile::tempdir().unwrap();
    let (straight, split) = (d.path().join("straight"), d.path().join("split"));
    let (rc, out, err) = train_cli(&straight, &["--epochs1", "1", "--epochs2", "1"]);
    assert_eq!(rc, 0, "{err}");
    assert!(out.contains("test PSNR noisy"), "{out}");
    for f in [
        "config.json",
        "model.safetensors",
        "checkpoint.safetensors",
        "train_log.csv",
        "report.json",
        "val_psnr.png",
        "train_loss.png",
    ] {
        assert!(straight.join(f).is_file(), "missing {f}");
    }
    // the same run in two parts: phase 1 only, then resumed with the full schedule
    let (rc, _, err) = train_cli(&split, &["--epochs1", "1", "--epochs2", "0"]);
    assert_eq!(rc, 0, "{err}");
    let (rc, _, err) = train_cli(&split, &["--epochs1", "1", "--epochs2", "1", "--resume"]);
    assert_eq!(rc, 0, "{err}");
    let a = std::fs::read(straight.join("model.safetensors")).unwrap();
    let b = std::fs::read(split.join("model.safetensors")).unwrap();
    assert!(a == b, "resumed run differs from the uninterrupted one");
    let log = std::fs::read_to_string(split.join("train_log.csv")).unwrap();
    assert_eq!(log.lines().count(), 3, "{log}");

    // a checkpoint whose config does not match the flags
    let (rc, _, err) = train_cli(&split, &["--width", "8", "--resume"]);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("do not match"), "{err}");
    // an existing checkpoint without --resume
    let (rc, _, err) = train_cli(&split, &[]);
    assert_eq!(rc, 2, "{err}");
}

#[test]
fn cli_train_bad_input_exits_2() {
    let d = tempfile::tempdir().unwrap();
    // a folder without a manifest has no train split
    write_blender_exr(
        &d.path().join("a.noisy.exr"),
        8,
        8,
        Layout::SinglePart,
        "ViewLayer",
        &blender4_passes(64, 0.5),
    );
    let (rc, _, err) = run_cli(&[
        "train",
        "--data",
        d.path().to_str().unwrap(),
        "--out",
        d.path().join("o").to_str().unwrap(),
    ]);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("no views in the 'train' split"), "{err}");
    // features the data lacks: the sample's files rewritten without the Roughness AOV
    let ds = lightspeed::data::Dataset::open(&sample_dir()).unwrap();
    let e = d.path().join("noaov");
    std::fs::create_dir(&e).unwrap();
    std::fs::copy(sample_dir().join("manifest.csv"), e.join("manifest.csv")).unwrap();
    for v in &ds.views {
        let name = v.noisy.file_name().unwrap();
        write_blender_exr(
            &e.join(name),
            64,
            64,
            Layout::MultiPart,
            "ViewLayer",
            &blender4_passes(64 * 64, 0.5),
        );
        let r = v.reference.as_ref().unwrap();
        std::fs::copy(r, e.join(r.file_name().unwrap())).unwrap();
    }
    let (rc, _, err) = run_cli(&[
        "train",
        "--data",
        e.to_str().unwrap(),
        "--out",
        d.path().join("o2").to_str().unwrap(),
        "--features",
        "rgb,roughness_aov",
    ]);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("missing pass 'Roughness'"), "{err}");
    let (rc, _, err) = run_cli(&[
        "train",
        "--data",
        e.to_str().unwrap(),
        "--out",
        d.path().join("o3").to_str().unwrap(),
        "--depth",
        "5",
    ]);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("depth must be 1..=4"), "{err}");
    assert!(!d.path().join("o3").exists());
}

use lightspeed::data::FeatureList;
use lightspeed::train::augment::{self, Augment, Draw};

/// A 1-frame input with features rgb, albedo, relnormal, depth (10 channels) on an n×n grid:
/// every channel a distinct function of (row, col), so moves and mix-ups show.
fn probe_frame(n: usize) -> (FeatureList, Vec<f32>, Vec<f32>) {
    let f: FeatureList = "rgb,albedo,relnormal,depth".parse().unwrap();
    let hw = n * n;
    let mut x = vec![0f32; 10 * hw];
    for c in 0..10 {
        for p in 0..hw {
            x[c * hw + p] = 0.1 + (c * 1000 + p) as f32 * 1e-4;
        }
    }
    let t: Vec<f32> = (0..3 * hw).map(|p| 2.0 + p as f32 * 1e-3).collect();
    (f, x, t)
}

#[test]
fn augmentation_moves_pixels_channels_and_normals_consistently() {
    let n = 4;
    let hw = n * n;
    let (f, x, t) = probe_frame(n);
    let run = |d: &Draw| {
        let (mut xo, mut to) = (vec![0f32; x.len()], vec![0f32; t.len()]);
        augment::apply(d, &f, (&x, &t), (&mut xo, &mut to), n, n);
        (xo, to)
    };
    // identity is a copy
    assert_eq!(run(&Draw::IDENTITY), (x.clone(), t.clone()));
    // a left-right mirror: pixel (r, c) comes from (r, n-1-c); relnormal x negated, y kept
    let mirror = Draw {
        flip_x: true,
        ..Draw::IDENTITY
    };
    let (xo, to) = run(&mirror);
    for ch in 0..10 {
        for r in 0..n {
            for c in 0..n {
                let src = x[ch * hw + r * n + (n - 1 - c)];
                let want = if ch == 6 { -src } else { src };
                assert_eq!(xo[ch * hw + r * n + c], want, "channel {ch} ({r},{c})");
            }
        }
    }
    assert_eq!(to[1], t[n - 2], "target not mirrored");
    // transpose: (r, c) from (c, r); relnormal (x, y) -> (-y, -x)
    let tr = Draw {
        transpose: true,
        ..Draw::IDENTITY
    };
    let (xo, _) = run(&tr);
    let (r, c) = (1, 3);
    assert_eq!(xo[r * n + c], x[c * n + r]);
    assert_eq!(xo[6 * hw + r * n + c], -x[7 * hw + c * n + r]);
    assert_eq!(xo[7 * hw + r * n + c], -x[6 * hw + c * n + r]);
    // the 8 draws are the 8 symmetries of the square: all different, each a permutation
    let mut seen = vec![];
    for bits in 0..8 {
        let d = Draw {
            transpose: bits & 1 != 0,
            flip_x: bits & 2 != 0,
            flip_y: bits & 4 != 0,
            ..Draw::IDENTITY
        };
        let (xo, _) = run(&d);
        let mut a: Vec<f32> = xo[9 * hw..].to_vec(); // depth: plain values
        a.sort_by(f32::total_cmp);
        let mut b: Vec<f32> = x[9 * hw..].to_vec();
        b.sort_by(f32::total_cmp);
        assert_eq!(a, b, "draw {bits} is not a permutation of the pixels");
        assert!(!seen.contains(&xo), "draw {bits} repeats another");
        seen.push(xo);
    }
    // a colour permutation moves rgb, albedo and target together, and nothing else;
    // exposure scales rgb and the target only
    let d = Draw {
        perm: [2, 0, 1],
        scale: 4.0,
        ..Draw::IDENTITY
    };
    let (xo, to) = run(&d);
    for k in 0..3 {
        let from = d.perm[k];
        assert_eq!(xo[k * hw + 5], 4.0 * x[from * hw + 5], "rgb {k}");
        assert_eq!(xo[(3 + k) * hw + 5], x[(3 + from) * hw + 5], "albedo {k}");
        assert_eq!(to[k * hw + 5], 4.0 * t[from * hw + 5], "target {k}");
    }
    assert_eq!(xo[6 * hw..], x[6 * hw..], "normals or depth changed");
}

#[test]
fn augmented_batches_are_seeded_and_off_means_unchanged() {
    let n = 4;
    let (f, x, t) = probe_frame(n);
    let cfg = ModelConfig {
        depth: 1,
        width: 2,
        features: "rgb,albedo,relnormal,depth".parse().unwrap(),
        transform: Transform::Demod,
        ..Default::default()
    };
    let all = Augment {
        flips: true,
        permute: true,
        exposure: 2.0,
    };
    let mk = |aug: &Augment, seed| {
        augment::batch(
            aug,
            &cfg,
            &f,
            (&x, &t),
            &[0, 0, 0, 0],
            (n, n),
            &mut augment::batch_rng(seed, 3, 1),
        )
    };
    assert_eq!(mk(&all, 5), mk(&all, 5), "same seed, different batch");
    assert_ne!(mk(&all, 5), mk(&all, 6), "seed ignored");
    // off: the model's transform of the frame itself, which is what load_split feeds
    let (xo, to) = mk(&Augment::default(), 5);
    let hw = n * n;
    let mut want = x.clone();
    lightspeed::runtime::transform_input(&cfg, &mut want, 1, hw);
    assert_eq!(xo[..x.len()], want[..]);
    let a = x[3 * hw];
    assert!((to[0] - (1.0 + t[0] / (a + model::DEMOD_EPS)).ln()).abs() < 1e-5);
    // demodulated: rgb / albedo is what the network sees, so a colour permutation of a
    // frame whose rgb = 2 * albedo changes nothing in the transformed rgb
    let mut x2 = x.clone();
    for p in 0..3 * hw {
        x2[p] = 2.0 * x2[3 * hw + p];
    }
    let perm = Augment {
        permute: true,
        ..Augment::default()
    };
    let (xa, _) = augment::batch(
        &perm,
        &cfg,
        &f,
        (&x2, &t),
        &[0, 0, 0, 0, 0, 0],
        (n, n),
        &mut augment::batch_rng(1, 0, 0),
    );
    let v = (1.0f32 + 2.0 * x2[3 * hw] / (x2[3 * hw] + model::DEMOD_EPS)).ln();
    assert!(xa[0] > 0.0 && (xa[..3 * hw].iter().all(|&y| (y - v).abs() < 0.05)));
}

/// `denoise` the plaza sample's view 263 with `model` on `rt` into `out` (PNG only); its
/// 8-bit sRGB pixels.
fn denoise_sample_png(model: &std::path::Path, rt: &str, out: &std::path::Path) -> Vec<u8> {
    let frame = sample_dir().join("view_00263.noisy.exr");
    let (rc, _, err) = run_cli(&[
        "denoise",
        frame.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--model",
        model.to_str().unwrap(),
        "--runtime",
        rt,
        "--format",
        "png",
    ]);
    assert_eq!(rc, 0, "{} on {rt}: {err}", model.display());
    image::open(out.join("view_00263.noisy.png"))
        .unwrap()
        .to_rgb8()
        .into_raw()
}

/// Train with `flags` for 1 + 1 epochs into `DIR/straight`, and again in two parts (phase 1,
/// then resumed with the full schedule) into `DIR/split`; the two must end with the same
/// weights. Returns (straight, split, stdout of the straight run).
fn train_and_resume(
    d: &std::path::Path,
    flags: &[&str],
) -> (std::path::PathBuf, std::path::PathBuf, String) {
    let (straight, split) = (d.join("straight"), d.join("split"));
    let (rc, out, err) = train_cli(
        &straight,
        &[flags, &["--epochs1", "1", "--epochs2", "1"]].concat(),
    );
    assert_eq!(rc, 0, "{err}");
    let (rc, _, err) = train_cli(
        &split,
        &[flags, &["--epochs1", "1", "--epochs2", "0"]].concat(),
    );
    assert_eq!(rc, 0, "{err}");
    let (rc, _, err) = train_cli(
        &split,
        &[flags, &["--epochs1", "1", "--epochs2", "1", "--resume"]].concat(),
    );
    assert_eq!(rc, 0, "{err}");
    let a = std::fs::read(straight.join("model.safetensors")).unwrap();
    let b = std::fs::read(split.join("model.safetensors")).unwrap();
    assert!(
        a == b,
        "{flags:?}: the resumed run differs from the uninterrupted one"
    );
    (straight, split, out)
}

#[test]
fn cli_train_with_demodulation_and_augmentation_resumes_exactly() {
    let d = tempfile::tempdir().unwrap();
    let flags = [
        "--transform",
        "demod",
        "--aug-flips",
        "--aug-permute",
        "--aug-exposure",
        "1",
    ];
    let (straight, split, out) = train_and_resume(d.path(), &flags);
    assert!(out.contains("test PSNR noisy"), "{out}");
    let cfg = std::fs::read_to_string(straight.join("config.json")).unwrap();
    assert!(cfg.contains("\"demod\""), "{cfg}");
    // resuming with other augmentation flags is refused
    let (rc, _, err) = train_cli(&split, &["--transform", "demod", "--resume"]);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("do not match"), "{err}");
    // demodulation without albedo, and a bad exposure range: one line, exit 2
    for bad in [
        &["--transform", "demod", "--features", "rgb,normal"][..],
        &["--aug-exposure=-1"][..],
        &["--aug-exposure", "NaN"][..],
        // a width table that does not fit the depth, or a zero width in it
        &["--depth", "2", "--widths", "4,8"][..],
        &["--widths", "4,0"][..],
        &["--widths", "4,x"][..],
        &["--width", "8", "--widths", "8,16"][..],
        &["--head", "kernel", "--kernel-scales", "5"][..],
        // a pooled pyramid of one scale, or of more scales than the frame halves to
        &["--head", "kernel", "--kernel-pyramid", "pooled"][..],
        &[
            "--head",
            "kernel",
            "--kernel-scales",
            "3",
            "--kernel-pyramid",
            "pooled",
        ][..],
        &["--head", "kernel", "--kernel-pyramid", "wavelet"][..],
        // the albedo detail without the pooled head, without albedo, or recurrent
        &["--head", "kernel", "--albedo-detail"][..],
        &[
            "--head",
            "kernel",
            "--kernel-scales",
            "2",
            "--kernel-pyramid",
            "pooled",
            "--albedo-detail",
            "--features",
            "rgb,normal",
        ][..],
        &[
            "--head",
            "kernel",
            "--kernel-scales",
            "2",
            "--kernel-pyramid",
            "pooled",
            "--albedo-detail",
            "--recurrent",
        ][..],
    ] {
        let (rc, _, err) = train_cli(&d.path().join("bad"), bad);
        assert_eq!(rc, 2, "{bad:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{bad:?}: {err}");
    }
    // the trained demod model exports and denoises a frame, from its ONNX file on tract and
    // from its training folder on candle, to the same image
    let onnx = d.path().join("m.onnx");
    let (rc, _, err) = run_cli(&[
        "export-onnx",
        "--checkpoint",
        straight.to_str().unwrap(),
        "--out",
        onnx.to_str().unwrap(),
    ]);
    assert_eq!(rc, 0, "{err}");
    let mut outs = vec![];
    for (model, rt) in [(&onnx, "tract"), (&straight, "candle")] {
        outs.push(denoise_sample_png(
            model,
            rt,
            &d.path().join(format!("den-{rt}")),
        ));
    }
    let (a, b) = (&outs[0], &outs[1]);
    assert_eq!(a.len(), 64 * 64 * 3);
    assert!(a.iter().any(|&v| v > 0), "black output");
    let dmax = a.iter().zip(b).map(|(x, y)| x.abs_diff(*y)).max().unwrap();
    assert!(dmax <= 2, "tract and candle differ by {dmax} (8-bit sRGB)");
}

/// Hostile configs and checkpoints: one line, exit 2, no panic.
#[test]
fn train_and_export_refuse_broken_configs_and_checkpoints() {
    let d = tempfile::tempdir().unwrap();
    // features without rgb: trains, and the report's noisy baseline is the files' own 1-spp rgb
    // (the one frame loader reads it; the trainer's own loader once left it empty)
    let norgb = d.path().join("norgb");
    let (rc, _, err) = train_cli(
        &norgb,
        &[
            "--features",
            "albedo,normal",
            "--epochs1",
            "1",
            "--epochs2",
            "0",
        ],
    );
    assert_eq!(rc, 0, "{err}");
    let report = std::fs::read_to_string(norgb.join("report.json")).unwrap();
    let r: serde_json::Value = serde_json::from_str(&report).unwrap();
    let noisy = r["test_psnr_noisy"].as_f64().expect("a noisy baseline");
    assert!((5.0..30.0).contains(&noisy), "{report}");
    let resume_norgb = [
        "--features",
        "albedo,normal",
        "--epochs1",
        "2",
        "--epochs2",
        "0",
        "--resume",
    ];
    // a corrupt train_state.json on --resume names the file
    let state = norgb.join("train_state.json");
    let good = std::fs::read(&state).unwrap();
    std::fs::write(&state, b"{ not json").unwrap();
    let (rc, _, err) = train_cli(&norgb, &resume_norgb);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("train_state.json"), "{err}");
    std::fs::write(&state, good).unwrap();
    // --out an existing file
    let file = d.path().join("a-file");
    std::fs::write(&file, b"x").unwrap();
    let (rc, _, err) = train_cli(&file, &["--epochs1", "1", "--epochs2", "0"]);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("exists and is not a folder"), "{err}");
    // a checkpoint without its epoch counter
    std::fs::copy(
        norgb.join("model.safetensors"),
        norgb.join("checkpoint.safetensors"),
    )
    .unwrap();
    let (rc, _, err) = train_cli(&norgb, &resume_norgb);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("no 'meta.epoch' tensor"), "{err}");
    assert_eq!(
        err.lines().filter(|l| l.contains("error")).count(),
        1,
        "{err}"
    );
    // NaN weights: refused by export (and by every loader) instead of written out
    let w = norgb.join("model.safetensors");
    let good_w = std::fs::read(&w).unwrap();
    let mut t = candle_core::safetensors::load(&w, &Device::Cpu).unwrap();
    let (name, v) = t
        .iter()
        .next()
        .map(|(k, v)| (k.clone(), v.clone()))
        .unwrap();
    let nan = v.ones_like().unwrap().affine(f64::NAN, 0.0).unwrap();
    t.insert(name, nan);
    candle_core::safetensors::save(&t, &w).unwrap();
    let (rc, _, err) = run_cli(&[
        "export-onnx",
        "--checkpoint",
        norgb.to_str().unwrap(),
        "--out",
        d.path().join("nan.onnx").to_str().unwrap(),
    ]);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("non-finite value"), "{err}");
    assert!(!d.path().join("nan.onnx").exists());
    std::fs::write(&w, good_w).unwrap();
    // config.json out of range: refused at once, not after minutes of allocation
    for (field, value, want) in [
        ("\"depth\": 1", "\"depth\": 40", "depth must be 1..=4"),
        ("\"width\": 4", "\"width\": 0", "width must be 1..=1024"),
        // the feature list is parsed when the config is read, not on every later use
        (
            "\"features\": \"",
            "\"features\": \"glow,",
            "unknown feature 'glow'",
        ),
        (
            "\"width\": 4",
            "\"width\": 4, \"head\": \"bogus\"",
            "unknown variant `bogus`",
        ),
        (
            "\"width\": 4",
            "\"width\": 4, \"head\": \"kernel\", \"kernel_size\": 4",
            "kernel size must be odd and 3..=15, got 4",
        ),
        (
            "\"width\": 4",
            "\"width\": 4, \"head\": \"kernel\"",
            "the kernel head averages the noisy rgb",
        ),
    ] {
        let cfg = norgb.join("config.json");
        let text = std::fs::read_to_string(&cfg).unwrap();
        assert!(text.contains(field), "{text}");
        std::fs::write(&cfg, text.replace(field, value)).unwrap();
        let (rc, _, err) = run_cli(&[
            "export-onnx",
            "--checkpoint",
            norgb.to_str().unwrap(),
            "--out",
            d.path().join("x.onnx").to_str().unwrap(),
        ]);
        assert_eq!(rc, 2, "{value}: {err}");
        assert!(err.contains(want), "{value}: {err}");
        std::fs::write(&cfg, text).unwrap();
    }
}

/// Demodulation and its inverse round-trip (to 1e-5 relative), zero and negative albedos
/// included: those divide and multiply by ε alone.
#[test]
fn demodulation_round_trips_including_zero_albedo() {
    for &albedo in &[0.0f32, -0.3, 1e-4, 0.02, 0.5, 1.0, 3.0] {
        for &v in &[0.0f32, 1e-3, 0.18, 1.0, 7.5, 256.0] {
            let y = model::transform_in(Transform::Demod, v, albedo);
            let back = model::transform_out_value(Transform::Demod, y, albedo);
            assert!(
                (back - v).abs() <= 1e-5 * v.max(1.0),
                "albedo {albedo}, radiance {v}: {back}"
            );
            // the network sees radiance over (albedo + ε), ε where the albedo is 0 or less
            let want = (1.0 + v / (albedo.max(0.0) + model::DEMOD_EPS)).ln();
            assert!((y - want).abs() <= 1e-5 * want.max(1.0), "{y} vs {want}");
        }
    }
}

/// `lightspeed study`: two tiny runs on the committed sample give a two-row table, plot and
/// JSON; an interrupted run resumes from its checkpoint, finished ones are not retrained; bad
/// plans are one line and exit 2.
#[test]
fn study_tables_two_runs_and_resumes() {
    let d = tempfile::tempdir().unwrap();
    let plan = d.path().join("plan.json");
    let held = sample_dir().parent().unwrap().join("random-test60");
    std::fs::write(
        &plan,
        serde_json::json!({
            "data": sample_dir(),
            "held_out": [held],
            "schedule": {"epochs1": 1, "epochs2": 1, "batch": 8, "max_train_views": 16,
                         "lr_decay": "cosine"},
            "runs": [
                {"name": "log", "width": 4},
                {"name": "dem", "width": 4, "transform": "demod", "aug_flips": true,
                 "phase2": false}
            ]
        })
        .to_string(),
    )
    .unwrap();
    let out = d.path().join("study");
    let args = [
        "study",
        "--plan",
        plan.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    let (rc, table, err) = run_cli(&args);
    assert_eq!(rc, 0, "{err}");
    let rows: Vec<&str> = table
        .lines()
        .filter(|l| l.starts_with("| log |") || l.starts_with("| dem |"))
        .collect();
    assert_eq!(rows.len(), 2, "{table}");
    assert!(table.contains("random-test60 PSNR"), "{table}");
    for f in ["study.md", "study.json", "study.png"] {
        assert!(out.join(f).is_file(), "missing {f}");
    }
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("study.json")).unwrap()).unwrap();
    assert_eq!(json["rows"].as_array().unwrap().len(), 2);
    assert!(json["rows"][1]["scores"][1]["psnr_db"].as_f64().unwrap() > 0.0);
    // each run's int8 export (calibrated on the sample's training frames) is scored on the
    // test split by an int8 runtime, close to the trained model, and timed beside fp32
    for r in json["rows"].as_array().unwrap() {
        let q = &r["int8_test"];
        let set = q["set"].as_str().unwrap_or_default();
        assert!(
            set == "test, int8 on openvino" || set == "test, int8 on ort",
            "{r}"
        );
        let (p8, p32) = (
            q["psnr_db"].as_f64().unwrap(),
            r["scores"][1]["psnr_db"].as_f64().unwrap(),
        );
        assert!((p8 - p32).abs() < 1.0, "int8 {p8} dB, fp32 {p32} dB");
        let rt = r["runtime"].as_str().unwrap();
        assert!(
            [
                "tract",
                "ort",
                "openvino",
                "openvino bf16",
                "ort int8",
                "openvino int8"
            ]
            .contains(&rt),
            "{rt}"
        );
    }
    assert!(table.contains("test PSNR, int8"), "{table}");
    // the schedule's decay reaches every run; "phase2": false trains both epochs in phase 1
    let tc = |run: &str| -> serde_json::Value {
        let p = out.join(format!("runs/{run}/train_config.json"));
        serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
    };
    for (run, e1, e2) in [("log", 1, 1), ("dem", 2, 0)] {
        let c = tc(run);
        assert_eq!(c["epochs_phase1"], e1, "{run}: {c}");
        assert_eq!(c["epochs_phase2"], e2, "{run}: {c}");
        assert_eq!(c["lr_decay"], "cosine", "{run}: {c}");
    }
    // an interrupted second run (no report yet): resumed, the first not retrained
    let weights = std::fs::read(out.join("runs/log/model.safetensors")).unwrap();
    std::fs::remove_file(out.join("runs/dem/study_row.json")).unwrap();
    std::fs::remove_file(out.join("runs/dem/report.json")).unwrap();
    let (rc, _, err) = run_cli(&args);
    assert_eq!(rc, 0, "{err}");
    assert!(
        err.contains("run 1/2 log: done") && err.contains("dem (resuming)"),
        "{err}"
    );
    assert_eq!(
        std::fs::read(out.join("runs/log/model.safetensors")).unwrap(),
        weights
    );
    // the report of the finished study: its table's numbers are study.json's, the plot inline
    let rep = d.path().join("report");
    let mut with_report = args.to_vec();
    with_report.extend(["--report", rep.to_str().unwrap()]);
    let (rc, _, err) = run_cli(&with_report);
    assert_eq!(rc, 0, "{err}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rep.join("report.json")).unwrap()).unwrap();
    let study: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("study.json")).unwrap()).unwrap();
    assert_eq!(report, study);
    // per run: MFLOP, frames/s, train s, PSNR / SSIM / FLIP of val, test and random-test60,
    // and the int8 export's test PSNR
    assert_eq!(check_report(&rep, 1, &report), 2 * (4 + 3 * 3));
    std::fs::write(rep.join("mine.txt"), "x").unwrap();
    let (rc, _, err) = run_cli(&with_report);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("holds mine.txt"), "{err}");
    // with OIDN's quality on the test split (oidn_baseline.py), the finished study times OIDN,
    // adds its rows and plots test PSNR against frames/s; the runs are not retrained
    // OIDN's scores on one split of the sample, by oidn_baseline.py
    let oidn_on = |split: &str| {
        let f = d.path().join(format!("oidn_{split}.json"));
        let (rc, _, err) = common::run_check_python(
            "python_check/oidn_baseline.py",
            &[
                sample_dir().to_str().unwrap(),
                "--split",
                split,
                "--out",
                f.to_str().unwrap(),
            ],
        );
        assert_eq!(rc, 0, "{err}");
        f
    };
    let oidn = oidn_on("test");
    let mut p: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&plan).unwrap()).unwrap();
    p["oidn"] = serde_json::json!(oidn);
    std::fs::write(&plan, p.to_string()).unwrap();
    let (rc, table, err) = run_cli(&args);
    assert_eq!(rc, 0, "{err}");
    assert!(err.contains("run 2/2 dem: done"), "{err}");
    let md = std::fs::read_to_string(out.join("study.md")).unwrap();
    for q in ["| OIDN fast |", "| OIDN high |"] {
        assert!(md.contains(q), "{md}");
    }
    assert!(table.contains("| log |"), "{table}");
    assert!(out.join("pareto.png").is_file());
    let points: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("oidn.json")).unwrap()).unwrap();
    assert!(
        points[0]["frames_per_s"].as_f64().unwrap() > 0.0,
        "{points}"
    );
    // a rerun that times no run keeps OIDN's timing too: the plot's points stay one timing
    let (rc, _, err) = run_cli(&args);
    assert_eq!(rc, 0, "{err}");
    assert!(err.contains("OIDN's timing kept"), "{err}");
    let again: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("oidn.json")).unwrap()).unwrap();
    assert_eq!(again, points);
    // an OIDN file of another split is refused, naming it
    let val = oidn_on("val");
    p["oidn"] = serde_json::json!(val);
    std::fs::write(&plan, p.to_string()).unwrap();
    let (rc, _, err) = run_cli(&args);
    assert_eq!(rc, 2, "{err}");
    assert!(
        err.contains("oidn_val.json") && err.contains("val split"),
        "{err}"
    );
    // bad plans
    for (text, want) in [
        (
            r#"{"data": ".", "schedule": {}, "runs": [{"name": "a", "widht": 4}]}"#,
            "unknown field",
        ),
        (
            r#"{"data": ".", "schedule": {}, "runs": [{"name": "a"}, {"name": "a"}]}"#,
            "listed twice",
        ),
        (
            r#"{"data": ".", "schedule": {}, "runs": [{"name": "../x"}]}"#,
            "run name",
        ),
        (
            r#"{"data": ".", "schedule": {}, "runs": [{"name": "a", "transform": "sqrt"}]}"#,
            "unknown variant",
        ),
        (
            r#"{"data": ".", "schedule": {"lr_decay": "linear"}, "runs": [{"name": "a"}]}"#,
            "unknown variant",
        ),
        (
            r#"{"data": ".", "schedule": {}, "runs": [{"name": "a", "depth": 3, "width": 8, "widths": [8, 16]}]}"#,
            "run 'a': widths [8, 16] has 2 entries; depth 3 needs 4",
        ),
        (
            r#"{"data": ".", "schedule": {}, "runs": [{"name": "b", "width": 8, "widths": [4, 16]}]}"#,
            "run 'b': widths [4, 16] starts at 4 but width is 8",
        ),
        (
            r#"{"data": ".", "schedule": {}, "runs": [{"name": "c", "head": "kernel", "kernel_scales": 3, "kernel_pyramid": "pooled"}]}"#,
            "run 'c': kernel pyramid 'pooled' filters scale s at 1/2^s resolution",
        ),
    ] {
        std::fs::write(&plan, text).unwrap();
        let (rc, _, err) = run_cli(&args);
        assert_eq!(rc, 2, "{text}: {err}");
        assert!(
            err.contains(want) && err.trim().lines().count() == 1,
            "{text}: {err}"
        );
    }
    // a dataset without held-out views
    let flat = d.path().join("flat");
    std::fs::create_dir(&flat).unwrap();
    std::fs::copy(
        sample_dir().join("view_00263.noisy.exr"),
        flat.join("a.noisy.exr"),
    )
    .unwrap();
    std::fs::write(
        &plan,
        serde_json::json!({"data": flat, "schedule": {}, "runs": [{"name": "a"}]}).to_string(),
    )
    .unwrap();
    let (rc, _, err) = run_cli(&args);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("no val views"), "{err}");
}

/// `train --head kernel` end to end as a user runs it: trains with demodulation, resumes to the
/// same weights, exports fp32 and fp16, and denoises a frame on tract, ONNX Runtime and candle
/// (from the training folder) to the same image; bad head flags exit 2 with one line.
#[test]
fn cli_train_kernel_head_end_to_end() {
    let d = tempfile::tempdir().unwrap();
    let flags = [
        "--transform",
        "demod",
        "--head",
        "kernel",
        "--kernel-size",
        "3",
        "--kernel-dilation",
        "2",
    ];
    let (straight, split, out) = train_and_resume(d.path(), &flags);
    assert!(out.contains("test PSNR noisy"), "{out}");
    let cfg = std::fs::read_to_string(straight.join("config.json")).unwrap();
    assert!(cfg.contains("\"head\": \"kernel\""), "{cfg}");
    // a checkpoint trained with another head is not resumed with these flags
    let (rc, _, err) = train_cli(&split, &["--transform", "demod", "--resume"]);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("do not match"), "{err}");
    let mut outs = vec![];
    for p in ["fp32", "fp16"] {
        let onnx = d.path().join(format!("k-{p}.onnx"));
        let (rc, _, err) = run_cli(&[
            "export-onnx",
            "--checkpoint",
            straight.to_str().unwrap(),
            "--out",
            onnx.to_str().unwrap(),
            "--precision",
            p,
        ]);
        assert_eq!(rc, 0, "{err}");
        let mut runs: Vec<(&std::path::Path, &str)> = vec![(&onnx, "tract"), (&onnx, "ort")];
        if p == "fp32" {
            runs.push((&straight, "candle"));
        }
        for (model, rt) in runs {
            let o = d.path().join(format!("den-{p}-{rt}"));
            outs.push((format!("{p} {rt}"), denoise_sample_png(model, rt, &o)));
        }
    }
    let (_, a) = &outs[0];
    assert_eq!(a.len(), 64 * 64 * 3);
    assert!(a.iter().any(|&v| v > 0), "black output");
    for (name, b) in &outs[1..] {
        let dmax = a.iter().zip(b).map(|(x, y)| x.abs_diff(*y)).max().unwrap();
        let tol = if name.starts_with("fp16") { 6 } else { 2 };
        assert!(
            dmax <= tol,
            "{name} differs from fp32 tract by {dmax} (8-bit sRGB)"
        );
    }
    for bad in [
        &["--head", "bogus"][..],
        &["--head", "kernel", "--kernel-size", "4"][..],
        &["--head", "kernel", "--kernel-size", "0"][..],
        &["--head", "kernel", "--kernel-size", "17"][..],
        &["--head", "kernel", "--kernel-dilation", "0"][..],
        &["--head", "kernel", "--features", "albedo,normal"][..],
    ] {
        let (rc, _, err) = train_cli(&d.path().join("bad"), bad);
        assert_eq!(rc, 2, "{bad:?}: {err}");
        assert!(
            !d.path().join("bad").exists(),
            "{bad:?} left an output folder"
        );
        if bad[1] != "bogus" {
            assert_eq!(err.trim().lines().count(), 1, "{bad:?}: {err}");
        }
    }
}

/// `train --init`: a run started from a trained folder (or its `.safetensors`) begins at its
/// weights, not the seeded initialisation; the config records where it started; a mismatched
/// architecture, an ONNX file and a missing path are one line each, exit 2.
#[test]
fn cli_train_init_starts_from_a_trained_model() {
    let d = tempfile::tempdir().unwrap();
    let (base, tuned, fresh) = (
        d.path().join("base"),
        d.path().join("tuned"),
        d.path().join("fresh"),
    );
    let (rc, _, err) = train_cli(&base, &["--epochs1", "2", "--epochs2", "0"]);
    assert_eq!(rc, 0, "{err}");
    let weights = |dir: &std::path::Path| {
        let t =
            candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu).unwrap();
        let mut v: Vec<(String, Vec<f32>)> = t
            .into_iter()
            .filter(|(k, _)| !k.contains("running"))
            .map(|(k, t)| (k, t.flatten_all().unwrap().to_vec1::<f32>().unwrap()))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    let max_diff = |a: &[(String, Vec<f32>)], b: &[(String, Vec<f32>)]| {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .flat_map(|((ka, va), (kb, vb))| {
                assert_eq!(ka, kb);
                va.iter().zip(vb).map(|(x, y)| (x - y).abs())
            })
            .fold(0f32, f32::max)
    };
    // a nearly zero learning rate: the tuned weights stay where --init put them
    for (out, init) in [
        (tuned.clone(), base.clone()),
        (d.path().join("tuned-file"), base.join("model.safetensors")),
    ] {
        let (rc, out_s, err) = train_cli(
            &out,
            &[
                "--epochs1",
                "1",
                "--epochs2",
                "0",
                "--lr",
                "1e-9",
                "--init",
                init.to_str().unwrap(),
            ],
        );
        assert_eq!(rc, 0, "{err}");
        assert!(out_s.contains("test PSNR"), "{out_s}");
        let diff = max_diff(&weights(&base), &weights(&out));
        assert!(
            diff < 1e-5,
            "--init {}: weights moved by {diff}",
            init.display()
        );
        let cfg = std::fs::read_to_string(out.join("train_config.json")).unwrap();
        assert!(cfg.contains("\"init\""), "{cfg}");
    }
    // without --init the same flags start from the seeded initialisation, far from base
    let (rc, _, err) = train_cli(
        &fresh,
        &["--epochs1", "1", "--epochs2", "0", "--lr", "1e-9"],
    );
    assert_eq!(rc, 0, "{err}");
    assert!(max_diff(&weights(&base), &weights(&fresh)) > 1e-3);
    let cfg = std::fs::read_to_string(fresh.join("train_config.json")).unwrap();
    assert!(!cfg.contains("\"init\""), "{cfg}");

    let onnx = d.path().join("base.onnx");
    std::fs::write(&onnx, b"not read").unwrap();
    let nope = d.path().join("nope");
    let cases: [(&[&str], &str); 3] = [
        (
            &["--width", "8", "--init", base.to_str().unwrap()],
            "--width 4",
        ),
        (&["--init", onnx.to_str().unwrap()], "not a training folder"),
        (
            &["--init", nope.to_str().unwrap()],
            "no such file or folder",
        ),
    ];
    for (i, (extra, want)) in cases.iter().enumerate() {
        let out = d.path().join(format!("bad{i}"));
        let (rc, _, err) = train_cli(&out, extra);
        assert_eq!(rc, 2, "{extra:?}: {err}");
        assert!(
            err.contains(want) && err.lines().count() == 1,
            "{extra:?}: {err}"
        );
        assert!(!out.join("checkpoint.safetensors").exists());
    }
}

/// `train --init` from a pooled kernel head with 5×5 taps into one with 3×3: the trunk is the
/// trained one and the head's rows are the centre taps of each scale, then the blend and
/// detail logits; the other way round (a larger kernel) is refused in one line, exit 2.
#[test]
fn init_narrows_a_pooled_kernel_head_to_its_centre_taps() {
    let d = tempfile::tempdir().unwrap();
    let (base, narrow) = (d.path().join("k5"), d.path().join("k3"));
    let arch = |k: &'static str| -> Vec<&'static str> {
        vec![
            "--depth",
            "2",
            "--head",
            "kernel",
            "--kernel-size",
            k,
            "--kernel-scales",
            "3",
            "--kernel-pyramid",
            "pooled",
            "--albedo-detail",
            "--epochs2",
            "0",
        ]
    };
    let mut a = arch("5");
    a.extend(["--epochs1", "1"]);
    let (rc, _, err) = train_cli(&base, &a);
    assert_eq!(rc, 0, "{err}");
    let b = base.to_str().unwrap();
    let mut a = arch("3");
    a.extend(["--epochs1", "1", "--lr", "1e-9", "--init", b]);
    let (rc, _, err) = train_cli(&narrow, &a);
    assert_eq!(rc, 0, "{err}");
    let load = |dir: &std::path::Path| {
        candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu).unwrap()
    };
    let (t5, t3) = (load(&base), load(&narrow));
    let v = |t: &candle_core::Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let close = |x: &[f32], y: &[f32]| {
        x.len() == y.len() && x.iter().zip(y).all(|(p, q)| (p - q).abs() < 1e-5)
    };
    for (name, t) in &t3 {
        if name.starts_with("head.") || name.contains("running") {
            continue;
        }
        assert!(close(&v(t), &v(&t5[name])), "{name} is not the trained one");
    }
    // 3 scales × 9 taps, 3 blend logits, 1 detail logit; from 3 × 25 + 3 + 1 rows
    let keep = lightspeed::train::centre_tap_rows(5, 3, 3, 79);
    assert_eq!(keep.len(), 31);
    assert_eq!(&keep[..9], &[6, 7, 8, 11, 12, 13, 16, 17, 18]);
    assert_eq!(&keep[9..12], &[31, 32, 33]);
    assert_eq!(&keep[27..], &[75, 76, 77, 78]);
    let w5 = t5["head.weight"].dims()[1];
    for name in ["head.weight", "head.bias"] {
        let (big, small) = (v(&t5[name]), v(&t3[name]));
        let per = if name == "head.weight" { w5 } else { 1 };
        let want: Vec<f32> = keep
            .iter()
            .flat_map(|&r| big[r as usize * per..(r as usize + 1) * per].to_vec())
            .collect();
        assert!(close(&small, &want), "{name}: not the centre taps' rows");
    }
    // widening the kernels has no taps to start from
    let mut a = arch("7");
    a.extend(["--epochs1", "1", "--init", b]);
    let out = d.path().join("k7");
    let (rc, _, err) = train_cli(&out, &a);
    assert_eq!(rc, 2, "{err}");
    assert!(
        err.contains("its architecture is not the one") && err.lines().count() == 1,
        "{err}"
    );
}

/// `train --init` from a model without a stem into one with a stem wider than its level 0:
/// the layer after the stem keeps the trained weights on its first input channels and starts
/// at zero on the new ones; every other trained layer is kept as it is. A stem narrower than
/// level 0 is refused in one line, exit 2.
#[test]
fn init_widens_the_layer_after_a_wider_stem() {
    let d = tempfile::tempdir().unwrap();
    let (base, wide) = (d.path().join("plain"), d.path().join("stem"));
    let arch = |widths: &'static str| -> Vec<&'static str> {
        vec![
            "--depth",
            "2",
            "--widths",
            widths,
            "--head",
            "kernel",
            "--kernel-size",
            "3",
            "--kernel-scales",
            "2",
            "--kernel-pyramid",
            "pooled",
            "--epochs2",
            "0",
            "--epochs1",
            "1",
        ]
    };
    let (rc, _, err) = train_cli(&base, &arch("4,6,8"));
    assert_eq!(rc, 0, "{err}");
    let b = base.to_str().unwrap();
    let mut a = arch("10,6,8");
    a.extend(["--stem", "--lr", "1e-9", "--init", b]);
    let (rc, _, err) = train_cli(&wide, &a);
    assert_eq!(rc, 0, "{err}");
    let load = |dir: &std::path::Path| {
        candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu).unwrap()
    };
    let (tp, ts) = (load(&base), load(&wide));
    let v = |t: &candle_core::Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let close = |x: &[f32], y: &[f32]| {
        x.len() == y.len() && x.iter().zip(y).all(|(p, q)| (p - q).abs() < 1e-5)
    };
    let w = &ts["enc1.conv1.weight"];
    assert_eq!(w.dims(), &[6, 10, 3, 3]);
    let trained = w.narrow(1, 0, 4).unwrap().contiguous().unwrap();
    assert!(close(&v(&trained), &v(&tp["enc1.conv1.weight"])));
    let new = w.narrow(1, 4, 6).unwrap().contiguous().unwrap();
    assert!(
        v(&new).iter().all(|x| x.abs() < 1e-6),
        "the new input channels start at 0"
    );
    for (name, t) in &ts {
        if name.starts_with("stem.") || name.starts_with("head.") || name.contains("running") {
            continue;
        }
        if name != "enc1.conv1.weight" {
            assert!(close(&v(t), &v(&tp[name])), "{name} is not the trained one");
        }
    }
    // a stem narrower than the trained level 0
    let mut a = arch("2,6,8");
    a.extend(["--stem", "--init", b]);
    let (rc, _, err) = train_cli(&d.path().join("narrow"), &a);
    assert_eq!(rc, 2, "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
}

/// `--lr-decay cosine`: `--lr` through phase 1, then down a half cosine to 1 % over phase 2
/// (over phase 1 without a phase 2); recorded in the config, and a resume with another
/// schedule is refused.
#[test]
fn lr_decay_cosine_follows_its_schedule() {
    use lightspeed::train::{LrDecay, TrainConfig, COSINE_FLOOR};
    let mut cfg = TrainConfig {
        data: "x".into(),
        model: tiny(),
        alpha: 1.0,
        ssim_weight: 0.0,
        epochs_phase1: 3,
        epochs_phase2: 5,
        lr: 0.002,
        batch: 8,
        seed: 0,
        max_train_views: 0,
        augment: Default::default(),
        lr_decay: LrDecay::Constant,
        temporal_weight: 0.0,
        init: None,
    };
    assert!((0..8).all(|e| cfg.lr_at(e) == 0.002));
    cfg.lr_decay = LrDecay::Cosine;
    let lr: Vec<f64> = (0..8).map(|e| cfg.lr_at(e)).collect();
    assert!(lr[..3].iter().all(|&l| l == 0.002), "{lr:?}");
    assert!(
        (lr[3] - 0.002).abs() < 1e-15,
        "phase 2 starts at --lr: {lr:?}"
    );
    assert!(lr[3..].windows(2).all(|w| w[1] < w[0]), "{lr:?}");
    let last = 0.002
        * (COSINE_FLOOR + (1.0 - COSINE_FLOOR) * 0.5 * (1.0 + (0.8 * std::f64::consts::PI).cos()));
    assert!(
        (lr[7] - last).abs() < 1e-12 && lr[7] > 0.002 * COSINE_FLOOR,
        "{lr:?}"
    );
    cfg.epochs_phase2 = 0;
    assert!(cfg.lr_at(0) == 0.002 && cfg.lr_at(2) < cfg.lr_at(1) && cfg.lr_at(1) < 0.002);

    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("cos");
    let (rc, _, err) = train_cli(
        &out,
        &["--epochs1", "1", "--epochs2", "1", "--lr-decay", "cosine"],
    );
    assert_eq!(rc, 0, "{err}");
    let text = std::fs::read_to_string(out.join("train_config.json")).unwrap();
    assert!(text.contains("\"lr_decay\": \"cosine\""), "{text}");
    let (rc, _, err) = train_cli(&out, &["--epochs1", "1", "--epochs2", "2", "--resume"]);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("do not match"), "{err}");
    let (rc, _, err) = train_cli(&out, &["--lr-decay", "linear"]);
    assert_eq!(rc, 2, "{err}");
}

/// The defaults have one source: a plan's run that leaves every field out is
/// `ModelConfig::default()` + `Recipe::default()`, its schedule `Schedule::default()`, and
/// `train --help` shows the same values. Every committed plan reads, and written back and read
/// again it is byte-identical; a key no struct has is refused by name.
#[test]
fn defaults_have_one_source_and_plans_round_trip() {
    use lightspeed::model::ModelConfig;
    use lightspeed::study::Plan;
    use lightspeed::train::{Recipe, Schedule};
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("plan.json");
    std::fs::write(&p, r#"{"data": "x", "runs": [{"name": "a"}]}"#).unwrap();
    let plan = Plan::read(&p).unwrap();
    assert_eq!(plan.schedule, Schedule::default());
    assert_eq!(plan.runs[0].model, ModelConfig::default());
    assert_eq!(plan.runs[0].recipe, Recipe::default());
    assert!(plan.runs[0].phase2);
    let (rc, help, _) = run_cli(&["train", "--help"]);
    assert_eq!(rc, 0);
    let (m, s, r) = (
        ModelConfig::default(),
        Schedule::default(),
        Recipe::default(),
    );
    for (flag, v) in [
        ("--depth", m.depth.to_string()),
        ("--width", m.width.to_string()),
        ("--features", m.features.to_string()),
        ("--kernel-size", m.kernel_size.to_string()),
        ("--epochs1", s.epochs1.to_string()),
        ("--epochs2", s.epochs2.to_string()),
        ("--lr", s.lr.to_string()),
        ("--batch", s.batch.to_string()),
        ("--alpha", r.alpha.to_string()),
    ] {
        let block = help.split(&format!("{flag} ")).nth(1).unwrap_or_default();
        let block = block.split("\n  -").next().unwrap_or_default();
        assert!(
            block.contains(&format!("[default: {v}]")),
            "{flag}: want default {v}: {block}"
        );
    }
    // the committed plans
    let studies = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("studies");
    let mut n = 0;
    for e in std::fs::read_dir(&studies).unwrap() {
        let f = e.unwrap().path();
        if f.extension().is_none_or(|x| x != "json") {
            continue;
        }
        let name = f.file_name().unwrap().to_string_lossy().into_owned();
        if let Some(stem) = name.strip_suffix(".result.json") {
            // a study's own output ({plan, rows}, as `study` writes it), kept beside its plan:
            // the plan it records is the committed one
            let doc: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&f).unwrap()).unwrap();
            std::fs::write(&p, serde_json::to_string_pretty(&doc["plan"]).unwrap()).unwrap();
            let recorded = Plan::read(&p).unwrap_or_else(|e| panic!("{}: plan: {e}", f.display()));
            let committed = Plan::read(&studies.join(format!("{stem}.json"))).unwrap();
            assert_eq!(recorded.runs, committed.runs, "{}", f.display());
            assert!(doc["rows"]
                .as_array()
                .is_some_and(|r| r.len() == committed.runs.len()));
            continue;
        }
        let plan = Plan::read(&f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        let once = serde_json::to_string_pretty(&plan).unwrap();
        std::fs::write(&p, &once).unwrap();
        let again = Plan::read(&p).unwrap();
        assert_eq!(serde_json::to_string_pretty(&again).unwrap(), once);
        assert_eq!(again.runs, plan.runs, "{}", f.display());
        n += 1;
    }
    assert!(n >= 3, "{n} plans in studies/");
    // a key none of the structs has, in a run and in the schedule
    for (text, want) in [
        (
            r#"{"data": "x", "runs": [{"name": "a", "kernel_sise": 7}]}"#,
            "run 'a': unknown field `kernel_sise`",
        ),
        (
            r#"{"data": "x", "schedule": {"epochs": 3}, "runs": [{"name": "a"}]}"#,
            "unknown field `epochs`",
        ),
        (
            r#"{"data": "x", "runs": [{"name": "a", "alpha": 2}]}"#,
            "run 'a': alpha must be in [0, 1], got 2",
        ),
        (
            r#"{"data": "x", "schedule": {"batch": 1}, "runs": [{"name": "a"}]}"#,
            "schedule: batch must be at least 2",
        ),
    ] {
        std::fs::write(&p, text).unwrap();
        let err = Plan::read(&p).unwrap_err().to_string();
        assert!(err.contains(want), "{text}: {err}");
    }
    // train's flags word the same checks as flags
    let out = d.path().join("t");
    for (flags, want) in [
        (["--alpha", "2"], "--alpha must be in [0, 1], got 2"),
        (["--lr", "0"], "--lr must be positive, got 0"),
        (["--ssim-weight", "11"], "--ssim-weight must be in [0, 10]"),
    ] {
        let (rc, _, err) = train_cli(&out, &flags);
        assert_eq!(rc, 2, "{flags:?}: {err}");
        assert!(err.contains(want), "{flags:?}: {err}");
    }
}

/// The multi-scale model as a user trains it: `--depth 2 --widths 4,6,8` with a three-scale
/// pooled kernel pyramid (and again with the albedo detail) trains, resumes to the same
/// weights, writes the table and the pyramid into its config, exports, and denoises a frame
/// on tract and from its folder on candle to the same image; a resume with another table is
/// refused.
#[test]
fn cli_train_multi_scale_end_to_end() {
    for detail in [false, true] {
        multi_scale_end_to_end(detail);
    }
}

fn multi_scale_end_to_end(detail: bool) {
    let d = tempfile::tempdir().unwrap();
    let extra: &[&str] = if detail { &["--albedo-detail"] } else { &[] };
    let flags = [
        "--depth",
        "2",
        "--widths",
        "4,6,8",
        "--head",
        "kernel",
        "--kernel-size",
        "3",
        "--kernel-scales",
        "3",
        "--kernel-pyramid",
        "pooled",
    ];
    let flags = [&flags[..], extra].concat();
    let (straight, split, _) = train_and_resume(d.path(), &flags);
    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(straight.join("config.json")).unwrap())
            .unwrap();
    assert_eq!(cfg["widths"], serde_json::json!([4, 6, 8]), "{cfg}");
    assert_eq!(cfg["width"], 4, "{cfg}");
    assert_eq!(cfg["kernel_pyramid"], "pooled", "{cfg}");
    assert_eq!(cfg.get("albedo_detail").is_some(), detail, "{cfg}");
    let (rc, _, err) = train_cli(
        &split,
        &[
            &flags[..2],
            &["--widths", "4,8,8"],
            &flags[4..],
            &["--resume"],
        ]
        .concat(),
    );
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("do not match"), "{err}");
    let onnx = d.path().join("ms.onnx");
    let (rc, out, err) = run_cli(&[
        "export-onnx",
        "--checkpoint",
        straight.to_str().unwrap(),
        "--out",
        onnx.to_str().unwrap(),
    ]);
    assert_eq!(rc, 0, "{err}");
    assert!(out.contains("widths 4,6,8"), "{out}");
    assert!(out.contains("3 scales pooled"), "{out}");
    assert_eq!(out.contains("albedo detail"), detail, "{out}");
    let a = denoise_sample_png(&onnx, "tract", &d.path().join("t"));
    let b = denoise_sample_png(&straight, "candle", &d.path().join("c"));
    let diff = a.iter().zip(&b).map(|(x, y)| x.abs_diff(*y)).max().unwrap();
    assert!(diff <= 1, "tract and candle differ by {diff} levels");
}

/// `--init` checks the architecture, and where the aux come from is not architecture: the
/// default (trained on 1-spp aux) may be fine-tuned with `--aux clean`; another width may not.
#[test]
fn init_takes_the_same_architecture_with_the_other_aux_source() {
    use lightspeed::data::AuxSource;
    let base = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/mixed-k9s2-w32");
    let cfg = lightspeed::checkpoint::read_config(&base).unwrap();
    assert_eq!(cfg.features.1, AuxSource::Noisy);
    let clean = ModelConfig {
        features: cfg.features.with_aux(AuxSource::Clean),
        ..cfg.clone()
    };
    assert!(lightspeed::train::resolve_init(&base, &clean).is_ok());
    let narrow = ModelConfig {
        width: cfg.width / 2,
        ..clean
    };
    let e = lightspeed::train::resolve_init(&base, &narrow)
        .unwrap_err()
        .to_string();
    assert!(e.contains("its architecture is not the one"), "{e}");
}
