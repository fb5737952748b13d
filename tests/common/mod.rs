//! Test helpers: write EXR files laid out the way Blender 4 and Blender 5 write them.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use exr::prelude::*;

/// One pass: its name as the writing Blender version spells it, and (letter, pixels) channels.
pub type PassData = (&'static str, Vec<(&'static str, Vec<f32>)>);

#[derive(Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// Blender 4: one part, every channel named `<ViewLayer>.<Pass>.<Channel>`.
    SinglePart,
    /// Blender 5: one part per pass, named `<ViewLayer>.<Pass>`, channels with full names.
    MultiPart,
}

fn channel(full: String, px: &[f32]) -> AnyChannel<FlatSamples> {
    AnyChannel::new(
        full.as_str(),
        FlatSamples::F16(px.iter().map(|&v| f16::from_f32(v)).collect()),
    )
}

pub fn write_blender_exr(
    path: &Path,
    w: usize,
    h: usize,
    layout: Layout,
    view_layer: &str,
    passes: &[PassData],
) {
    write_blender_exr_layers(path, w, h, layout, &[(view_layer, passes)]);
}

/// Several view layers in one file (as Blender writes a scene with more than one), each with
/// its passes.
pub fn write_blender_exr_layers(
    path: &Path,
    w: usize,
    h: usize,
    layout: Layout,
    view_layers: &[(&str, &[PassData])],
) {
    let size = Vec2(w, h);
    let encoding = Encoding {
        compression: Compression::ZIP16,
        ..Encoding::default()
    };
    let mut layers: Vec<Layer<AnyChannels<FlatSamples>>> = Vec::new();
    // Blender 4: every view layer's channels in the one part
    let mut single = SmallVec::new();
    for &(view_layer, passes) in view_layers {
        for (pass, chans) in passes {
            let list = chans
                .iter()
                .map(|(l, px)| channel(format!("{view_layer}.{pass}.{l}"), px));
            match layout {
                Layout::SinglePart => single.extend(list),
                Layout::MultiPart => layers.push(Layer::new(
                    size,
                    LayerAttributes::named(format!("{view_layer}.{pass}").as_str()),
                    encoding,
                    AnyChannels::sort(list.collect()),
                )),
            }
        }
    }
    if layout == Layout::SinglePart {
        layers.push(Layer::new(
            size,
            LayerAttributes::default(),
            encoding,
            AnyChannels::sort(single),
        ));
    }
    let image = Image::from_layers(
        ImageAttributes::new(IntegerBounds::from_dimensions(size)),
        layers,
    );
    image.write().to_file(path).expect("write test EXR");
}

/// A constant-valued set of all the passes the default features need, in Blender 4 naming.
pub fn blender4_passes(n: usize, value: f32) -> Vec<PassData> {
    let c = |v: f32| vec![v; n];
    let rgb = |v: f32| vec![("R", c(v)), ("G", c(v)), ("B", c(v))];
    vec![
        (
            "Combined",
            vec![
                ("R", c(value)),
                ("G", c(value)),
                ("B", c(value)),
                ("A", c(1.0)),
            ],
        ),
        ("Depth", vec![("Z", c(2.0))]),
        ("Normal", vec![("X", c(0.0)), ("Y", c(0.0)), ("Z", c(1.0))]),
        ("DiffCol", rgb(0.5)),
        ("GlossCol", rgb(0.25)),
        ("GlossDir", rgb(0.5)),
        ("GlossInd", rgb(0.5)),
    ]
}

/// The committed sample dataset.
pub fn sample_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("samples/plaza48")
}

pub fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_lightspeed")
}

/// Run the CLI; (exit code, stdout, stderr).
pub fn run_cli(args: &[&str]) -> (i32, String, String) {
    let out = std::process::Command::new(bin())
        .args(args)
        .output()
        .expect("run lightspeed");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Run a script of this repository with the checks' Python; (exit code, stdout, stderr).
pub fn run_check_python(script: &str, args: &[&str]) -> (i32, String, String) {
    let out = std::process::Command::new(check_python())
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join(script))
        .args(args)
        .output()
        .expect("run python");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// The Python of the ONNX checks: `LIGHTSPEED_CHECK_PYTHON`, else python_check/.venv (which
/// .ci/run and the README's test command create). Missing is a failure with the fix, not a skip.
pub fn check_python() -> PathBuf {
    if let Ok(p) = std::env::var("LIGHTSPEED_CHECK_PYTHON") {
        return p.into();
    }
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("python_check/.venv/bin/python");
    assert!(
        p.is_file(),
        "{} is missing: run `python3 -m venv python_check/.venv && \
         python_check/.venv/bin/pip install -r python_check/requirements.txt`",
        p.display()
    );
    p
}

/// Whether /proc/cpuinfo's flags name any of `flags`, read here rather than through
/// `lightspeed::cpu`, so that a test does not trust the capability function it checks. `None`
/// where there is no cpuinfo to read.
#[allow(dead_code)]
pub fn cpuinfo_has_any(flags: &[&str]) -> Option<bool> {
    let text = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("flags"))?;
    Some(line.split_whitespace().any(|f| flags.contains(&f)))
}

