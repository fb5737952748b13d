//! The Python package (`python/`, PyO3 + maturin) as a user calls it: `pytest python/tests`
//! in the checks' virtual environment, against this build's CLI, and `examples/denoise_bpy.py`
//! in Blender's Python (render and denoise in one process). The package must be installed in
//! both first (.ci/run does it; by hand: `MATURIN_PEP517_ARGS="--profile dev"
//! python_check/.venv/bin/pip install ./python` and the same with `python3 -m pip`).

mod common;

#[test]
fn python_package_passes_its_tests_against_the_cli() {
    let py = common::check_python();
    let probe = std::process::Command::new(&py)
        .args(["-c", "import lightspeed, pytest"])
        .output()
        .expect("the checks' Python runs");
    assert!(
        probe.status.success(),
        "the lightspeed Python package (or pytest) is not installed in {}: run \
         `MATURIN_PEP517_ARGS=\"--profile dev\" {} -m pip install ./python` (.ci/run does)\n{}",
        py.display(),
        py.display(),
        String::from_utf8_lossy(&probe.stderr)
    );
    let out = std::process::Command::new(&py)
        .args(["-m", "pytest", "-q", "python/tests"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .env("LIGHTSPEED_BIN", env!("CARGO_BIN_EXE_lightspeed"))
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "{text}");
    assert!(text.contains(" passed"), "{text}");
}

/// `examples/denoise_bpy.py`: a structured scene built and rendered with bpy at 1 spp, denoised
/// in the same Python process, against a 16-spp reference: the denoised frame must be closer
/// to it than the noisy one.
#[test]
fn bpy_example_renders_and_denoises_in_one_process() {
    let py = std::env::var("LIGHTSPEED_PYTHON").unwrap_or_else(|_| "python3".into());
    let out = std::process::Command::new(&py)
        .args([
            "examples/denoise_bpy.py",
            "--spp-ref",
            "16",
            "--scene-id",
            "3",
        ])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("Blender's Python runs");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        out.status.success(),
        "examples/denoise_bpy.py failed (bpy and the lightspeed package must be installed in \
         {py}: `{py} -m pip install -r dataset/requirements.txt` and \
         `MATURIN_PEP517_ARGS=\"--profile dev\" {py} -m pip install ./python`):\n{text}"
    );
    let line = text
        .lines()
        .find(|l| l.starts_with("noisy "))
        .unwrap_or_else(|| panic!("no PSNR line:\n{text}"));
    let db: Vec<f64> = line
        .split_whitespace()
        .filter_map(|w| w.parse().ok())
        .collect();
    assert!(
        db.len() >= 2 && db[1] > db[0],
        "denoised not above noisy: {line}"
    );
}
