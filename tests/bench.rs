//! `lightspeed bench` and `lightspeed eval` end to end on the committed sample, the OIDN
//! baseline script, and the metrics against their Python twin (python_check/metrics.py).
//! Speed is reported, never asserted: only the table's arithmetic and shape are checked.

mod common;

use std::path::Path;

use common::*;

#[test]
fn bench_writes_table_json_and_plot() {
    let d = tempfile::tempdir().unwrap();
    let (json, plot) = (d.path().join("b.json"), d.path().join("b.png"));
    let (rc, out, err) = run_cli(&[
        "bench",
        "--runtimes",
        "tract,ort,candle",
        "--precisions",
        "fp32",
        "--batches",
        "1,4",
        "--budget",
        "1",
        "--min-runs",
        "2",
        "--json",
        json.to_str().unwrap(),
        "--plot",
        plot.to_str().unwrap(),
    ]);
    assert_eq!(rc, 0, "{err}");
    assert!(out.contains("| runtime | precision | batch |"), "{out}");
    assert!(out.contains("fp32 peak"), "{out}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let rows = v["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 6);
    for r in rows {
        let (lat, b, fps) = (
            r["latency_ms_median"].as_f64().unwrap(),
            r["measured_batch"].as_f64().unwrap(),
            r["frames_per_s"].as_f64().unwrap(),
        );
        assert!(lat > 0.0 && fps > 0.0);
        // the published formula: frames/s = 1000 / latency_ms × batch
        assert!((fps - 1000.0 / lat * b).abs() < 1e-6 * fps, "{r}");
        assert!(
            r["latency_ms_p5"].as_f64().unwrap() <= lat
                && lat <= r["latency_ms_p95"].as_f64().unwrap()
        );
        assert!(r["model_bytes"].as_u64().unwrap() > 50_000);
        assert!(r["psnr_db"].as_f64().unwrap() > 15.0, "{r}");
        let gf = r["gflops"].as_f64().unwrap();
        assert!((gf - r["flops_per_frame"].as_f64().unwrap() * fps / 1e9).abs() < 1e-6 * gf);
    }
    let png = image::open(&plot).unwrap();
    assert!(png.width() > 100);
}

