//! The C ABI (`capi/`, `include/lightspeed.h`) as an engine calls it: the cdylib built, the
//! C example compiled with `cc` against the header and library, run on two frames of the
//! committed sample laid out as interleaved G-buffer records (a 48-byte pixel stride), and its
//! output compared with the CLI's for the same frames; its error path (a buffer the model
//! needs, left out) returns a status and a message; the header declares exactly the
//! library's exports; the sequence API (`ls_sequence_*`) along a committed camera path equals
//! `lightspeed denoise --sequence`.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::{run_cli, sample_dir};

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// `cargo build -p lightspeed-c` in this build's profile; the library's folder.
fn build_library() -> PathBuf {
    let out = Command::new(env!("CARGO"))
        .args(["build", "--locked", "-p", "lightspeed-c"])
        .current_dir(repo())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // the test binary is target/debug/deps/capi-HASH
    let dir = std::env::current_exe()
        .unwrap()
        .parent()
        .and_then(Path::parent)
        .unwrap()
        .to_path_buf();
    assert!(
        dir.join("liblightspeed_c.so").is_file(),
        "{}",
        dir.display()
    );
    dir
}

fn f32s(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

#[test]
fn c_example_denoises_as_the_cli_and_reports_errors() {
    use lightspeed::data::read_passes;
    let lib = build_library();
    let d = tempfile::tempdir().unwrap();
    let exe = d.path().join("denoise_c");
    let cc = Command::new("cc")
        .args(["-O1", "-Wall", "-Wextra", "-Werror", "-I"])
        .arg(repo().join("capi/include"))
        .arg(repo().join("examples/denoise_c.c"))
        .arg("-L")
        .arg(&lib)
        .args([
            "-llightspeed_c",
            &format!("-Wl,-rpath,{}", lib.display()),
            "-o",
        ])
        .arg(&exe)
        .output()
        .unwrap();
    assert!(
        cc.status.success(),
        "{}",
        String::from_utf8_lossy(&cc.stderr)
    );

    // two frames as 12-float records: color, albedo (diffuse + glossy colour), normal, glossy
    // radiance (direct + indirect)
    let views = ["view_00263", "view_00585"];
    let mut raw = vec![];
    let (mut h, mut w) = (0, 0);
    for v in views {
        let img = read_passes(&sample_dir().join(format!("{v}.noisy.exr"))).unwrap();
        (h, w) = (img.height, img.width);
        let c = img.color3("Combined").unwrap();
        let (a1, a2) = (
            img.color3("Diffuse Color").unwrap(),
            img.color3("Glossy Color").unwrap(),
        );
        let nm = img.color3("Normal").unwrap();
        let (g1, g2) = (
            img.color3("Glossy Direct").unwrap(),
            img.color3("Glossy Indirect").unwrap(),
        );
        for p in 0..h * w {
            raw.extend((0..3).map(|k| c[k][p]));
            raw.extend((0..3).map(|k| a1[k][p] + a2[k][p]));
            raw.extend((0..3).map(|k| nm[k][p]));
            raw.extend((0..3).map(|k| g1[k][p] + g2[k][p]));
        }
    }
    let input = d.path().join("frames.f32");
    std::fs::write(
        &input,
        raw.iter()
            .flat_map(|v| v.to_le_bytes())
            .collect::<Vec<u8>>(),
    )
    .unwrap();
    let output = d.path().join("denoised.f32");
    let run = |extra: &[&str]| {
        Command::new(&exe)
            .arg(&input)
            .args(["2", &h.to_string(), &w.to_string()])
            .arg(&output)
            .args(extra)
            .output()
            .unwrap()
    };
    let o = run(&[]);
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains("model features: rgb,albedo,roughness,normal"),
        "{err}"
    );
    assert!(
        err.contains("without albedo: status 1: the model needs the 'albedo' buffer"),
        "{err}"
    );
    assert!(
        err.contains(
            "overlapping pixels: status 1: color: pixel_byte_stride 8 must be a multiple of 4 \
             and at least 12"
        ),
        "{err}"
    );
    let got = f32s(&std::fs::read(&output).unwrap());
    assert_eq!(got.len(), 2 * h * w * 3);

    // the CLI on the same files (tract, fp32, the built-in default)
    let cli_out = d.path().join("cli");
    let files: Vec<String> = views
        .iter()
        .map(|v| {
            sample_dir()
                .join(format!("{v}.noisy.exr"))
                .display()
                .to_string()
        })
        .collect();
    let mut args = vec!["denoise"];
    args.extend(files.iter().map(String::as_str));
    args.extend(["--out", cli_out.to_str().unwrap()]);
    let (rc, _, e) = run_cli(&args);
    assert_eq!(rc, 0, "{e}");
    let mut want = vec![];
    for v in views {
        let img =
            exr::prelude::read_first_flat_layer_from_file(cli_out.join(format!("{v}.noisy.exr")))
                .unwrap();
        // channels B, G, R (sorted by name)
        let ch: Vec<Vec<f32>> = img
            .layer_data
            .channel_data
            .list
            .iter()
            .map(|c| c.sample_data.values_as_f32().collect())
            .collect();
        want.extend((0..h * w).flat_map(|p| [ch[2][p], ch[1][p], ch[0][p]]));
    }
    let dmax = got
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs() / b.abs().max(1.0))
        .fold(0f32, f32::max);
    assert!(
        dmax <= 1e-6,
        "C against the CLI: max relative difference {dmax}"
    );

    // bad input: an unknown runtime, a file that is not a model
    let builtin = format!("<built-in>/{}", lightspeed::runtime::DEFAULT_MODEL);
    let o = run(&[builtin.as_str(), "tensorrt"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("runtime 'tensorrt': expected tract"), "{err}");
    let readme = repo().join("README.md");
    let o = run(&[readme.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("README.md"), "{err}");
}

/// The header declares exactly the functions the library exports.
#[test]
fn the_header_declares_the_librarys_exports() {
    let lib = build_library();
    let header = std::fs::read_to_string(repo().join("capi/include/lightspeed.h")).unwrap();
    let mut declared: Vec<String> = header
        .split(|c: char| !(c.is_alphanumeric() || c == '_'))
        .filter(|w| w.starts_with("ls_"))
        .map(String::from)
        .collect();
    declared.sort();
    declared.dedup();
    let nm = Command::new("nm")
        .args(["-D", "--defined-only"])
        .arg(lib.join("liblightspeed_c.so"))
        .output()
        .unwrap();
    assert!(nm.status.success());
    let mut exported: Vec<String> = String::from_utf8_lossy(&nm.stdout)
        .lines()
        .filter_map(|l| l.split_whitespace().last())
        .filter(|s| s.starts_with("ls_"))
        .map(String::from)
        .collect();
    exported.sort();
    assert_eq!(declared, exported);
    assert_eq!(declared.len(), 8, "{declared:?}");
}

/// The C sequence API (`ls_sequence_*`, examples/denoise_sequence_c.c) along the first four
/// frames of a committed camera path, against `lightspeed denoise --sequence` on the same
/// files: the recurrent model (its history warped into each frame) and the default per-frame
/// model (its outputs accumulated) alike; a frame without depth is refused with a message.
#[test]
fn c_sequence_example_denoises_a_path_as_the_cli_does() {
    use lightspeed::data::read_passes;
    let lib = build_library();
    let d = tempfile::tempdir().unwrap();
    let exe = d.path().join("denoise_sequence_c");
    let cc = Command::new("cc")
        .args(["-O1", "-Wall", "-Wextra", "-Werror", "-I"])
        .arg(repo().join("capi/include"))
        .arg(repo().join("examples/denoise_sequence_c.c"))
        .arg("-L")
        .arg(&lib)
        .args([
            "-llightspeed_c",
            &format!("-Wl,-rpath,{}", lib.display()),
            "-o",
        ])
        .arg(&exe)
        .output()
        .unwrap();
    assert!(
        cc.status.success(),
        "{}",
        String::from_utf8_lossy(&cc.stderr)
    );
    let seq = repo().join("samples/random-seq-test32");
    let ds = lightspeed::data::Dataset::open(&seq).unwrap();
    let mut views: Vec<&lightspeed::data::View> = ds
        .views
        .iter()
        .filter(|v| {
            v.record.as_ref().and_then(|r| r.path)
                == ds.views[0].record.as_ref().and_then(|r| r.path)
        })
        .collect();
    views.sort_by_key(|v| v.record.as_ref().and_then(|r| r.frame));
    views.truncate(4);
    let (mut raw, mut cams) = (vec![], vec![]);
    let (mut h, mut w) = (0, 0);
    for v in &views {
        let img = read_passes(&v.noisy).unwrap();
        (h, w) = (img.height, img.width);
        let c = img.color3("Combined").unwrap();
        let (a1, a2) = (
            img.color3("Diffuse Color").unwrap(),
            img.color3("Glossy Color").unwrap(),
        );
        let nm = img.color3("Normal").unwrap();
        let (g1, g2) = (
            img.color3("Glossy Direct").unwrap(),
            img.color3("Glossy Indirect").unwrap(),
        );
        let depth = img.scalar("Depth").unwrap();
        for p in 0..h * w {
            raw.extend((0..3).map(|k| c[k][p]));
            raw.extend((0..3).map(|k| a1[k][p] + a2[k][p]));
            raw.extend((0..3).map(|k| nm[k][p]));
            raw.extend((0..3).map(|k| g1[k][p] + g2[k][p]));
            raw.push(depth[p]);
        }
        let r = v.record.as_ref().unwrap();
        cams.extend(r.camera().iter().flatten());
        cams.push(r.fov_deg.unwrap());
    }
    let bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let (input, cameras) = (d.path().join("frames.f32"), d.path().join("cameras.f32"));
    std::fs::write(&input, bytes(&raw)).unwrap();
    std::fs::write(&cameras, bytes(&cams)).unwrap();
    let files: Vec<String> = views
        .iter()
        .map(|v| v.noisy.display().to_string())
        .collect();
    for model in [
        repo().join("models/rs-d3w16-k5s4-pooled-rec.onnx"),
        repo().join("models/mixed-k9s2-w32.onnx"),
    ] {
        let output = d.path().join("denoised.f32");
        let o = Command::new(&exe)
            .arg(&input)
            .arg(&cameras)
            .args(["4", &h.to_string(), &w.to_string()])
            .arg(&output)
            .arg(&model)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr).into_owned();
        assert!(o.status.success(), "{err}");
        assert!(
            err.contains("without depth: status 1: depth: the image (or its data) is NULL"),
            "{err}"
        );
        let got = f32s(&std::fs::read(&output).unwrap());
        let cli_out = d.path().join(format!(
            "cli-{}",
            model.file_stem().unwrap().to_string_lossy()
        ));
        let mut args = vec!["denoise"];
        args.extend(files.iter().map(String::as_str));
        args.extend([
            "--sequence",
            "--model",
            model.to_str().unwrap(),
            "--out",
            cli_out.to_str().unwrap(),
        ]);
        let (rc, _, e) = run_cli(&args);
        assert_eq!(rc, 0, "{e}");
        let mut want = vec![];
        for v in &views {
            let name = v.noisy.file_name().unwrap();
            let img = exr::prelude::read_first_flat_layer_from_file(cli_out.join(name)).unwrap();
            let ch: Vec<Vec<f32>> = img
                .layer_data
                .channel_data
                .list
                .iter()
                .map(|c| c.sample_data.values_as_f32().collect())
                .collect();
            want.extend((0..h * w).flat_map(|p| [ch[2][p], ch[1][p], ch[0][p]]));
        }
        assert_eq!(got.len(), want.len());
        let dmax = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs() / b.abs().max(1.0))
            .fold(0f32, f32::max);
        assert!(
            dmax <= 1e-5,
            "{}: C against the CLI: max relative difference {dmax}",
            model.display()
        );
    }
}
