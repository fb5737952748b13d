//! `lightspeed denoise` end to end with a freshly trained tiny model, and its bad-input errors.

mod common;

use std::path::Path;

use common::*;

fn tiny_model(dir: &Path) {
    let sample = sample_dir();
    let (rc, _, err) = run_cli(&[
        "train",
        "--data",
        sample.to_str().unwrap(),
        "--out",
        dir.to_str().unwrap(),
        "--width",
        "4",
        "--batch",
        "8",
        "--epochs1",
        "1",
        "--epochs2",
        "0",
        "--max-train-views",
        "8",
    ]);
    assert_eq!(rc, 0, "{err}");
}

#[test]
fn denoises_the_sample_to_exr_and_png() {
    let d = tempfile::tempdir().unwrap();
    let model = d.path().join("model");
    tiny_model(&model);
    let out = d.path().join("out");
    let (rc, stdout, err) = run_cli(&[
        "denoise",
        sample_dir().to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--model",
        model.to_str().unwrap(),
    ]);
    assert_eq!(rc, 0, "{err}");
    assert!(
        stdout.contains("denoised 48 frames") && stdout.contains("noisy"),
        "{stdout}"
    );
    let names: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    assert_eq!(names.len(), 96, "{names:?}");
    assert!(names.iter().all(|n| !n.contains(".tmp")));
    // the EXR holds linear R, G, B; the PNG is 64x64 sRGB
    let exr_path = out.join(names.iter().find(|n| n.ends_with(".exr")).unwrap());
    let img = exr::prelude::read_first_flat_layer_from_file(&exr_path).unwrap();
    let chans: Vec<String> = img
        .layer_data
        .channel_data
        .list
        .iter()
        .map(|c| c.name.to_string())
        .collect();
    assert_eq!(chans, vec!["B", "G", "R"]);
    assert_eq!((img.layer_data.size.x(), img.layer_data.size.y()), (64, 64));
    for c in &img.layer_data.channel_data.list {
        assert!(c
            .sample_data
            .values_as_f32()
            .all(|v| v.is_finite() && v >= 0.0));
    }
    let png = image::open(exr_path.with_extension("png")).unwrap();
    assert_eq!((png.width(), png.height()), (64, 64));
    // --format png only
    let out2 = d.path().join("out2");
    let one = sample_dir().join(exr_path.file_name().unwrap());
    let (rc, _, err) = run_cli(&[
        "denoise",
        one.to_str().unwrap(),
        "--out",
        out2.to_str().unwrap(),
        "--model",
        model.to_str().unwrap(),
        "--format",
        "png",
    ]);
    assert_eq!(rc, 0, "{err}");
    assert_eq!(std::fs::read_dir(&out2).unwrap().count(), 1);
}

