//! `lightspeed dataset info|preview` as a user runs them: output, exit codes, one-line errors.

mod common;

use common::*;

fn one_line_error(stderr: &str, needle: &str) {
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "expected one error line, got: {stderr}");
    assert!(
        lines[0].contains(needle),
        "error should mention {needle:?}: {stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
}

#[test]
fn info_on_the_sample() {
    let dir = sample_dir();
    let json = tempfile::tempdir().unwrap().keep().join("info.json");
    let (rc, out, err) = run_cli(&[
        "dataset",
        "info",
        dir.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ]);
    assert_eq!(rc, 0, "{err}");
    assert!(out.contains("views        48 (manifest.csv"), "{out}");
    assert!(out.contains("resolution   64x64"), "{out}");
    assert!(out.contains("noisy 1, reference 512"), "{out}");
    for pass in [
        "noisy/Combined",
        "noisy/Glossy Indirect",
        "noisy/Roughness",
        "ref/Combined",
    ] {
        assert!(out.contains(pass), "{pass} missing from: {out}");
    }
    assert!(
        out.contains("available: rgb, albedo, roughness, roughness_aov, normal, relnormal, depth"),
        "{out}"
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let splits = &v["splits"];
    let total: u64 = ["train", "val", "test"]
        .iter()
        .map(|s| splits[s]["views"].as_u64().unwrap())
        .sum();
    assert_eq!(total, 48);
}

/// The committed held-out sample of the structured family: 4 test scenes, 8 views each, with
/// the clean aux layer; `dataset info` counts it per family, and the default model denoises it
/// above the noisy input and the blur.
#[test]
fn structured_sample_reads_and_denoises() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("samples/structured-test32");
    let json = tempfile::tempdir().unwrap().keep().join("info.json");
    let (rc, out, err) = run_cli(&[
        "dataset",
        "info",
        dir.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ]);
    assert_eq!(rc, 0, "{err}");
    assert!(out.contains("family       structured"), "{out}");
    assert!(
        out.contains("clean aux    32 of 32 noisy files read have the clean aux layer"),
        "{out}"
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let test = &v["families"]["structured"]["test"];
    assert_eq!(
        (test["views"].as_u64(), test["scenes"].as_u64()),
        (Some(32), Some(4))
    );
    let e = tempfile::tempdir().unwrap();
    let report = e.path().join("eval.json");
    let (rc, _, err) = run_cli(&[
        "eval",
        dir.to_str().unwrap(),
        "--split",
        "test",
        "--runtimes",
        "tract",
        "--precisions",
        "fp32",
        "--limit",
        "8",
        "--json",
        report.to_str().unwrap(),
    ]);
    assert_eq!(rc, 0, "{err}");
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    let psnr = |prefix: &str| {
        r["rows"]
            .as_array()
            .unwrap()
            .iter()
            .find(|row| row["method"].as_str().unwrap().starts_with(prefix))
            .unwrap()["psnr_db"]
            .as_f64()
            .unwrap()
    };
    assert!(
        psnr("lightspeed") > psnr("Gaussian blur") && psnr("Gaussian blur") > psnr("noisy"),
        "{r}"
    );
}

#[test]
fn sequence_sample_scores_temporal_stability() {
    // two held-out random-family camera paths (a walk, a pan) of 16 frames: the default
    // flickers less than the blur and the noisy input, and accumulating it along the path
    // less again, at no loss of PSNR
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("samples/random-seq-test32");
    let e = tempfile::tempdir().unwrap();
    let rep = e.path().join("report");
    let (rc, out, err) = run_cli(&[
        "eval",
        dir.to_str().unwrap(),
        "--runtimes",
        "tract",
        "--precisions",
        "fp32",
        "--report",
        rep.to_str().unwrap(),
        "--accumulate",
        "0.2,0.1",
        "--out",
        e.path().join("plots").to_str().unwrap(),
    ]);
    assert_eq!(rc, 0, "{err}");
    assert!(
        out.contains("Temporal stability on 2 camera paths (30 frame pairs"),
        "{out}"
    );
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rep.join("report.json")).unwrap()).unwrap();
    // the report shows the temporal table, every number of it the JSON's: 5 rows (two
    // accumulation weights) x 2 metrics beside the results table's 5 rows x 4 and the one
    // timed row's ms/frame
    let cells = check_report(&rep, 2, &r);
    assert_eq!(cells, 5 * 4 + 1 + 5 * 2, "{cells} numeric cells");
    assert!(std::fs::read_to_string(rep.join("report.html"))
        .unwrap()
        .contains("<table id=\"temporal\">"));
    let find = |rows: &serde_json::Value, prefix: &str, key: &str| {
        rows.as_array()
            .unwrap()
            .iter()
            .find(|row| row["method"].as_str().unwrap().starts_with(prefix))
            .unwrap_or_else(|| panic!("no row {prefix}"))[key]
            .as_f64()
            .unwrap()
    };
    let te = |prefix: &str| find(&r["temporal"]["rows"], prefix, "temporal_error");
    let acc = "lightspeed tract fp32 + accumulation";
    assert!(te("noisy") > te("Gaussian blur"), "{r}");
    assert!(te("Gaussian blur") > te("lightspeed tract fp32"), "{r}");
    assert!(te(acc) < 0.8 * te("lightspeed tract fp32"), "{r}");
    let psnr = |prefix: &str| find(&r["rows"], prefix, "psnr_db");
    assert!(psnr(acc) >= psnr("lightspeed tract fp32"), "{r}");
    // the paths as an animated PNG: 16 frames (acTL, then one fcTL per frame), a header
    // and two rows of five 128-px columns (noisy | default | accumulation | reference: four
    // without OIDN's frames), each frame decoding to the same size
    let apng = std::fs::read(e.path().join("plots/paths.png")).unwrap();
    let count = |tag: &[u8]| apng.windows(4).filter(|w| *w == tag).count();
    assert_eq!((count(b"acTL"), count(b"fcTL")), (1, 16));
    let first = image::load_from_memory(&apng).unwrap();
    assert_eq!(
        (first.width(), first.height()),
        (4 * 132 + 4, 22 + 2 * 132 + 4)
    );
    // more history, steadier
    assert!(
        te("lightspeed tract fp32 + accumulation α=0.1") < te(acc),
        "{r}"
    );
    // weights outside (0, 1]: one line, exit 2
    let o = e.path().join("den");
    for args in [
        &["eval", dir.to_str().unwrap(), "--accumulate", "0"][..],
        &[
            "denoise",
            dir.to_str().unwrap(),
            "--out",
            o.to_str().unwrap(),
            "--sequence",
            "--sequence-alpha",
            "1.5",
        ][..],
    ] {
        let (rc, _, err) = run_cli(args);
        assert_eq!(rc, 2, "{args:?}: {err}");
        assert!(
            err.contains("must be in (0, 1]") && err.trim().lines().count() == 1,
            "{err}"
        );
    }
    assert!(!o.exists());
}