/// OpenVINO computes in bf16 / f16 only on CPUs with these units (its CPU plugin's hardware
/// check: AVX512-BF16 or AMX-BF16; AVX512-FP16 or AMX-FP16; AVX-NE-CONVERT for both).
#[allow(dead_code)]
pub fn cpu_has_openvino_units(precision: &str) -> bool {
    let flags: &[&str] = match precision {
        "bf16" => &["avx512_bf16", "amx_bf16", "avx_ne_convert"],
        "fp16" => &["avx512_fp16", "amx_fp16", "avx_ne_convert"],
        _ => return true,
    };
    cpuinfo_has_any(flags).unwrap_or(true)
}

/// A report folder (`eval --report`, `study --report`) checked as a person would open it:
/// report.html is one well-formed page that loads nothing from the network, holds `images`
/// inline PNGs that decode, and each number of its tables equals the value of report.json
/// (`report`) that its `data-pointer` names, shown rounded. Returns how many numbers it checked.
#[allow(dead_code)]
pub fn check_report(dir: &Path, images: usize, report: &serde_json::Value) -> usize {
    use base64::Engine as _;
    let html = std::fs::read_to_string(dir.join("report.html")).unwrap();
    // well formed: every element opened is closed, in order (void elements excepted)
    assert!(html.starts_with("<!DOCTYPE html>"));
    let mut stack: Vec<String> = vec![];
    let mut rest = html.as_str();
    while let Some(i) = rest.find('<') {
        let j = rest[i..].find('>').expect("an unclosed tag") + i;
        let tag = &rest[i + 1..j];
        rest = &rest[j + 1..];
        if tag.starts_with('!') {
            continue;
        }
        let name: String = tag
            .trim_start_matches('/')
            .chars()
            .take_while(|c| c.is_ascii_alphanumeric())
            .collect();
        if ["meta", "img", "br", "link"].contains(&name.as_str()) {
            continue;
        }
        if tag.starts_with('/') {
            assert_eq!(stack.pop().as_deref(), Some(name.as_str()), "</{name}>");
        } else {
            stack.push(name);
        }
    }
    assert!(stack.is_empty(), "unclosed: {stack:?}");
    assert!(!html.contains("http://") && !html.contains("https://") && !html.contains("<script"));
    // every image is an inline PNG that decodes
    let imgs: Vec<&str> = html.split("src=\"data:image/png;base64,").skip(1).collect();
    assert_eq!(imgs.len(), images, "inline images");
    for b in imgs {
        let bytes = base64::engine::general_purpose::STANDARD
            .decode(&b[..b.find('"').unwrap()])
            .unwrap();
        let img = image::load_from_memory(&bytes).unwrap();
        assert!(img.width() > 100 && img.height() > 100);
    }
    // every number of the tables is the JSON's, shown rounded
    let mut cells = 0;
    for cell in html.split("<td class=\"num\" data-pointer=\"").skip(1) {
        let pointer = &cell[..cell.find('"').unwrap()];
        let value = {
            let s = &cell[cell.find("data-value=\"").unwrap() + 12..];
            &s[..s.find('"').unwrap()]
        };
        let text = &cell[cell.find('>').unwrap() + 1..cell.find("</td>").unwrap()];
        let shown: f64 = text.parse().unwrap();
        let decimals = text.split('.').nth(1).map_or(0, str::len) as i32;
        let want = report
            .pointer(pointer)
            .and_then(|v| v.as_f64())
            .unwrap_or_else(|| panic!("{pointer} is not a number of report.json"));
        // exact up to serde_json's parser, which may land one ULP off without float_roundtrip
        let exact: f64 = value.parse().unwrap();
        assert!(
            (exact - want).abs() <= 4.0 * f64::EPSILON * want.abs().max(1.0),
            "{pointer}: {exact} vs {want}"
        );
        assert!(
            (shown - want).abs() <= 0.5 * 10f64.powi(-decimals) + 1e-9,
            "{pointer}: {shown} vs {want}"
        );
        cells += 1;
    }
    cells
}