#[test]
fn bad_input_exits_2_and_writes_nothing() {
    let d = tempfile::tempdir().unwrap();
    let model = d.path().join("model");
    tiny_model(&model);
    let m = model.to_str().unwrap();
    let out = d.path().join("out");
    let o = out.to_str().unwrap();
    // not an EXR
    let readme = Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md");
    let (rc, _, err) = run_cli(&[
        "denoise",
        readme.to_str().unwrap(),
        "--out",
        o,
        "--model",
        m,
    ]);
    assert_eq!(rc, 2, "{err}");
    assert!(
        err.contains("README.md") && err.lines().count() == 1,
        "{err}"
    );
    assert!(!out.exists(), "output folder created for a failed run");
    // a render without a pass the model needs
    let lacking = d.path().join("lacking.exr");
    let mut passes = blender4_passes(64 * 64, 0.5);
    passes.retain(|(p, _)| *p != "GlossInd");
    write_blender_exr(&lacking, 64, 64, Layout::SinglePart, "ViewLayer", &passes);
    let (rc, _, err) = run_cli(&[
        "denoise",
        lacking.to_str().unwrap(),
        "--out",
        o,
        "--model",
        m,
    ]);
    assert_eq!(rc, 2, "{err}");
    assert!(
        err.contains("lacking.exr") && err.contains("'Glossy Indirect'"),
        "{err}"
    );
    assert!(!out.exists());
    // not a model folder
    let (rc, _, err) = run_cli(&[
        "denoise",
        sample_dir().to_str().unwrap(),
        "--out",
        o,
        "--model",
        d.path().to_str().unwrap(),
    ]);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("not a training folder"), "{err}");
    // the output path is a file
    let (rc, _, err) = run_cli(&[
        "denoise",
        sample_dir().to_str().unwrap(),
        "--out",
        readme.to_str().unwrap(),
        "--model",
        m,
    ]);
    assert_eq!(rc, 2, "{err}");
    // unknown runtime, unknown format
    let (rc, _, _) = run_cli(&[
        "denoise",
        sample_dir().to_str().unwrap(),
        "--out",
        o,
        "--model",
        m,
        "--runtime",
        "tpu",
    ]);
    assert_eq!(rc, 2);
    let (rc, _, err) = run_cli(&[
        "denoise",
        sample_dir().to_str().unwrap(),
        "--out",
        o,
        "--model",
        m,
        "--format",
        "jpg",
    ]);
    assert_eq!(rc, 2, "{err}");
    // an ONNX file that is not ours (no lightspeed metadata), and a file that is not ONNX
    let foreign = d.path().join("foreign.onnx");
    {
        use prost::Message;
        let proto = tract_onnx::pb::ModelProto {
            ir_version: 8,
            ..Default::default()
        };
        std::fs::write(&foreign, proto.encode_to_vec()).unwrap();
    }
    let s = sample_dir();
    let s = s.to_str().unwrap();
    for (model, want) in [
        (foreign.to_str().unwrap(), "without lightspeed metadata"),
        (readme.to_str().unwrap(), "not an ONNX model"),
    ] {
        let (rc, _, err) = run_cli(&["denoise", s, "--out", o, "--model", model]);
        assert_eq!(rc, 2, "{err}");
        assert!(err.contains(want) && err.lines().count() == 1, "{err}");
        assert!(!out.exists());
    }
    // the ort runtime without its library: one line that says how to get it
    let out_ort = std::process::Command::new(bin())
        .args(["denoise", s, "--out", o, "--model", m, "--runtime", "ort"])
        .env("ORT_DYLIB_PATH", d.path().join("missing.so"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out_ort.stderr);
    assert_eq!(out_ort.status.code(), Some(2), "{err}");
    assert!(err.contains("pip install onnxruntime"), "{err}");
    assert!(!out.exists());
    // the same for OpenVINO's library
    let out_ov = std::process::Command::new(bin())
        .args([
            "denoise",
            s,
            "--out",
            o,
            "--model",
            m,
            "--runtime",
            "openvino",
        ])
        .env("LIGHTSPEED_OPENVINO_LIB", d.path().join("missing.so"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out_ov.stderr);
    assert_eq!(out_ov.status.code(), Some(2), "{err}");
    assert!(
        err.contains("pip install openvino") && err.lines().count() == 1,
        "{err}"
    );
    assert!(!out.exists());
    // bf16 compute on a runtime that has none, and an unknown precision
    for (rt, p, want) in [
        ("tract", "bf16", "no bf16 compute"),
        ("ort", "bf16", "no bf16 compute"),
        ("openvino", "int4", "invalid value 'int4'"),
    ] {
        let (rc, _, err) = run_cli(&[
            "denoise",
            s,
            "--out",
            o,
            "--model",
            m,
            "--runtime",
            rt,
            "--precision",
            p,
        ]);
        assert_eq!(rc, 2, "{rt} {p}: {err}");
        assert!(err.contains(want), "{rt} {p}: {err}");
        assert!(!out.exists());
    }
    // an output folder that cannot be created (its parent is a file)
    let under_file = readme.join("sub");
    let (rc, _, err) = run_cli(&[
        "denoise",
        s,
        "--out",
        under_file.to_str().unwrap(),
        "--model",
        m,
    ]);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("cannot create the output folder"), "{err}");
}