#[test]
fn preview_writes_a_contact_sheet() {
    let out = tempfile::tempdir().unwrap();
    let png = out.path().join("sheet.png");
    let (rc, _, err) = run_cli(&[
        "dataset",
        "preview",
        sample_dir().to_str().unwrap(),
        "--out",
        png.to_str().unwrap(),
        "--count",
        "6",
        "--columns",
        "3",
    ]);
    assert_eq!(rc, 0, "{err}");
    let img = image::open(&png).unwrap();
    // 3 strips of 4 tiles of 64 px with 2 px gaps; 2 rows
    assert_eq!((img.width(), img.height()), (3 * 256 + 2 * 2, 2 * 64 + 2));
    // no temporary file left behind
    assert_eq!(std::fs::read_dir(out.path()).unwrap().count(), 1);
}

#[test]
fn bad_input_exits_2_with_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // a folder with one good file and one truncated file
    let sample = lightspeed::data::Dataset::open(&sample_dir()).unwrap();
    std::fs::copy(&sample.views[0].noisy, d.join("a.noisy.exr")).unwrap();
    let bytes = std::fs::read(&sample.views[1].noisy).unwrap();
    std::fs::write(d.join("b.noisy.exr"), &bytes[..bytes.len() / 3]).unwrap();
    let (rc, _, err) = run_cli(&["dataset", "info", d.to_str().unwrap()]);
    assert_eq!(rc, 2);
    one_line_error(&err, "b.noisy.exr");

    let (rc, _, err) = run_cli(&["dataset", "info", d.join("nope").to_str().unwrap()]);
    assert_eq!(rc, 2);
    one_line_error(&err, "nope");

    let (rc, _, err) = run_cli(&[
        "dataset",
        "info",
        sample_dir().to_str().unwrap(),
        "--features",
        "rgb,sparkle",
    ]);
    assert_eq!(rc, 2);
    one_line_error(&err, "sparkle");

    // a manifest with a header and no rows says so (it said "no EXR views found")
    let empty = d.join("empty");
    std::fs::create_dir(&empty).unwrap();
    let header = std::fs::read_to_string(sample_dir().join("manifest.csv")).unwrap();
    std::fs::write(empty.join("manifest.csv"), header.lines().next().unwrap()).unwrap();
    let (rc, _, err) = run_cli(&["dataset", "info", empty.to_str().unwrap()]);
    assert_eq!(rc, 2);
    one_line_error(&err, "lists no views");

    // a contact sheet of gigabytes (it aborted)
    let (rc, _, err) = run_cli(&[
        "dataset",
        "preview",
        sample_dir().to_str().unwrap(),
        "--out",
        d.join("big.png").to_str().unwrap(),
        "--scale",
        "1000",
    ]);
    assert_eq!(rc, 2);
    one_line_error(&err, "--scale must be 1..=16");
    assert!(!d.join("big.png").exists());

    // a Blender 4 file without the roughness AOV, asked for it
    let e = tempfile::tempdir().unwrap();
    write_blender_exr(
        &e.path().join("x.exr"),
        4,
        4,
        Layout::SinglePart,
        "ViewLayer",
        &blender4_passes(16, 0.5),
    );
    let (rc, out, err) = run_cli(&[
        "dataset",
        "info",
        e.path().to_str().unwrap(),
        "--features",
        "rgb,roughness_aov",
    ]);
    assert_eq!(rc, 2, "{out}");
    one_line_error(&err, "'Roughness'");

    // a split with no views (a folder without a manifest has no splits)
    let (rc, _, err) = run_cli(&[
        "dataset",
        "preview",
        e.path().to_str().unwrap(),
        "--split",
        "val",
        "--out",
        d.join("s.png").to_str().unwrap(),
    ]);
    assert_eq!(rc, 2);
    one_line_error(&err, "no views in the 'val' split");

    // an output folder that does not exist: error, and nothing written
    let (rc, _, err) = run_cli(&[
        "dataset",
        "preview",
        sample_dir().to_str().unwrap(),
        "--out",
        d.join("missing/s.png").to_str().unwrap(),
    ]);
    assert_eq!(rc, 2);
    one_line_error(&err, "missing");
    let (rc, _, _) = run_cli(&[
        "dataset",
        "preview",
        sample_dir().to_str().unwrap(),
        "--out",
        "x.png",
        "--split",
        "dev",
    ]);
    assert_eq!(rc, 2);
}

