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
        features: "rgb,albedo,roughness,normal".into(),
        transform: Transform::Log1p,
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
        let l = loss::phase1(&net.forward_t(&x, true).unwrap(), &t, 0.5).unwrap();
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
    let again = lightspeed::train::load_model(dir.path(), &Device::Cpu).unwrap();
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
    if !extra.contains(&"--width") {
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
        "x",
        "--depth",
        "3",
    ]);
    assert_eq!(rc, 2, "{err}");
}