#[test]
fn any_resolution_is_reflect_padded_and_cropped_back() {
    let d = tempfile::tempdir().unwrap();
    let model = d.path().join("model");
    tiny_model(&model);
    let odd = d.path().join("odd.exr");
    write_blender_exr(
        &odd,
        63,
        37,
        Layout::SinglePart,
        "ViewLayer",
        &blender4_passes(63 * 37, 0.5),
    );
    let out = d.path().join("out");
    let (rc, _, err) = run_cli(&[
        "denoise",
        odd.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--model",
        model.to_str().unwrap(),
    ]);
    assert_eq!(rc, 0, "{err}");
    let png = image::open(out.join("odd.png")).unwrap();
    assert_eq!((png.width(), png.height()), (63, 37));
    let img = exr::prelude::read_first_flat_layer_from_file(out.join("odd.exr")).unwrap();
    assert_eq!((img.layer_data.size.x(), img.layer_data.size.y()), (63, 37));
}

#[test]
fn reflect_pad_mirrors_without_repeating_the_edge() {
    use lightspeed::denoise::{crop, reflect_pad};
    // one channel, 2x3: [[0, 1, 2], [3, 4, 5]] padded to 4x4
    let x = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0];
    let p = reflect_pad(&x, 1, 2, 3, 4, 4);
    #[rustfmt::skip]
    let want = [
        0.0, 1.0, 2.0, 1.0,
        3.0, 4.0, 5.0, 4.0,
        0.0, 1.0, 2.0, 1.0,
        3.0, 4.0, 5.0, 4.0,
    ];
    assert_eq!(p, want);
    assert_eq!(crop(&p, 1, 4, 4, 2, 3), x);
}