/// `dataset/repeat_views.py` (the timing runs' dataset, README "Training speed"): the repeated
/// set reads back with the asked split sizes, keeps every split's key points, and a missing
/// source manifest is one error line and exit 2.
#[test]
fn repeat_views_writes_a_readable_dataset_with_the_asked_sizes() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("repeated");
    let py = |args: &[&str]| run_check_python("dataset/repeat_views.py", args);
    let (rc, _, err) = py(&[
        "--src",
        sample_dir().to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--train",
        "61",
        "--val",
        "10",
        "--test",
        "3",
    ]);
    assert_eq!(rc, 0, "{err}");

    let json = tmp.path().join("info.json");
    let (rc, stdout, err) = run_cli(&[
        "dataset",
        "info",
        out.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ]);
    assert_eq!(rc, 0, "{err}");
    assert!(stdout.contains("views        74 (manifest.csv"), "{stdout}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let count = |s: &str, i: usize| v["splits"][s][["views", "points"][i]].as_u64().unwrap();
    // 61 rows over the sample's 28 train views (16 points) reach every one of them
    assert_eq!((count("train", 0), count("train", 1)), (61, 16));
    assert_eq!((count("val", 0), count("val", 1)), (10, 6));
    assert_eq!(count("test", 0), 3);
    assert!((1..=3).contains(&count("test", 1)));

    // each repeated view's pixels are its source view's (the links resolve to the sample)
    let manifest = std::fs::read_to_string(out.join("manifest.csv")).unwrap();
    let ref_file = manifest
        .lines()
        .nth(1)
        .unwrap()
        .split(',')
        .next_back()
        .unwrap();
    assert_eq!(
        std::fs::read(out.join(ref_file)).unwrap(),
        std::fs::read(sample_dir().join(ref_file)).unwrap()
    );

    let (rc, _, err) = py(&[
        "--src",
        tmp.path().join("nowhere").to_str().unwrap(),
        "--out",
        tmp.path().join("unused").to_str().unwrap(),
    ]);
    assert_eq!(rc, 2, "{err}");
    one_line_error(&err, "nowhere/manifest.csv");
    assert!(!tmp.path().join("unused").exists());
}

