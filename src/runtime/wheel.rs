//! Where the runtimes' native libraries come from: PyPI wheels, found by asking Python where
//! the package lives (nothing is downloaded), each loaded once per process.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::Result;

use crate::error::UsageError;

/// Where a runtime's native library comes from: a PyPI wheel's package folder.
pub struct WheelLibrary {
    /// The runtime's name, for messages.
    pub runtime: &'static str,
    /// What the library is, for messages.
    pub what: &'static str,
    /// An environment variable that names the library file (checked first).
    pub env_var: &'static str,
    /// The Python package that ships it, and the folder inside the package.
    pub package: &'static str,
    pub subdir: &'static str,
    /// The start of the library's file name (`libonnxruntime.so`).
    pub prefix: &'static str,
    /// The one pip command that installs it.
    pub install_hint: &'static str,
}

/// A file of the repository (`rel`, e.g. `samples/plaza48`) found from where lightspeed runs:
/// the working directory, then the executable's folder and its parents (a binary in
/// `target/release/` or `target/debug/deps/` finds the checkout it was built in, wherever it
/// is run from; nothing of the build machine's path is baked into the binary).
pub fn find_shipped(rel: &str) -> Option<PathBuf> {
    let here = PathBuf::from(".").join(rel);
    if here.exists() {
        return Some(here);
    }
    let exe = std::env::current_exe().ok()?;
    exe.ancestors()
        .skip(1)
        .take(5)
        .map(|d| d.join(rel))
        .find(|p| p.exists())
}

/// Python interpreters asked where a package lives, in order: `LIGHTSPEED_PYTHON`, `python3`,
/// and the checks' virtual environment (python_check/.venv, see [`find_shipped`]).
fn pythons() -> Vec<PathBuf> {
    let mut v = vec![];
    if let Ok(p) = std::env::var("LIGHTSPEED_PYTHON") {
        v.push(PathBuf::from(p));
    }
    v.push("python3".into());
    if let Some(p) = find_shipped("python_check/.venv/bin/python") {
        v.push(p);
    }
    v
}

/// Find a wheel's native library: the environment variable, else the newest file named
/// `prefix*` in the package's folder, asking each of [`pythons`] where the package is.
pub fn find_wheel_library(lib: &WheelLibrary) -> Result<PathBuf, UsageError> {
    if let Ok(p) = std::env::var(lib.env_var) {
        let p = PathBuf::from(p);
        if p.is_file() {
            return Ok(p);
        }
        return Err(UsageError(format!(
            "{}={}: no such file (install the library with `{}`)",
            lib.env_var,
            p.display(),
            lib.install_hint
        )));
    }
    let script = format!(
        "import {0}, os; print(os.path.join(os.path.dirname({0}.__file__), '{1}'))",
        lib.package, lib.subdir
    );
    for py in pythons() {
        let Ok(out) = std::process::Command::new(&py)
            .args(["-c", &script])
            .output()
        else {
            continue;
        };
        if !out.status.success() {
            continue;
        }
        let dir = PathBuf::from(String::from_utf8_lossy(&out.stdout).trim());
        if let Ok(rd) = std::fs::read_dir(&dir) {
            let mut libs: Vec<PathBuf> = rd
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| {
                    p.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.starts_with(lib.prefix))
                })
                .collect();
            libs.sort();
            if let Some(l) = libs.pop() {
                return Ok(l);
            }
        }
    }
    Err(UsageError(format!(
        "runtime {}: {} not found (set {} to a {}, or install it with `{}`)",
        lib.runtime, lib.what, lib.env_var, lib.prefix, lib.install_hint
    )))
}

/// Find `lib` and load it with `load` once per process (the `cell` keeps the result): the
/// loaded value, or the one-line usage error, which a later call returns again without
/// searching. `load`'s error is said with the reinstall command.
pub fn load_once<T: Send + Sync>(
    cell: &'static OnceLock<Result<T, String>>,
    lib: &WheelLibrary,
    load: impl FnOnce(&Path) -> Result<T, String>,
) -> Result<&'static T> {
    let r = cell.get_or_init(|| {
        let path = find_wheel_library(lib).map_err(|e| e.0)?;
        load(&path).map_err(|e| {
            format!(
                "runtime {}: {e} (reinstall with `{}`)",
                lib.runtime, lib.install_hint
            )
        })
    });
    r.as_ref().map_err(|e| UsageError(e.clone()).into())
}