/// Outputs never clobber: an output that is an input, two inputs with one output name, non-UTF-8
/// names, and an export over the training folder's own weights are refused before anything is
/// written.
#[test]
fn outputs_never_replace_inputs_or_each_other() {
    let d = tempfile::tempdir().unwrap();
    let model = d.path().join("model");
    tiny_model(&model);
    let m = model.to_str().unwrap();
    let frame = sample_dir().join("view_00263.noisy.exr");
    let bytes = std::fs::read(&frame).unwrap();
    // 1. --out is the input's folder: the output view_00263.noisy.exr would be the input
    let inp = d.path().join("in");
    std::fs::create_dir(&inp).unwrap();
    std::fs::write(inp.join("view_00263.noisy.exr"), &bytes).unwrap();
    for arg in [inp.clone(), inp.join("view_00263.noisy.exr")] {
        let (rc, _, err) = run_cli(&[
            "denoise",
            arg.to_str().unwrap(),
            "--out",
            inp.to_str().unwrap(),
            "--model",
            m,
        ]);
        assert_eq!(rc, 2, "{err}");
        assert!(err.contains("would overwrite this input"), "{err}");
        assert_eq!(err.trim().lines().count(), 1, "{err}");
    }
    assert_eq!(
        std::fs::read(inp.join("view_00263.noisy.exr")).unwrap(),
        bytes
    );
    assert_eq!(
        std::fs::read_dir(&inp).unwrap().count(),
        1,
        "something was written"
    );
    // 2. the same file name in two folders: one output would replace the other
    let other = d.path().join("other");
    std::fs::create_dir(&other).unwrap();
    std::fs::write(other.join("view_00263.noisy.exr"), &bytes).unwrap();
    let out = d.path().join("out");
    let (rc, _, err) = run_cli(&[
        "denoise",
        inp.to_str().unwrap(),
        other.join("view_00263.noisy.exr").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--model",
        m,
    ]);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("would both be written to"), "{err}");
    assert!(!out.exists(), "output folder created for a refused run");
    // a folder where an output PNG must go: refused before the EXR is written
    let blocked = d.path().join("blocked");
    std::fs::create_dir_all(blocked.join("view_00263.noisy.png")).unwrap();
    let (rc, _, err) = run_cli(&[
        "denoise",
        frame.to_str().unwrap(),
        "--out",
        blocked.to_str().unwrap(),
        "--model",
        m,
    ]);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("is a folder where the output"), "{err}");
    assert!(
        !blocked.join("view_00263.noisy.exr").exists(),
        "EXR written before the refusal"
    );
    // 3. non-UTF-8 names: found in a folder, and each keeps its own bytes in its output name
    #[cfg(unix)]
    {
        use std::os::unix::ffi::OsStrExt;
        let raw = d.path().join("raw");
        std::fs::create_dir(&raw).unwrap();
        for n in [&b"a\xff.exr"[..], &b"b\xfe.exr"[..]] {
            std::fs::write(raw.join(std::ffi::OsStr::from_bytes(n)), &bytes).unwrap();
        }
        let o = d.path().join("raw-out");
        let (rc, out_text, err) = run_cli(&[
            "denoise",
            raw.to_str().unwrap(),
            "--out",
            o.to_str().unwrap(),
            "--model",
            m,
        ]);
        assert_eq!(rc, 0, "{err}");
        assert!(out_text.contains("denoised 2 frames"), "{out_text}");
        let mut names: Vec<Vec<u8>> = std::fs::read_dir(&o)
            .unwrap()
            .map(|e| e.unwrap().file_name().as_bytes().to_vec())
            .collect();
        names.sort();
        assert_eq!(
            names,
            vec![
                b"a\xff.exr".to_vec(),
                b"a\xff.png".to_vec(),
                b"b\xfe.exr".to_vec(),
                b"b\xfe.png".to_vec()
            ]
        );
    }
    // 4. export-onnx over the training folder's own files
    let weights = std::fs::read(model.join("model.safetensors")).unwrap();
    for name in ["model.safetensors", "checkpoint.safetensors", "config.json"] {
        let (rc, _, err) = run_cli(&[
            "export-onnx",
            "--checkpoint",
            m,
            "--out",
            model.join(name).to_str().unwrap(),
        ]);
        assert_eq!(rc, 2, "{name}: {err}");
        assert!(err.contains("training folder's own"), "{err}");
    }
    assert_eq!(
        std::fs::read(model.join("model.safetensors")).unwrap(),
        weights
    );
}

/// An installed binary (a copy outside the checkout, run from another folder, as
/// `cargo install --path .` leaves it) denoises with the default model built into it, to the
/// same PSNR as the checkout's file.
#[test]
fn an_installed_binary_uses_its_built_in_default_model() {
    let d = tempfile::tempdir().unwrap();
    let (bin_dir, work) = (d.path().join("bin"), d.path().join("work"));
    std::fs::create_dir_all(&bin_dir).unwrap();
    std::fs::create_dir_all(&work).unwrap();
    let exe = bin_dir.join("lightspeed");
    std::fs::copy(bin(), &exe).unwrap();
    let sample = sample_dir();
    let run = |exe: &Path, cwd: &Path, out: &str| {
        let o = std::process::Command::new(exe)
            .args([
                "denoise",
                sample.to_str().unwrap(),
                "--out",
                out,
                "--format",
                "png",
            ])
            .current_dir(cwd)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
        assert_eq!(
            o.status.code(),
            Some(0),
            "{}",
            String::from_utf8_lossy(&o.stderr)
        );
        stdout.split("denoised ").last().unwrap().to_string()
    };
    let installed = run(&exe, &work, "out");
    assert!(work.join("out").is_dir());
    let checkout = run(
        Path::new(bin()),
        Path::new(env!("CARGO_MANIFEST_DIR")),
        d.path().join("ref").to_str().unwrap(),
    );
    assert_eq!(installed, checkout);
    assert!(installed.contains("dB"), "{installed}");
    // and it says which copy it ran
    let o = std::process::Command::new(&exe)
        .args(["eval", sample.to_str().unwrap(), "--runtimes", "tract"])
        .args(["--precisions", "fp32", "--limit", "2"])
        .current_dir(&work)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        stdout.contains(&format!(
            "<built-in>/{}",
            lightspeed::runtime::DEFAULT_MODEL
        )),
        "{stdout}"
    );
}

