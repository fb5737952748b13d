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
    let size = Vec2(w, h);
    let encoding = Encoding {
        compression: Compression::ZIP16,
        ..Encoding::default()
    };
    let mut layers: Vec<Layer<AnyChannels<FlatSamples>>> = Vec::new();
    match layout {
        Layout::SinglePart => {
            let mut list = SmallVec::new();
            for (pass, chans) in passes {
                for (l, px) in chans {
                    list.push(channel(format!("{view_layer}.{pass}.{l}"), px));
                }
            }
            layers.push(Layer::new(
                size,
                LayerAttributes::default(),
                encoding,
                AnyChannels::sort(list),
            ));
        }
        Layout::MultiPart => {
            for (pass, chans) in passes {
                let list = chans
                    .iter()
                    .map(|(l, px)| channel(format!("{view_layer}.{pass}.{l}"), px))
                    .collect();
                layers.push(Layer::new(
                    size,
                    LayerAttributes::named(format!("{view_layer}.{pass}").as_str()),
                    encoding,
                    AnyChannels::sort(list),
                ));
            }
        }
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