/// `dataset/subset.py` (a study's snapshot from its committed manifest): the subset reads back
/// with exactly the manifest's views, their files the source's; a row that is not the source's
/// view and an existing output folder are one error line and exit 2, with nothing written.
#[test]
fn subset_holds_exactly_the_manifests_views() {
    let tmp = tempfile::tempdir().unwrap();
    let src = sample_dir();
    let text = std::fs::read_to_string(src.join("manifest.csv")).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    let manifest = tmp.path().join("subset.csv");
    std::fs::write(&manifest, lines[..6].join("\n") + "\n").unwrap();
    let out = tmp.path().join("subset");
    let py = |m: &std::path::Path, o: &std::path::Path| {
        run_check_python(
            "dataset/subset.py",
            &[
                src.to_str().unwrap(),
                m.to_str().unwrap(),
                "--out",
                o.to_str().unwrap(),
            ],
        )
    };
    let (rc, _, err) = py(&manifest, &out);
    assert_eq!(rc, 0, "{err}");
    let (rc, stdout, err) = run_cli(&["dataset", "info", out.to_str().unwrap()]);
    assert_eq!(rc, 0, "{err}");
    assert!(stdout.contains("views        5 (manifest.csv"), "{stdout}");
    let ref_file = lines[1].split(',').next_back().unwrap();
    assert_eq!(
        std::fs::read(out.join(ref_file)).unwrap(),
        std::fs::read(src.join(ref_file)).unwrap()
    );
    // the output exists now
    let (rc, _, err) = py(&manifest, &out);
    assert_eq!(rc, 2, "{err}");
    one_line_error(&err, "exists");
    // a camera matrix that is not the source's
    let header: Vec<&str> = lines[0].split(',').collect();
    let m00 = header.iter().position(|c| *c == "m00").unwrap();
    let mut cells: Vec<String> = lines[1].split(',').map(String::from).collect();
    cells[m00] = "9.5".into();
    let view = cells[0].clone();
    let bad = tmp.path().join("bad.csv");
    std::fs::write(&bad, format!("{}\n{}\n", lines[0], cells.join(","))).unwrap();
    let unused = tmp.path().join("unused");
    let (rc, _, err) = py(&bad, &unused);
    assert_eq!(rc, 2, "{err}");
    one_line_error(&err, &format!("view {view} is not the same view"));
    assert!(!unused.exists());
}

/// A sequence folder merges with a frames folder: the merged manifest has the path columns,
/// empty on the frames' rows, and reads back as one dataset (views of both, each view once);
/// the merged rows keep every other cell as written.
#[test]
fn sequence_folder_merges_with_a_frames_folder() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let (seq, frames) = (
        root.join("samples/random-seq-test32"),
        root.join("samples/random-test60"),
    );
    let e = tempfile::tempdir().unwrap();
    let out = e.path().join("merged");
    let (rc, stdout, err) = run_cli(&[
        "dataset",
        "merge",
        frames.to_str().unwrap(),
        seq.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(rc, 0, "{err}");
    assert!(stdout.contains("merged 92 views"), "{stdout}");
    let text = std::fs::read_to_string(out.join("manifest.csv")).unwrap();
    let mut rdr = csv::Reader::from_reader(text.as_bytes());
    let head = rdr.headers().unwrap().clone();
    let col = |n: &str| head.iter().position(|h| h == n).unwrap();
    let (path, view) = (col("path"), col("view"));
    let rows: Vec<csv::StringRecord> = rdr.records().map(|r| r.unwrap()).collect();
    let on_path = rows.iter().filter(|r| !r[path].is_empty()).count();
    assert_eq!((rows.len(), on_path), (92, 32));
    // every row's cells are its own folder's, column by column
    for src in [&frames, &seq] {
        let mut r = csv::Reader::from_path(src.join("manifest.csv")).unwrap();
        let h = r.headers().unwrap().clone();
        for row in r.records().map(|r| r.unwrap()) {
            let merged = rows.iter().find(|m| m[view] == row[0]).unwrap();
            for (i, name) in h.iter().enumerate() {
                assert_eq!(&merged[col(name)], &row[i], "view {} {name}", &row[0]);
            }
        }
    }
    let (rc, info, err) = run_cli(&["dataset", "info", out.to_str().unwrap()]);
    assert_eq!(rc, 0, "{err}");
    assert!(info.contains("views        92"), "{info}");
}