/// Frames held in memory (H×W×C buffers, a batch of two) denoise to exactly what the file path
/// gives for the same frames, and a buffer the model needs but did not get, or of the wrong
/// length, is a usage error naming it.
#[test]
fn in_memory_buffers_denoise_as_the_files_do() {
    use lightspeed::data::{features, read_passes};
    use lightspeed::denoise::{denoise_buffers, FrameBuffers};
    use lightspeed::runtime::{self, RunOptions, RuntimeKind};
    let opts = RunOptions {
        runtime: RuntimeKind::Tract,
        precision: None,
        threads: 1,
    };
    let model = runtime::open_path(
        &runtime::builtin_path(runtime::DEFAULT_MODEL).unwrap(),
        &opts,
    )
    .unwrap();
    let views = ["view_00263", "view_00585"];
    let (mut bufs, mut want) = (vec![vec![]; 4], vec![]);
    for v in views {
        let img = read_passes(&sample_dir().join(format!("{v}.noisy.exr"))).unwrap();
        let (x, _) = features::assemble(&img, &model.config().features, None).unwrap();
        let y = model.run(&x, 1, img.height, img.width).unwrap();
        let n = img.width * img.height;
        // N×3×H×W → H×W×3, the in-memory layout
        want.extend(
            (0..n)
                .flat_map(|p| (0..3).map(move |k| (k, p)))
                .map(|(k, p)| y[k * n + p]),
        );
        let hwc = |planes: [&[f32]; 3], add: Option<[&[f32]; 3]>| -> Vec<f32> {
            (0..n)
                .flat_map(|p| (0..3).map(move |k| planes[k][p] + add.map_or(0.0, |a| a[k][p])))
                .collect()
        };
        bufs[0].extend(hwc(img.color3("Combined").unwrap(), None));
        bufs[1].extend(hwc(
            img.color3("Diffuse Color").unwrap(),
            Some(img.color3("Glossy Color").unwrap()),
        ));
        bufs[2].extend(hwc(img.color3("Normal").unwrap(), None));
        bufs[3].extend(hwc(
            img.color3("Glossy Direct").unwrap(),
            Some(img.color3("Glossy Indirect").unwrap()),
        ));
    }
    let b = FrameBuffers {
        n: 2,
        h: 64,
        w: 64,
        color: &bufs[0],
        albedo: Some(&bufs[1]),
        normal: Some(&bufs[2]),
        roughness: Some(&bufs[3]),
        depth: None,
        history: None,
    };
    let got = denoise_buffers(model.as_ref(), &b).unwrap();
    assert_eq!(got.len(), want.len());
    let dmax = got
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs() / b.abs().max(1.0))
        .fold(0f32, f32::max);
    assert!(dmax <= 1e-6, "max relative difference {dmax}");
    let no_albedo = FrameBuffers { albedo: None, ..b };
    let e = denoise_buffers(model.as_ref(), &no_albedo).unwrap_err();
    assert!(
        lightspeed::is_user_error(&e) && e.to_string().contains("'albedo' buffer"),
        "{e}"
    );
    let short = FrameBuffers {
        normal: Some(&bufs[2][..100]),
        ..b
    };
    let e = denoise_buffers(model.as_ref(), &short).unwrap_err();
    assert!(
        e.to_string()
            .contains("normal: 100 values, expected 2x64x64x3"),
        "{e}"
    );
    // a history is for a recurrent model only
    let (hist, valid) = (vec![0.5f32; 2 * 3 * 64 * 64], vec![true; 2 * 64 * 64]);
    let with_history = FrameBuffers {
        history: Some((&hist, &valid)),
        ..b
    };
    let e = denoise_buffers(model.as_ref(), &with_history).unwrap_err();
    assert!(
        lightspeed::is_user_error(&e) && e.to_string().contains("this model is not recurrent"),
        "{e}"
    );
}

