//! The Blender script must never silently rot: render a tiny sweep with the real bpy (2 points ×
//! 1 height × 2 angles at 4 spp), in two runs to exercise resuming, and read it back with
//! `lightspeed dataset info`. Needs `pip install bpy==5.0.1` (Python 3.11), as `.ci/run` does.

mod common;

use std::path::Path;
use std::process::Command;

fn python() -> String {
    std::env::var("LIGHTSPEED_PYTHON").unwrap_or_else(|_| "python3".into())
}

fn render(out: &Path, extra: &[&str]) -> String {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("dataset/render_cycles.py");
    let o = Command::new(python())
        .arg(&script)
        .args([
            "--out",
            out.to_str().unwrap(),
            "--points",
            "2",
            "--heights",
            "1",
            "--angles",
            "2",
        ])
        .args(["--spp-noisy", "4", "--spp-ref", "4", "--threads", "2"])
        .args(extra)
        .output()
        .expect("run python3");
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        o.status.success(),
        "render_cycles.py failed (is bpy installed? pip install bpy==5.0.1):\n{stdout}\n{stderr}"
    );
    stdout
}

#[test]
fn tiny_sweep_renders_resumes_and_reads_back() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("tiny");
    let blend = dir.path().join("plaza.blend");
    let first = render(
        &out,
        &["--max-views", "3", "--save-blend", blend.to_str().unwrap()],
    );
    assert!(
        first.contains("4 views in the sweep") && first.contains("0 done, 3 to render"),
        "{first}"
    );
    let second = render(&out, &[]);
    assert!(
        second.contains("3 done, 1 to render"),
        "resume did not skip finished views:\n{second}"
    );
    assert!(second.contains("manifest.csv has 4 views"), "{second}");
    // no temporary files left behind
    for e in std::fs::read_dir(&out).unwrap() {
        let name = e.unwrap().file_name().into_string().unwrap();
        assert!(!name.contains(".tmp"), "left {name}");
    }
    let (rc, info, err) = common::run_cli(&["dataset", "info", out.to_str().unwrap()]);
    assert_eq!(rc, 0, "{err}");
    assert!(info.contains("views        4 (manifest.csv"), "{info}");
    assert!(info.contains("noisy 4, reference 4"), "{info}");
    assert!(
        info.contains("available: rgb, albedo, roughness, roughness_aov, normal, relnormal, depth"),
        "{info}"
    );
    // 2 points split 60/20/20 -> one train and one test point, each with its 2 views
    assert!(
        info.contains("train       2           1") && info.contains("test        2           1"),
        "{info}"
    );
}
