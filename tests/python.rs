//! The Python package (`python/`, PyO3 + maturin) as a user calls it: `pytest python/tests`
//! in the checks' virtual environment, against this build's CLI. The package must be installed
//! there first (.ci/run does it; by hand: `MATURIN_PEP517_ARGS="--profile dev"
//! python_check/.venv/bin/pip install ./python`).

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