/// `--quality`: `fast` runs the default model (the same output as no flag and as `--model`
/// with its file), `high` its own file (another output, the same as `--model` with that file),
/// `fast` with clean aux has no model, and an unknown tier or a tier with --model is one line,
/// exit 2 — for denoise, eval and bench alike.
#[test]
fn quality_tiers_resolve_or_refuse_in_one_line() {
    let d = tempfile::tempdir().unwrap();
    let frame = sample_dir().join("view_00263.noisy.exr");
    let f = frame.to_str().unwrap();
    let run = |extra: &[&str], out: &str| {
        let o = d.path().join(out);
        let mut args = vec!["denoise", f, "--out", o.to_str().unwrap()];
        args.extend(extra);
        let (rc, _, err) = run_cli(&args);
        (rc, err, o.join("view_00263.noisy.exr"))
    };
    let (rc, err, plain) = run(&[], "plain");
    assert_eq!(rc, 0, "{err}");
    let plain = std::fs::read(&plain).unwrap();
    let (rc, err, fast) = run(&["--quality", "fast"], "fast");
    assert_eq!(rc, 0, "{err}");
    let fast_model = repo_file(lightspeed::runtime::FAST_MODEL);
    let (rc, err, by_file) = run(&["--model", fast_model.as_str()], "fast-file");
    assert_eq!(rc, 0, "{err}");
    let fast = std::fs::read(fast).unwrap();
    assert_eq!(fast, std::fs::read(by_file).unwrap());
    assert_eq!(fast, plain, "fast is the default");
    let (rc, err, high) = run(&["--quality", "high"], "high");
    assert_eq!(rc, 0, "{err}");
    let high_model = repo_file(lightspeed::runtime::HIGH_MODEL);
    let (rc, err, high_by_file) = run(&["--model", high_model.as_str()], "high-file");
    assert_eq!(rc, 0, "{err}");
    let high = std::fs::read(high).unwrap();
    assert_eq!(high, std::fs::read(high_by_file).unwrap());
    assert_ne!(high, fast, "high is another model than fast");
    // int8 without --model runs the shipped calibrated int8 file of the default or the tier
    for (k, (extra, file)) in [
        (&[][..], lightspeed::runtime::DEFAULT_MODEL_INT8),
        (
            &["--model", fast_model.as_str()][..],
            lightspeed::runtime::DEFAULT_MODEL_INT8,
        ),
        (
            &["--quality", "fast"][..],
            lightspeed::runtime::DEFAULT_MODEL_INT8,
        ),
        (
            &["--quality", "high"][..],
            lightspeed::runtime::HIGH_MODEL_INT8,
        ),
    ]
    .into_iter()
    .enumerate()
    {
        let int8 = [extra, &["--precision", "int8"][..]].concat();
        let (rc, err, shipped) = run(&int8, &format!("int8-{k}"));
        assert_eq!(rc, 0, "{extra:?}: {err}");
        let file = repo_file(file);
        let (rc, err, by_file) = run(&["--model", file.as_str()], &format!("int8-file-{k}"));
        assert_eq!(rc, 0, "{err}");
        let shipped = std::fs::read(shipped).unwrap();
        assert_eq!(shipped, std::fs::read(by_file).unwrap(), "{extra:?}");
        let float = if extra.ends_with(&["high"]) {
            &high
        } else {
            &fast
        };
        assert_ne!(&shipped, float, "{extra:?}: int8 is another file than fp32");
    }
    let previous = repo_file(lightspeed::runtime::PREVIOUS_DEFAULT_MODEL);
    let (rc, err, previous) = run(&["--model", previous.as_str()], "previous");
    assert_eq!(rc, 0, "{err}");
    assert_ne!(
        fast,
        std::fs::read(previous).unwrap(),
        "the previous default is another model"
    );
    let plaza = repo_file("models/plaza-w16.onnx");
    for (extra, want) in [
        (
            &["--quality", "fast", "--aux", "clean"][..],
            "--quality fast: no fast model is trained on clean aux",
        ),
        (&["--quality", "ultra"][..], "invalid value 'ultra'"),
        (
            &["--quality", "high", "--model", plaza.as_str()][..],
            "cannot be used with",
        ),
    ] {
        let (rc, err, _) = run(extra, "bad");
        assert_eq!(rc, 2, "{extra:?}: {err}");
        assert!(
            err.contains(want) && err.trim().lines().count() == 1,
            "{extra:?}: {err}"
        );
    }
    let data = sample_dir().display().to_string();
    for cmd in [&["eval", data.as_str()][..], &["bench"][..]] {
        let (rc, _, err) = run_cli(&[cmd, &["--quality", "ultra"]].concat());
        assert_eq!(rc, 2, "{cmd:?}: {err}");
        assert!(err.contains("invalid value 'ultra'"), "{cmd:?}: {err}");
    }
    // eval runs the fast tier's file, and its int8 row the tier's shipped int8 file
    let (rc, out, err) = run_cli(&[
        "eval",
        data.as_str(),
        "--split",
        "all",
        "--limit",
        "2",
        "--runtimes",
        "tract",
        "--precisions",
        "fp32,int8",
        "--quality",
        "fast",
    ]);
    assert_eq!(rc, 0, "{err}");
    assert!(
        format!("{out}{err}").contains("rs-d3w16-k3s4-pooled-detail"),
        "{out}{err}"
    );
    assert!(
        out.contains("| lightspeed tract fp32 |") && out.contains("| lightspeed tract int8 |"),
        "{out}"
    );
}