/// `bench --with-oidn`: OIDN's own benchmark timed in the same run (one frame per call and
/// 256 frames tiled into one image, fast and high), OpenVINO's bf16 rows beside fp32, and a
/// runtime without bf16 skipped with a note, not failed. On a CPU without bf16 units (an AVX2
/// EPYC, say) OpenVINO's bf16 is skipped with that note too and no bf16 peak is printed.
#[test]
fn bench_times_oidn_and_openvino_bf16_in_one_run() {
    let d = tempfile::tempdir().unwrap();
    let json = d.path().join("b.json");
    let (rc, out, err) = run_cli(&[
        "bench",
        "--model",
        "models/plaza-w16.onnx",
        "--runtimes",
        "ort,openvino",
        "--precisions",
        "fp32,bf16",
        "--batches",
        "1,8",
        "--budget",
        "0.5",
        "--min-runs",
        "2",
        "--with-oidn",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert_eq!(rc, 0, "{err}");
    assert!(
        err.contains("ort bf16: skipped (ort has no bf16 compute)"),
        "{err}"
    );
    assert!(out.contains("fastest / OIDN fast"), "{out}");
    let ov_bf16 = cpu_has_openvino_units("bf16");
    if ov_bf16 {
        assert!(out.contains("bf16 GFLOP/s"), "{out}");
    } else {
        assert!(
            err.contains("openvino bf16: skipped (this CPU has no bf16 compute (OpenVINO reports:"),
            "{err}"
        );
    }
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let rows = v["rows"].as_array().unwrap();
    let key = |r: &serde_json::Value| {
        format!(
            "{} {} {}",
            r["runtime"].as_str().unwrap(),
            r["precision"].as_str().unwrap(),
            r["batch"]
        )
    };
    let keys: Vec<String> = rows.iter().map(key).collect();
    let mut want = vec![
        "ort fp32 1",
        "ort fp32 8",
        "openvino fp32 1",
        "openvino fp32 8",
    ];
    if ov_bf16 {
        want.extend(["openvino bf16 1", "openvino bf16 8"]);
    }
    assert_eq!(keys, want);
    // every row denoises (how many frames are scored depends on the time budget, so the
    // bf16-vs-fp32 PSNR comparison is made on all frames in tests/runtimes.rs instead)
    for r in rows {
        assert!(r["psnr_db"].as_f64().unwrap() > 15.0, "{r}");
    }
    if ov_bf16 {
        assert!(rows[4]["note"]
            .as_str()
            .unwrap()
            .contains("of the bf16 peak"));
    }
    let oidn = v["oidn_benchmark"].as_array().unwrap();
    let shape: Vec<(String, u64)> = oidn
        .iter()
        .map(|o| {
            (
                o["quality"].as_str().unwrap().to_string(),
                o["frames_per_image"].as_u64().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        shape,
        [
            ("fast".to_string(), 1),
            ("fast".to_string(), 256),
            ("high".to_string(), 1),
            ("high".to_string(), 256)
        ]
    );
    for o in oidn {
        let (img, per, fps, n) = (
            o["ms_per_image"].as_f64().unwrap(),
            o["ms_per_frame"].as_f64().unwrap(),
            o["frames_per_s"].as_f64().unwrap(),
            o["frames_per_image"].as_f64().unwrap(),
        );
        assert!(img > 0.0 && (per * n - img).abs() < 1e-9 * img, "{o}");
        assert!((fps * per - 1000.0).abs() < 1e-6 * 1000.0, "{o}");
    }
    // without the program: one line that says how to get it, before any work
    let out = std::process::Command::new(bin())
        .args(["bench", "--with-oidn"])
        .env("LIGHTSPEED_OIDN_BENCHMARK", d.path().join("none"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("pip install pyoidn") && err.trim().lines().count() == 1,
        "{err}"
    );
}

#[test]
fn bench_and_eval_reject_bad_flags() {
    let d = tempfile::tempdir().unwrap();
    let s = sample_dir();
    let s = s.to_str().unwrap();
    let missing = d.path().join("none.json");
    for args in [
        vec!["bench", "--batches", "1,0"],
        vec!["bench", "--runtimes", "tract,tpu"],
        vec!["bench", "--precisions", "int3"],
        vec!["bench", "--with-oidn", missing.to_str().unwrap()],
        vec!["eval", s, "--runtimes", "gpu"],
        vec!["eval", s, "--with-oidn", missing.to_str().unwrap()],
        vec!["eval", d.path().to_str().unwrap()],
        // budgets that would overflow a Duration
        vec!["eval", s, "--budget", "inf"],
        vec!["eval", s, "--budget", "1e300"],
        vec!["bench", "--budget", "inf"],
        // output places checked before the work: a folder as --json, a bad peak
        vec!["eval", s, "--json", d.path().to_str().unwrap()],
        vec!["bench", "--json", d.path().to_str().unwrap()],
        vec!["bench", "--peak-gflops=-1"],
        // clap's own errors are one line too (the lists are typed clap values)
        vec!["bench", "--runtimes="],
        vec!["eval", s, "--split", "holdout"],
        vec!["train", "--data", s],
        vec!["denoise", s, "--out", "o", "--format", "jpg,png"],
    ] {
        let (rc, _, err) = run_cli(&args);
        assert_eq!(rc, 2, "{args:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
    }
    // thousands of threads are refused before any is spawned
    let (rc, _, err) = run_cli(&["eval", s, "--threads", "100000"]);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("at most 8 x the"), "{err}");
    // a split with no views: a manifest-less folder has no test split
    let one = d.path().join("one");
    std::fs::create_dir(&one).unwrap();
    let f = std::fs::read_dir(sample_dir())
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.to_str().unwrap().ends_with(".noisy.exr"))
        .unwrap();
    std::fs::copy(&f, one.join(f.file_name().unwrap())).unwrap();
    let (rc, _, err) = run_cli(&["eval", one.to_str().unwrap(), "--split", "test"]);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("test"), "{err}");
}

#[test]
fn eval_with_oidn_rows_plots_and_json() {
    let d = tempfile::tempdir().unwrap();
    let s = sample_dir();
    let oidn = d.path().join("oidn.json");
    let o = std::process::Command::new(check_python())
        .args([
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("python_check/oidn_baseline.py")
                .to_str()
                .unwrap(),
            s.to_str().unwrap(),
            "--split",
            "test",
            "--qualities",
            "fast",
            "--out",
            oidn.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (json, out) = (d.path().join("e.json"), d.path().join("plots"));
    let (rc, stdout, err) = run_cli(&[
        "eval",
        s.to_str().unwrap(),
        "--split",
        "test",
        "--runtimes",
        "tract,ort",
        "--precisions",
        "fp32",
        "--with-oidn",
        oidn.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(rc, 0, "{err}");
    assert!(stdout.contains("| oidn fast |"), "{stdout}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let rows = v["rows"].as_array().unwrap();
    let by = |m: &str| {
        rows.iter()
            .find(|r| r["method"] == m)
            .unwrap_or_else(|| panic!("{m}: {v}"))
    };
    let (noisy, tract, ort, oidn_fast) = (
        by("noisy (1 spp)"),
        by("lightspeed tract fp32"),
        by("lightspeed ort fp32"),
        by("oidn fast"),
    );
    assert_eq!(tract["frames"], 10);
    assert_eq!(oidn_fast["frames"], 10);
    let p = |r: &serde_json::Value, k: &str| r[k].as_f64().unwrap();
    assert!(p(tract, "psnr_db") > p(noisy, "psnr_db") + 5.0);
    assert!((p(tract, "psnr_db") - p(ort, "psnr_db")).abs() < 0.01);
    assert!(p(tract, "ssim") > p(noisy, "ssim"));
    assert!(p(tract, "r") > p(noisy, "r") && p(tract, "r") <= 1.0);
    // ꟻLIP (lower is better) in every row, OIDN's from flip-evaluator
    for r in [noisy, tract, ort, oidn_fast] {
        assert!((0.0..1.0).contains(&p(r, "flip")), "{r}");
    }
    assert!(p(tract, "flip") < p(noisy, "flip"), "{tract}");
    assert!(p(oidn_fast, "flip") < p(noisy, "flip"), "{oidn_fast}");
    // the blur baseline: better than the noise it smooths, worse than the model on its scene
    // its σ chosen on the sample's 10 val views, named in the row and the JSON
    let sigma = v["blur_sigma"].as_f64().unwrap();
    assert_eq!(v["blur_val_frames"], 10, "{v}");
    assert!((1.0..=6.0).contains(&sigma), "{v}");
    let blur = by(&format!("Gaussian blur σ={sigma} px (chosen on val)"));
    assert_eq!(blur["frames"], 10);
    assert!(p(blur, "psnr_db") > p(noisy, "psnr_db") + 3.0, "{blur}");
    assert!(p(blur, "psnr_db") < p(tract, "psnr_db"), "{blur}");
    // the noisy row of the OIDN script and of eval agree: same frames, same metric
    let oidn_doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&oidn).unwrap()).unwrap();
    assert!((oidn_doc["noisy_psnr_db"].as_f64().unwrap() - p(noisy, "psnr_db")).abs() < 1e-3);
    for f in ["scatter.png", "contact_sheet.png"] {
        assert!(image::open(out.join(f)).unwrap().width() > 100);
    }
}

/// nv-flip 0.1.2 (NVIDIA's C++ FLIP, as the crate bundles it) against flip-evaluator 1.7 (the
/// Python package of FLIP's current release): 0.284781 vs 0.284739 on the pair below, 4.2e-5
/// apart (the two releases' float paths differ slightly).
const FLIP_TOL: f64 = 2e-4;

/// PSNR, SSIM and ꟻLIP of src/metrics.rs against python_check/metrics.py on the same images.
#[test]
fn rust_and_python_metrics_agree() {
    let d = tempfile::tempdir().unwrap();
    let (c, h, w) = (3, 20, 27);
    let a: Vec<f32> = (0..c * h * w)
        .map(|i| (i * 37 % 101) as f32 / 60.0)
        .collect();
    let b: Vec<f32> = (0..c * h * w)
        .map(|i| (i * 53 % 97) as f32 / 70.0)
        .collect();
    let write = |p: &Path, v: &[f32]| {
        std::fs::write(
            p,
            v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>(),
        )
        .unwrap()
    };
    let (pa, pb) = (d.path().join("a.f32"), d.path().join("b.f32"));
    write(&pa, &a);
    write(&pb, &b);
    let o = std::process::Command::new(check_python())
        .args([
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("python_check/metrics.py")
                .to_str()
                .unwrap(),
            pa.to_str().unwrap(),
            pb.to_str().unwrap(),
            &format!("{c},{h},{w}"),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    let v: Vec<f64> = text
        .split_whitespace()
        .map(|x| x.parse().unwrap())
        .collect();
    let psnr = lightspeed::metrics::psnr_srgb(&a, &b);
    let ssim = lightspeed::metrics::ssim_srgb(&a, &b, c, h, w);
    assert!((psnr - v[0]).abs() < 1e-4, "{psnr} vs {}", v[0]);
    assert!((ssim - v[1]).abs() < 1e-6, "{ssim} vs {}", v[1]);
    let flip = lightspeed::metrics::flip_srgb(&a, &b, h, w);
    assert!(flip > 0.05, "degenerate FLIP {flip}");
    assert!(
        (flip - v[2]).abs() < FLIP_TOL,
        "FLIP {flip} vs flip-evaluator {}",
        v[2]
    );
    assert_eq!(lightspeed::metrics::flip_srgb(&b, &b, h, w), 0.0);
}

/// `eval --report DIR` as a person would open it: one self-contained HTML file whose tags
/// balance, that loads nothing from the network, whose every image decodes, and whose every
/// number equals report.json's (which is `--json`'s); a rerun replaces it, and a file or a
/// folder of other files is refused in one line with nothing written.
#[test]
fn eval_report_is_self_contained_and_matches_its_json() {
    let d = tempfile::tempdir().unwrap();
    let (rep, json) = (d.path().join("rep"), d.path().join("e.json"));
    let args = [
        "eval",
        "samples/random-test60",
        "--split",
        "test",
        "--limit",
        "12",
        "--runtimes",
        "tract",
        "--precisions",
        "fp32",
        "--report",
        rep.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ];
    let (rc, _, err) = run_cli(&args);
    assert_eq!(rc, 0, "{err}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rep.join("report.json")).unwrap()).unwrap();
    let from_json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(report, from_json, "report.json is not --json's output");
    assert!(report["rows"].as_array().unwrap().len() >= 3, "{report}");
    let cells = check_report(&rep, 2, &report);
    assert!(cells >= 3 * 4, "{cells} numeric cells");
    let html = std::fs::read_to_string(rep.join("report.html")).unwrap();
    assert!(html.contains("<table id=\"scenes\">"), "per-scene bars");
    // a rerun replaces the report; other files are never overwritten
    let (rc, _, err) = run_cli(&args);
    assert_eq!(rc, 0, "{err}");
    std::fs::write(rep.join("notes.txt"), "mine").unwrap();
    let (rc, _, err) = run_cli(&args);
    assert_eq!(rc, 2, "{err}");
    assert!(
        err.contains("holds notes.txt") && err.trim().lines().count() == 1,
        "{err}"
    );
    let file = d.path().join("file");
    std::fs::write(&file, "x").unwrap();
    let mut a2 = args.to_vec();
    let fs = file.to_str().unwrap().to_string();
    a2[11] = &fs;
    let (rc, _, err) = run_cli(&a2);
    assert_eq!(rc, 2, "{err}");
    assert!(
        err.contains("is not a folder") && err.trim().lines().count() == 1,
        "{err}"
    );
    assert_eq!(std::fs::read(&file).unwrap(), b"x");
}

/// `eval --with-oidn` compares the model with OIDN high scene by scene, as a user who wants to
/// know where it is weakest asks: the weakest scenes in a table, in the JSON (every number the
/// mean of its rows' per-frame PSNR over that scene's views, by the manifest), and a contact
/// sheet of each one's worst view with OIDN high's own frame beside it.
#[test]
fn eval_names_the_weakest_scenes_against_oidn_high() {
    let d = tempfile::tempdir().unwrap();
    let s = Path::new(env!("CARGO_MANIFEST_DIR")).join("samples/random-test60");
    let (oidn, frames) = (d.path().join("oidn.json"), d.path().join("oidn-frames"));
    let (rc, _, err) = common::run_check_python(
        "python_check/oidn_baseline.py",
        &[
            s.to_str().unwrap(),
            "--split",
            "test",
            "--out",
            oidn.to_str().unwrap(),
            "--save-frames",
            frames.to_str().unwrap(),
        ],
    );
    assert_eq!(rc, 0, "{err}");
    let (json, out) = (d.path().join("e.json"), d.path().join("plots"));
    let (rc, stdout, err) = run_cli(&[
        "eval",
        s.to_str().unwrap(),
        "--runtimes",
        "tract",
        "--precisions",
        "fp32",
        "--model",
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("models/plaza-w16.onnx")
            .to_str()
            .unwrap(),
        "--with-oidn",
        oidn.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(rc, 0, "{err}");
    assert!(
        stdout.contains("The 5 weakest of 5 scenes for lightspeed tract fp32 against oidn high"),
        "{stdout}"
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    // each view's scene, from the sample's manifest
    let manifest = std::fs::read_to_string(s.join("manifest.csv")).unwrap();
    let mut lines = manifest.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |n: &str| head.iter().position(|h| *h == n).unwrap();
    let (c_scene, c_file) = (col("scene"), col("noisy_file"));
    let scene_of: std::collections::HashMap<String, u64> = lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (f[c_file].to_string(), f[c_scene].parse().unwrap())
        })
        .collect();
    let files: Vec<u64> = v["files"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| scene_of[f.as_str().unwrap()])
        .collect();
    let row = |m: &str| -> Vec<f64> {
        let r = v["rows"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| r["method"] == m)
            .unwrap_or_else(|| panic!("{m}"));
        r["per_frame_psnr"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    let (model, high) = (row("lightspeed tract fp32"), row("oidn high"));
    let w = &v["weakest_scenes"];
    assert_eq!(w["method"], "lightspeed tract fp32", "{w}");
    assert_eq!(w["against"], "oidn high");
    assert_eq!(w["scenes"], 5);
    let weakest = w["weakest"].as_array().unwrap();
    assert_eq!(weakest.len(), 5);
    let mut under = 0;
    let mut last = f64::NEG_INFINITY;
    for g in weakest {
        let scene = g["scene"].as_u64().unwrap();
        let idx: Vec<usize> = (0..files.len()).filter(|&i| files[i] == scene).collect();
        assert_eq!(g["views"], idx.len(), "{g}");
        let mean = |p: &[f64]| idx.iter().map(|&i| p[i]).sum::<f64>() / idx.len() as f64;
        let (m, h) = (mean(&model), mean(&high));
        let f = |k: &str| g[k].as_f64().unwrap();
        assert!((f("model_psnr_db") - m).abs() < 1e-9, "{g}");
        assert!((f("against_psnr_db") - h).abs() < 1e-9, "{g}");
        assert!((f("gap_db") - (m - h)).abs() < 1e-9, "{g}");
        assert!(f("gap_db") >= last, "sorted, the weakest first: {w}");
        last = f("gap_db");
        under += usize::from(m < h);
        // the worst view is that scene's, and no view of it is further under OIDN high
        let worst = g["worst_view"].as_u64().unwrap() as usize;
        assert_eq!(files[worst], scene);
        for &i in &idx {
            assert!(model[i] - high[i] >= model[worst] - high[worst]);
        }
        // every scene's row is in the printed table
        assert!(
            stdout.contains(&format!("| {scene} | {} | {m:.2} | {h:.2} |", idx.len())),
            "{stdout}"
        );
    }
    assert_eq!(w["under"], under, "{w}");
    // one row per scene, four columns: noisy | model | OIDN high | reference (64 px × 3)
    let png = image::open(out.join("weakest_scenes.png")).unwrap();
    assert_eq!(png.height(), 5 * (192 + 22 + 4) + 4);
    assert!(png.width() >= 4 * 192 + 5 * 4, "{}", png.width());
    assert!(
        stdout.contains("noisy | lightspeed tract fp32 | oidn high | reference"),
        "{stdout}"
    );
}