fn repo_file(rel: &str) -> String {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join(rel)
        .display()
        .to_string()
}

/// `--aux clean` without `--model` runs the shipped model trained on clean aux (the default
/// is trained on 1-spp aux): the same output as naming that model, another than the default's.
#[test]
fn aux_clean_picks_the_shipped_clean_aux_model() {
    let dir = tempfile::tempdir().unwrap();
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let frame = repo.join("samples/random-test60/view_00012.noisy.exr");
    let run = |name: &str, extra: &[&str]| {
        let out = dir.path().join(name);
        let mut args = vec![
            "denoise",
            frame.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--format",
            "exr",
        ];
        args.extend_from_slice(extra);
        let (rc, _, err) = run_cli(&args);
        assert_eq!(rc, 0, "{name}: {err}");
        std::fs::read(out.join("view_00012.noisy.exr")).unwrap()
    };
    let picked = run("picked", &["--aux", "clean"]);
    let clean_model = repo.join("models/mixed-k9s2-w32-demod-clean.onnx");
    let named = run(
        "named",
        &["--aux", "clean", "--model", clean_model.to_str().unwrap()],
    );
    let default_on_clean = run(
        "default",
        &[
            "--aux",
            "clean",
            "--model",
            repo.join(lightspeed::runtime::DEFAULT_MODEL)
                .to_str()
                .unwrap(),
        ],
    );
    assert!(
        picked == named,
        "--aux clean did not run the clean-aux model"
    );
    assert!(picked != default_on_clean);
    // the model says what it was trained on, and fed that it needs no --aux
    assert!(run("implied", &["--model", clean_model.to_str().unwrap()]) == picked);
}
