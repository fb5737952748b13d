//! The Blender script must never silently rot: render a tiny sweep with the real bpy (2 points ×
//! 1 height × 2 angles at 4 spp), in two runs to exercise resuming, and read it back with
//! `lightspeed dataset info`. Needs `pip install bpy==5.0.1` (Python 3.11), as `.ci/run` does.

mod common;

use std::path::Path;
use std::process::Command;

use common::run_cli;

fn repo_file(rel: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(rel)
}

fn python() -> String {
    std::env::var("LIGHTSPEED_PYTHON").unwrap_or_else(|_| "python3".into())
}

/// Runs the script on the tiny sweep (2 points x 1 height x 2 angles at 4 spp) plus `extra`.
fn run_script(out: &Path, extra: &[&str]) -> std::process::Output {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("dataset/render_cycles.py");
    Command::new(python())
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
        .expect("run python3")
}

fn render(out: &Path, extra: &[&str]) -> String {
    let o = run_script(out, extra);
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
    // (split, family, views, key points, scenes)
    let row = |want: &[&str]| {
        info.lines()
            .any(|l| l.split_whitespace().collect::<Vec<_>>() == want)
    };
    assert!(
        row(&["train", "all", "2", "1", "1"]) && row(&["test", "all", "2", "1", "1"]),
        "{info}"
    );
    assert!(info.contains("family       plaza"), "{info}");
}

#[test]
fn view_ids_render_exactly_the_named_views_of_the_sweep() {
    // the whole tiny sweep once, then views 0 and 3 alone (as listed in a file naming
    // view_NNNNN files, the way an eval JSON or a manifest does): same rows, same pixels
    let dir = tempfile::tempdir().unwrap();
    let (all, some) = (dir.path().join("all"), dir.path().join("some"));
    render(&all, &[]);
    let list = dir.path().join("ids.json");
    std::fs::write(
        &list,
        r#"{"files": ["view_00000.noisy.exr", "view_00003.noisy.exr"]}"#,
    )
    .unwrap();
    let arg = format!("@{}", list.display());
    let log = render(&some, &["--view-ids", &arg]);
    assert!(log.contains("names 2 of the sweep's 4 views"), "{log}");
    assert!(log.contains("manifest.csv has 2 views"), "{log}");
    let full = manifest_without_timings(&all);
    let part = manifest_without_timings(&some);
    assert_eq!(
        part,
        vec![full[0].clone(), full[1].clone(), full[4].clone()]
    );
    assert_eq!(pass_means(&some).len(), pass_means(&all).len());
    for v in ["view_00000", "view_00003"] {
        for kind in ["noisy", "ref"] {
            let bits = |d: &Path| {
                let img =
                    lightspeed::data::read_passes(&d.join(format!("{v}.{kind}.exr"))).unwrap();
                img.passes
                    .into_iter()
                    .map(|(name, p)| {
                        let ch: Vec<(String, Vec<u32>)> = p
                            .channels
                            .into_iter()
                            .map(|(c, px)| (c, px.iter().map(|x| x.to_bits()).collect()))
                            .collect();
                        (name, ch)
                    })
                    .collect::<Vec<_>>()
            };
            assert!(
                bits(&all) == bits(&some),
                "{v}.{kind} differs from the full run's"
            );
        }
    }
    // an id outside the sweep: one line, exit 2, nothing rendered
    let bad = dir.path().join("bad");
    let o = run_script(&bad, &["--view-ids", "0,9"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("1 ids are not in this sweep of 4 views"),
        "{err}"
    );
    assert!(!bad.join("manifest.csv").exists());
}

/// `render_cycles.py --family FAMILY` (random or structured) with the CI's tiny sweep: `n`
/// scenes from `start`, 1 point x 1 height x 2 angles at 4 spp.
fn render_family(family: &str, out: &Path, start: u32, n: u32, extra: &[&str]) -> String {
    let (s, n) = (start.to_string(), n.to_string());
    render(
        out,
        &[
            &["--family", family, "--scene-start", &s, "--scenes", &n][..],
            &["--points", "1", "--heights", "1"][..],
            extra,
        ]
        .concat(),
    )
}

fn render_random(out: &Path, start: u32, n: u32, extra: &[&str]) -> String {
    render_family("random", out, start, n, extra)
}

#[test]
fn splits_renders_only_the_scenes_of_the_named_splits() {
    // scene ids 0..9 are one block: 6 train, 2 val, 2 test scenes; `--splits val` builds and
    // renders the 2 val scenes only, with the same split every full run gives them
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("val-only");
    let log = render_random(&out, 0, 10, &["--splits", "val", "--angles", "1"]);
    assert!(log.contains("10 scenes x 1 views"), "{log}");
    assert!(
        log.contains("2 scenes in shard 1/1, 0 done, 2 to render"),
        "{log}"
    );
    let rows = manifest_without_timings(&out);
    let header: Vec<&str> = rows[0].split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let (split, scene) = (col("split"), col("scene"));
    let mut scenes: Vec<String> = Vec::new();
    for r in &rows[1..] {
        let f: Vec<&str> = r.split(',').collect();
        assert_eq!(f[split], "val", "{r}");
        if !scenes.iter().any(|s| s == f[scene]) {
            scenes.push(f[scene].to_string());
        }
    }
    assert_eq!((rows.len() - 1, scenes.len()), (2, 2), "{rows:?}");
}

/// The manifest without its render-time columns (which differ from run to run).
fn manifest_without_timings(dir: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(dir.join("manifest.csv")).unwrap();
    let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    let keep: Vec<usize> = (0..header.len())
        .filter(|&i| !header[i].starts_with("seconds_"))
        .collect();
    text.lines()
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            keep.iter().map(|&i| f[i]).collect::<Vec<_>>().join(",")
        })
        .collect()
}

/// The mean of every pass over a folder, from `dataset info --json`.
fn pass_means(dir: &Path) -> Vec<(String, f64)> {
    let json = dir.with_extension("info.json");
    let (rc, _, err) = common::run_cli(&[
        "dataset",
        "info",
        dir.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ]);
    assert_eq!(rc, 0, "{err}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap();
    v["passes"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(k, p)| (k.clone(), p["mean"].as_f64().unwrap()))
        .collect()
}

#[test]
fn random_family_is_deterministic_per_seed_and_differs_per_scene() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    let log = render_random(&a, 0, 2, &[]);
    assert!(
        log.contains("2 scenes x 2 views (1 points x 1 heights x 2 angles)"),
        "{log}"
    );
    assert!(log.contains("manifest.csv has 4 views"), "{log}");
    render_random(&b, 0, 2, &[]);
    let (ma, mb) = (manifest_without_timings(&a), manifest_without_timings(&b));
    assert_eq!(ma, mb, "the same seed wrote different manifests");
    assert!(ma[0].starts_with("view,scene,family,point,"), "{}", ma[0]);
    assert_eq!(
        pass_means(&a),
        pass_means(&b),
        "the same seed rendered different images"
    );

    // scene 0 and scene 1 are different scenes: their albedo and radiance statistics differ
    let (s0, s1) = (dir.path().join("s0"), dir.path().join("s1"));
    render_random(&s0, 0, 1, &[]);
    render_random(&s1, 1, 1, &[]);
    let (p0, p1) = (pass_means(&s0), pass_means(&s1));
    for pass in ["noisy/Denoising Albedo", "ref/Combined"] {
        let m = |p: &Vec<(String, f64)>| p.iter().find(|(k, _)| k == pass).unwrap().1;
        assert!(
            (m(&p0) - m(&p1)).abs() > 1e-4,
            "{pass}: scenes 0 and 1 have the same mean {}",
            m(&p0)
        );
    }
    // a different seed gives a different scene 0
    let c = dir.path().join("c");
    render_random(&c, 0, 1, &["--seed", "7"]);
    assert_ne!(pass_means(&c), p0, "seed 7 rendered seed 0's scene 0");

    // the views of one scene share its split, and `dataset info` counts scenes per split
    let (rc, info, err) = common::run_cli(&["dataset", "info", a.to_str().unwrap()]);
    assert_eq!(rc, 0, "{err}");
    assert!(
        info.contains("split   family      views  key points  scenes"),
        "{info}"
    );
    assert!(info.contains("family       random"), "{info}");
    let rows: Vec<Vec<String>> = ma[1..]
        .iter()
        .map(|l| l.split(',').map(String::from).collect())
        .collect();
    for r in &rows {
        let same_scene: Vec<&Vec<String>> = rows.iter().filter(|o| o[1] == r[1]).collect();
        assert!(
            same_scene.iter().all(|o| o[9] == r[9]),
            "scene {} split apart",
            r[1]
        );
        assert_eq!(r[2], "random");
    }
}

fn render_structured(out: &Path, start: u32, n: u32, extra: &[&str]) -> String {
    render_family("structured", out, start, n, extra)
}

#[test]
fn structured_family_is_deterministic_differs_per_scene_and_merges_with_random() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    let log = render_structured(&a, 0, 2, &[]);
    assert!(
        log.contains("structured family, 2 scenes x 2 views (1 points x 1 heights x 2 angles)"),
        "{log}"
    );
    assert!(log.contains("manifest.csv has 4 views"), "{log}");
    render_structured(&b, 0, 2, &[]);
    let (ma, mb) = (manifest_without_timings(&a), manifest_without_timings(&b));
    assert_eq!(ma, mb, "the same seed wrote different manifests");
    let means = pass_means(&a);
    assert_eq!(
        means,
        pass_means(&b),
        "the same seed rendered different images"
    );
    let header: Vec<&str> = ma[0].split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let rows: Vec<Vec<&str>> = ma[1..].iter().map(|l| l.split(',').collect()).collect();
    for r in &rows {
        assert_eq!(r[col("family")], "structured", "{r:?}");
        // view ids of the family start at 10,000,000: no clash with the random family's
        assert!(
            r[col("view")].parse::<u32>().unwrap() >= 10_000_000,
            "{r:?}"
        );
        // robot to eye height, not above
        assert!(
            r[col("height_m")].parse::<f64>().unwrap() <= 1.7 + 1e-9,
            "{r:?}"
        );
        let same_scene = rows.iter().filter(|o| o[col("scene")] == r[col("scene")]);
        assert!(
            same_scene
                .clone()
                .all(|o| o[col("split")] == r[col("split")]),
            "scene {} split apart",
            r[col("scene")]
        );
    }
    // the scene record names the kind of scene and its light
    let rec = std::fs::read_to_string(a.join(".meta/structured_00000.json")).unwrap();
    assert!(
        rec.contains("\"layout\"") && rec.contains("\"lighting\""),
        "{rec}"
    );

    // scenes 0 and 1 differ; so does scene 0 of another seed
    let (s0, s1, c) = (
        dir.path().join("s0"),
        dir.path().join("s1"),
        dir.path().join("c"),
    );
    render_structured(&s0, 0, 1, &[]);
    render_structured(&s1, 1, 1, &[]);
    render_structured(&c, 0, 1, &["--seed", "7"]);
    let (p0, p1) = (pass_means(&s0), pass_means(&s1));
    for pass in ["noisy/Denoising Albedo", "ref/Combined"] {
        let m = |p: &Vec<(String, f64)>| p.iter().find(|(k, _)| k == pass).unwrap().1;
        assert!(
            (m(&p0) - m(&p1)).abs() > 1e-4,
            "{pass}: scenes 0 and 1 have the same mean {}",
            m(&p0)
        );
    }
    assert_ne!(pass_means(&c), p0, "seed 7 rendered seed 0's scene 0");

    // a random and a structured folder merge without offsets; `dataset info` counts each
    // family's scenes and views per split
    let r = dir.path().join("r");
    render_random(&r, 0, 2, &[]);
    let merged = dir.path().join("merged");
    let (rc, out, err) = common::run_cli(&[
        "dataset",
        "merge",
        r.to_str().unwrap(),
        a.to_str().unwrap(),
        "--out",
        merged.to_str().unwrap(),
    ]);
    assert_eq!(rc, 0, "{err}");
    assert!(
        out.contains("merged 8 views of 4 scenes from 2 folders"),
        "{out}"
    );
    assert!(merged.join(".meta/structured_00001.json").is_file());
    assert!(merged.join(".meta/scene_00001.json").is_file());
    let (rc, info, err) = common::run_cli(&["dataset", "info", merged.to_str().unwrap()]);
    assert_eq!(rc, 0, "{err}");
    let count_of = |family: &str| -> usize {
        info.lines()
            .filter(|l| l.split_whitespace().any(|w| w == family))
            .map(|l| {
                let w: Vec<&str> = l.split_whitespace().collect();
                let i = w.iter().position(|x| *x == family).unwrap();
                w[i + 1].parse::<usize>().unwrap()
            })
            .sum()
    };
    assert_eq!(
        (count_of("random"), count_of("structured")),
        (4, 4),
        "{info}"
    );

    // a structured scene in two splits is refused by the manifest check, naming it
    let text = std::fs::read_to_string(a.join("manifest.csv")).unwrap();
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    let split_col = col("split");
    let first_scene = rows[0][col("scene")].to_string();
    let other = if rows[0][split_col] == "train" {
        "test"
    } else {
        "train"
    };
    let mut changed = false;
    for l in lines.iter_mut().skip(1) {
        let mut f: Vec<String> = l.split(',').map(String::from).collect();
        if f[col("scene")] == first_scene && !changed {
            f[split_col] = other.to_string();
            changed = true;
        }
        *l = f.join(",");
    }
    std::fs::write(a.join("manifest.csv"), lines.join("\n") + "\n").unwrap();
    let (rc, _, err) = common::run_cli(&["dataset", "info", a.to_str().unwrap()]);
    assert_eq!(rc, 2, "{err}");
    assert!(
        err.contains(&format!("scene {first_scene} (structured) is in both")),
        "{err}"
    );
}

#[test]
fn shards_render_disjoint_scenes_and_merge_into_one_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let (k1, k2, merged) = (
        dir.path().join("k1"),
        dir.path().join("k2"),
        dir.path().join("merged"),
    );
    let l1 = render_random(&k1, 0, 2, &["--shard", "1/2"]);
    let l2 = render_random(&k2, 0, 2, &["--shard", "2/2"]);
    assert!(
        l1.contains("1 scenes in shard 1/2") && l1.contains("manifest.csv has 2 views"),
        "{l1}"
    );
    assert!(l2.contains("manifest.csv has 2 views"), "{l2}");
    let (rc, out, err) = common::run_cli(&[
        "dataset",
        "merge",
        k1.to_str().unwrap(),
        k2.to_str().unwrap(),
        "--out",
        merged.to_str().unwrap(),
    ]);
    assert_eq!(rc, 0, "{err}");
    assert!(
        out.contains("merged 4 views of 2 scenes from 2 folders"),
        "{out}"
    );
    // the merged folder is what one unsharded run writes (but for render times)
    let whole = dir.path().join("whole");
    render_random(&whole, 0, 2, &[]);
    assert_eq!(
        manifest_without_timings(&merged),
        manifest_without_timings(&whole)
    );
    assert_eq!(pass_means(&merged), pass_means(&whole));
    // the render script resumes in the merged folder: nothing left to do, nothing forgotten
    let again = render_random(&merged, 0, 2, &[]);
    assert!(
        again.contains("2 done, 0 to render") && again.contains("has 4 views"),
        "{again}"
    );

    // merging a shard twice is refused (view ids in two inputs), and writes nothing
    let dup = dir.path().join("dup");
    let (rc, _, err) = common::run_cli(&[
        "dataset",
        "merge",
        k1.to_str().unwrap(),
        k1.to_str().unwrap(),
        "--out",
        dup.to_str().unwrap(),
    ]);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("view 0 is also in"), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(!dup.exists(), "a refused merge created its output folder");
    // with --view-offsets the same folder merges twice: the second copy's views get ids + 1000
    // and files named after them (links to the same renders)
    let renum = dir.path().join("renum");
    let (rc, out, err) = common::run_cli(&[
        "dataset",
        "merge",
        k1.to_str().unwrap(),
        k1.to_str().unwrap(),
        "--view-offsets",
        "0,1000",
        "--out",
        renum.to_str().unwrap(),
    ]);
    assert_eq!(rc, 0, "{err}");
    assert!(out.contains("merged 4 views"), "{out}");
    let rows = |d: &Path| -> Vec<Vec<String>> {
        std::fs::read_to_string(d.join("manifest.csv"))
            .unwrap()
            .lines()
            .skip(1)
            .map(|l| l.split(',').map(String::from).collect())
            .collect()
    };
    let (orig, merged_rows) = (rows(&k1), rows(&renum));
    assert_eq!(merged_rows.len(), 2 * orig.len());
    let header: Vec<String> = std::fs::read_to_string(k1.join("manifest.csv"))
        .unwrap()
        .lines()
        .next()
        .unwrap()
        .split(',')
        .map(String::from)
        .collect();
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    for o in &orig {
        let id: u32 = o[0].parse().unwrap();
        let kept = merged_rows.iter().find(|r| r[0] == o[0]).unwrap();
        assert_eq!(kept, o, "offset 0 keeps the row as written");
        let moved = merged_rows
            .iter()
            .find(|r| r[0] == (id + 1000).to_string())
            .unwrap();
        let noisy = format!("view_{:05}.noisy.exr", id + 1000);
        assert_eq!(moved[col("noisy_file")], noisy);
        assert_eq!(
            moved[col("ref_file")],
            format!("view_{:05}.ref.exr", id + 1000)
        );
        // every other column as written
        for (i, (a, b)) in moved.iter().zip(o).enumerate() {
            if ![col("view"), col("noisy_file"), col("ref_file")].contains(&i) {
                assert_eq!(a, b, "column {}", header[i]);
            }
        }
        assert_eq!(
            std::fs::read(renum.join(&noisy)).unwrap(),
            std::fs::read(k1.join(&o[col("noisy_file")])).unwrap()
        );
    }
    // one offset for two folders is refused, and writes nothing
    let (rc, _, err) = common::run_cli(&[
        "dataset",
        "merge",
        k1.to_str().unwrap(),
        k2.to_str().unwrap(),
        "--view-offsets",
        "5",
        "--out",
        dup.to_str().unwrap(),
    ]);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("1 view offsets for 2 input folders"), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(!dup.exists());
    // a scene in two splits across shards is refused
    let text = std::fs::read_to_string(k2.join("manifest.csv")).unwrap();
    let other = k2.with_extension("moved");
    std::fs::create_dir(&other).unwrap();
    for e in std::fs::read_dir(&k2).unwrap() {
        let p = e.unwrap().path();
        if p.is_file() {
            std::fs::copy(&p, other.join(p.file_name().unwrap())).unwrap();
        }
    }
    // give k2's scene 1 a view of scene 0 (id 4, another split)
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    let mut f: Vec<String> = lines[1].split(',').map(String::from).collect();
    let k1_split = std::fs::read_to_string(k1.join("manifest.csv"))
        .unwrap()
        .lines()
        .nth(1)
        .unwrap()
        .split(',')
        .nth(9)
        .unwrap()
        .to_string();
    f[0] = "4".into();
    f[1] = "0".into();
    f[9] = if k1_split == "train" { "test" } else { "train" }.into();
    lines.push(f.join(","));
    std::fs::write(other.join("manifest.csv"), lines.join("\n") + "\n").unwrap();
    let (rc, _, err) = common::run_cli(&[
        "dataset",
        "merge",
        k1.to_str().unwrap(),
        other.to_str().unwrap(),
        "--out",
        dup.to_str().unwrap(),
    ]);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("scene 0 (random) is in both the"), "{err}");
    assert!(!dup.exists());
    // a non-empty output folder is refused
    let (rc, _, err) = common::run_cli(&[
        "dataset",
        "merge",
        k1.to_str().unwrap(),
        "--out",
        k2.to_str().unwrap(),
    ]);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("not empty"), "{err}");
}

#[test]
fn random_family_bad_flags_are_one_line_and_exit_2() {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("dataset/render_cycles.py");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x");
    for (args, want) in [
        (
            &["--family", "forest"][..],
            "--family must be 'plaza', 'random' or 'structured'",
        ),
        (
            &["--family", "random", "--scenes", "0"][..],
            "--scenes must be >= 1",
        ),
        (
            &["--family", "random", "--shard", "3/2"][..],
            "--shard must be K/N",
        ),
        (
            &["--split-by", "scene"][..],
            "--split-by scene needs --family random",
        ),
        (
            &["--family", "random", "--splits", "train,dev"][..],
            "--splits must be a comma-separated list of train, val, test",
        ),
        (
            &["--view-ids", "1,x"][..],
            "--view-ids: view ids must be integers",
        ),
        (
            &["--family", "random", "--view-ids", "1"][..],
            "the random family takes --scene-ids",
        ),
        (
            &["--family", "random", "--sequence", "1"][..],
            "--sequence must be 0 (off) or at least 2 frames",
        ),
        (&["--sequence", "8"][..], "--sequence needs --family random"),
        (
            &["--family", "random", "--sequence", "8", "--paths", "3"][..],
            "--paths must be 1 or 2",
        ),
    ] {
        let o = Command::new(python())
            .arg(&script)
            .args(["--out", out.to_str().unwrap()])
            .args(args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(want), "{args:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
    }
    assert!(!out.exists(), "a refused run created its output folder");
}

#[test]
fn clean_aux_layer_renders_beside_the_1spp_passes_and_denoise_reads_either() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("clean");
    // 16 spp aux beside the helper's 4-spp "noisy" frame (at 4 and 4 the layers would match)
    let log = render_random(&out, 0, 1, &["--angles", "1", "--clean-aux", "16"]);
    assert!(log.contains("manifest.csv has 1 views"), "{log}");
    let rows = manifest_without_timings(&out);
    let header: Vec<&str> = rows[0].split(',').collect();
    let col = header.iter().position(|h| *h == "spp_aux").unwrap();
    assert_eq!(rows[1].split(',').nth(col), Some("16"), "{rows:?}");
    let (rc, info, err) = run_cli(&["dataset", "info", out.to_str().unwrap()]);
    assert_eq!(rc, 0, "{err}");
    assert!(info.contains("clean aux 16"), "{info}");
    assert!(
        info.contains("1 of 1 noisy files read have the clean aux layer"),
        "{info}"
    );
    for pass in ["clean/Diffuse Color", "clean/Normal", "noisy/Diffuse Color"] {
        assert!(info.contains(pass), "{pass}: {info}");
    }
    // denoise feeds the default (1-spp aux) model either kind; the clean layer's aux differ
    let noisy = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.to_string_lossy().ends_with(".noisy.exr"))
        .unwrap();
    let mut outs = Vec::new();
    for aux in ["noisy", "clean"] {
        let o = dir.path().join(format!("den-{aux}"));
        let (rc, _, err) = run_cli(&[
            "denoise",
            noisy.to_str().unwrap(),
            "--out",
            o.to_str().unwrap(),
            "--format",
            "exr",
            "--aux",
            aux,
        ]);
        assert_eq!(rc, 0, "{aux}: {err}");
        let f = std::fs::read_dir(&o)
            .unwrap()
            .next()
            .unwrap()
            .unwrap()
            .path();
        outs.push(std::fs::read(f).unwrap());
    }
    assert!(
        outs[0] != outs[1],
        "clean and noisy aux gave the same output"
    );
    // a file without the layer: one line naming the file, exit 2
    let plain = dir.path().join("plain");
    render_random(&plain, 0, 1, &["--angles", "1"]);
    let (rc, _, err) = run_cli(&[
        "denoise",
        plain.to_str().unwrap(),
        "--out",
        dir.path().join("den-plain").to_str().unwrap(),
        "--aux",
        "clean",
    ]);
    assert_eq!(rc, 2, "{err}");
    assert!(
        err.contains(".noisy.exr")
            && err.contains("no clean aux passes")
            && err.lines().count() == 1,
        "{err}"
    );
    assert!(
        !dir.path().join("den-plain").exists()
            || std::fs::read_dir(dir.path().join("den-plain"))
                .unwrap()
                .next()
                .is_none()
    );
    // merge_clean_aux.py gives the plain folder the clean layer of the other render of the
    // same view, keeping its own 1-spp passes bit for bit
    let merged = dir.path().join("merged");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("dataset/merge_clean_aux.py");
    let merge = |from: &Path, to: &Path| {
        let o = Command::new(common::check_python())
            .arg(&script)
            .args([plain.as_os_str(), "--from".as_ref(), from.as_os_str()])
            .args(["--out".as_ref(), to.as_os_str()])
            .output()
            .unwrap();
        (
            o.status.code(),
            String::from_utf8_lossy(&o.stderr).into_owned(),
        )
    };
    let (rc, err) = merge(&out, &merged);
    assert_eq!(rc, Some(0), "{err}");
    let name = noisy.file_name().unwrap();
    let a = lightspeed::data::read_passes(&plain.join(name)).unwrap();
    let b = lightspeed::data::read_passes(&merged.join(name)).unwrap();
    let c = lightspeed::data::read_passes(&noisy).unwrap();
    assert!(a.clean_aux.is_none());
    assert_eq!(
        b.passes.keys().collect::<Vec<_>>(),
        a.passes.keys().collect::<Vec<_>>()
    );
    for (k, p) in &a.passes {
        assert_eq!(p.channels, b.passes[k].channels, "{k} changed");
    }
    let (bc, cc) = (b.clean_aux.unwrap(), c.clean_aux.unwrap());
    assert_eq!(bc.passes["Normal"].channels, cc.passes["Normal"].channels);
    let (rc, _, info) = run_cli(&["dataset", "info", merged.to_str().unwrap()]);
    assert_eq!(rc, 0, "{info}");
    // another folder's views (no clean layer there): refused, nothing written
    let (rc, err) = merge(&plain, &dir.path().join("merged2"));
    assert_eq!(rc, Some(2), "{err}");
    assert!(
        err.contains("spp_aux 0") && err.lines().count() == 1,
        "{err}"
    );
    assert!(!dir.path().join("merged2").exists());
}

#[test]
fn sequences_render_camera_paths_that_reproject_and_eval_scores_their_stability() {
    // two scenes x one path x 6 frames at 4 spp, 32 px
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("seq");
    let log = render_random(&out, 0, 2, &["--sequence", "6", "--resolution", "32"]);
    assert!(
        log.contains("2 scenes x 6 views (1 paths x 6 frames)"),
        "{log}"
    );
    let rows = manifest_without_timings(&out);
    let header: Vec<&str> = rows[0].split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let (view, path, frame, fov) = (col("view"), col("path"), col("frame"), col("fov_deg"));
    assert_eq!(rows.len() - 1, 12, "{rows:?}");
    for (k, r) in rows[1..].iter().enumerate() {
        let f: Vec<&str> = r.split(',').collect();
        // ids above every frame-corpus id, frames in order along each path
        assert_eq!(f[view], (20_000_000 + k).to_string(), "{r}");
        assert_eq!(f[frame], (k % 6).to_string(), "{r}");
        assert_eq!(f[path], (1_000_000 + k / 6).to_string(), "{r}");
        assert_eq!(f[fov], "70.0", "{r}");
    }
    // the warp is right on Blender's frames: each frame's albedo (exact at 4 spp but for
    // edges) is the previous frame's, reprojected, wherever the warp says it is valid
    let ds = lightspeed::data::Dataset::open(&out).unwrap();
    let names: Vec<String> = ds
        .views
        .iter()
        .map(|v| v.noisy.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    let geo = lightspeed::temporal::load(&ds, &names).unwrap().unwrap();
    let list: Vec<_> = geo.iter().map(|(p, f, g)| (*p, *f, g)).collect();
    let pairs = lightspeed::temporal::Pairs::new(&list, |i| names[i].clone()).unwrap();
    assert_eq!((pairs.paths, pairs.pairs.len(), pairs.cuts), (2, 10, 0));
    assert!(pairs.valid_fraction() > 0.6, "{}", pairs.valid_fraction());
    let albedo: Vec<Vec<f32>> = ds
        .views
        .iter()
        .map(|v| {
            let img = lightspeed::data::read_passes(&v.noisy).unwrap();
            img.color3("Denoising Albedo").unwrap().concat()
        })
        .collect();
    let n = 32 * 32;
    let (mut err, mut moved, mut count) = (0.0f64, 0.0f64, 0usize);
    for (a, b, w) in &pairs.pairs {
        let warped = w.apply(&albedo[*a]);
        for c in 0..3 {
            for i in (0..n).filter(|&i| w.valid[i]) {
                err += f64::from((warped[c * n + i] - albedo[*b][c * n + i]).abs());
                moved += f64::from((albedo[*a][c * n + i] - albedo[*b][c * n + i]).abs());
                count += 1;
            }
        }
    }
    let (err, moved) = (err / count as f64, moved / count as f64);
    assert!(
        err < 0.5 * moved && err < 0.03,
        "warped albedo error {err} (unwarped {moved})"
    );

    // eval reports the temporal metrics, OIDN's too from its saved frames
    let oidn = dir.path().join("oidn.json");
    let (rc, _, err) = common::run_check_python(
        "python_check/oidn_baseline.py",
        &[
            out.to_str().unwrap(),
            "--split",
            "all",
            "--out",
            oidn.to_str().unwrap(),
            "--save-frames",
            dir.path().join("oidn-frames").to_str().unwrap(),
        ],
    );
    assert_eq!(rc, 0, "{err}");
    let json = dir.path().join("eval.json");
    let (rc, table, err) = run_cli(&[
        "eval",
        out.to_str().unwrap(),
        "--split",
        "all",
        "--runtimes",
        "tract",
        "--precisions",
        "fp32",
        "--with-oidn",
        oidn.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ]);
    assert_eq!(rc, 0, "{err}");
    assert!(
        table.contains("Temporal stability on 2 camera paths (10 frame pairs"),
        "{table}"
    );
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let t = &doc["temporal"];
    let methods: Vec<&str> = t["rows"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["method"].as_str().unwrap())
        .collect();
    assert_eq!(methods.len(), 6, "{methods:?}");
    assert!(methods[0].starts_with("noisy") && methods[2].starts_with("lightspeed"));
    assert!(methods[3].ends_with("+ accumulation α=0.2"), "{methods:?}");
    assert_eq!(&methods[4..], ["oidn fast", "oidn high"]);
    // the accumulated row is scored per frame too
    assert!(doc["rows"]
        .as_array()
        .unwrap()
        .iter()
        .any(|r| r["method"] == methods[3] && r["frames"] == 12));
    for r in t["rows"].as_array().unwrap() {
        assert_eq!(r["pairs"], 10, "{r}");
        let e = r["temporal_error"].as_f64().unwrap();
        assert!(e > 0.0 && e < 0.5, "{r}");
    }
    // denoise --sequence carries each path's state: its outputs differ from the stills'
    // after the first frame, and not on a path's first frame
    let den = |args: &[&str], to: &str| {
        let o = dir.path().join(to);
        let (rc, _, err) = run_cli(
            &[
                &[
                    "denoise",
                    out.to_str().unwrap(),
                    "--out",
                    o.to_str().unwrap(),
                ][..],
                &["--format", "exr"],
                args,
            ]
            .concat(),
        );
        (rc, err, o)
    };
    let (rc, err, still) = den(&["--quality", "high"], "den-still");
    assert_eq!(rc, 0, "{err}");
    let (rc, err, seq) = den(&["--sequence", "--quality", "high"], "den-seq");
    assert_eq!(rc, 0, "{err}");
    let read = |d: &Path, id: u32| std::fs::read(d.join(format!("view_{id}.noisy.exr"))).unwrap();
    assert_eq!(read(&still, 20_000_000), read(&seq, 20_000_000));
    assert_ne!(read(&still, 20_000_003), read(&seq, 20_000_003));
    // without --model or --quality, --sequence runs the shipped recurrent model
    let rec = repo_file(lightspeed::runtime::RECURRENT_MODEL);
    let (rc, err, by_default) = den(&["--sequence"], "den-default");
    assert_eq!(rc, 0, "{err}");
    let (rc, err, by_name) = den(&["--sequence", "--model", rec.to_str().unwrap()], "den-rec");
    assert_eq!(rc, 0, "{err}");
    for id in 20_000_000..20_000_012 {
        assert_eq!(read(&by_default, id), read(&by_name, id), "view {id}");
    }
    assert_ne!(read(&by_default, 20_000_003), read(&seq, 20_000_003));
    // a plain sweep is not a sequence: one line, exit 2, nothing written
    let sweep = dir.path().join("sweep");
    render_random(&sweep, 0, 1, &["--angles", "1"]);
    let o = dir.path().join("sweep-out");
    let (rc, _, err) = run_cli(&[
        "denoise",
        sweep.to_str().unwrap(),
        "--out",
        o.to_str().unwrap(),
        "--sequence",
    ]);
    assert_eq!(rc, 2, "{err}");
    assert!(
        err.contains("no path, frame and fov_deg") && err.trim().lines().count() == 1,
        "{err}"
    );
    assert!(!o.exists());

    // a gap in a path: one line naming the file, exit 2
    let text = std::fs::read_to_string(out.join("manifest.csv")).unwrap();
    let kept: Vec<&str> = text
        .lines()
        .filter(|l| !l.starts_with("20000002,"))
        .collect();
    std::fs::write(out.join("manifest.csv"), kept.join("\n") + "\n").unwrap();
    let (rc, _, err) = run_cli(&[
        "eval",
        out.to_str().unwrap(),
        "--split",
        "all",
        "--runtimes",
        "tract",
        "--precisions",
        "fp32",
    ]);
    assert_eq!(rc, 2, "{err}");
    assert!(
        err.contains("view_20000003.noisy.exr")
            && err.contains("jumps from frame 1 to frame 3 (frame 2 is missing)")
            && err.lines().filter(|l| l.contains("error")).count() == 1,
        "{err}"
    );
}

/// A recurrent model end to end on Blender's camera paths: trained on a train-split path with
/// the temporal term (each epoch's history made by the model itself), exported, run by
/// `denoise --sequence` (a path's first frame as a still, the later ones given the warped
/// previous output) and by `eval` (its temporal rows); and the refusals.
#[test]
fn a_recurrent_model_trains_on_camera_paths_and_denoises_them() {
    // scenes 3 (train) and 4 (val) x one path of 4 frames at 4 spp, 32 px
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("seq");
    render_random(&data, 3, 2, &["--sequence", "4", "--resolution", "32"]);
    let model = dir.path().join("rec");
    let train = |extra: &[&str], out: &Path| {
        run_cli(
            &[
                &[
                    "train",
                    "--data",
                    data.to_str().unwrap(),
                    "--out",
                    out.to_str().unwrap(),
                    "--width",
                    "4",
                    "--batch",
                    "2",
                    "--epochs1",
                    "2",
                    "--epochs2",
                    "0",
                ][..],
                extra,
            ]
            .concat(),
        )
    };
    let kernel = ["--head", "kernel", "--kernel-size", "3"];
    let (rc, _, err) = train(
        &[&kernel[..], &["--recurrent", "--temporal-weight", "0.5"]].concat(),
        &model,
    );
    assert_eq!(rc, 0, "{err}");
    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(model.join("config.json")).unwrap()).unwrap();
    assert_eq!(cfg["recurrent"], true, "{cfg}");
    let onnx = dir.path().join("rec.onnx");
    let (rc, _, err) = run_cli(&[
        "export-onnx",
        "--checkpoint",
        model.to_str().unwrap(),
        "--out",
        onnx.to_str().unwrap(),
    ]);
    assert_eq!(rc, 0, "{err}");
    // denoise --sequence: the first frame of each path equals the still's, a later one not
    let den = |args: &[&str], to: &str| {
        let o = dir.path().join(to);
        let (rc, _, err) = run_cli(
            &[
                &[
                    "denoise",
                    data.to_str().unwrap(),
                    "--model",
                    onnx.to_str().unwrap(),
                    "--out",
                    o.to_str().unwrap(),
                    "--format",
                    "exr",
                ][..],
                args,
            ]
            .concat(),
        );
        assert_eq!(rc, 0, "{err}");
        o
    };
    let (still, seq) = (den(&[], "den-still"), den(&["--sequence"], "den-seq"));
    let rows = manifest_without_timings(&data);
    let header: Vec<&str> = rows[0].split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let first: Vec<&str> = rows[1].split(',').collect();
    assert_eq!(first[col("frame")], "0", "{rows:?}");
    let id: u32 = first[col("view")].parse().unwrap();
    let read = |d: &Path, id: u32| std::fs::read(d.join(format!("view_{id}.noisy.exr"))).unwrap();
    assert_eq!(read(&still, id), read(&seq, id));
    assert_ne!(read(&still, id + 2), read(&seq, id + 2));
    // eval runs it along the paths and scores its temporal stability
    let (rc, table, err) = run_cli(&[
        "eval",
        data.to_str().unwrap(),
        "--model",
        onnx.to_str().unwrap(),
        "--split",
        "all",
        "--runtimes",
        "tract,ort",
        "--precisions",
        "fp32",
    ]);
    assert_eq!(rc, 0, "{err}");
    assert!(
        table.contains("Temporal stability on 2 camera paths (6 frame pairs"),
        "{table}"
    );
    assert!(table.contains("| lightspeed ort fp32 | 8 |"), "{table}");
    // path ids are per family: merged with a structured path whose id is a random one's, the
    // folder has three paths, not two
    let st = dir.path().join("st-seq");
    render_family(
        "structured",
        &st,
        4,
        1,
        &["--sequence", "4", "--resolution", "32"],
    );
    let merged = dir.path().join("merged");
    let (rc, _, err) = run_cli(&[
        "dataset",
        "merge",
        data.to_str().unwrap(),
        st.to_str().unwrap(),
        "--out",
        merged.to_str().unwrap(),
    ]);
    assert_eq!(rc, 0, "{err}");
    let (rc, table, err) = run_cli(&[
        "eval",
        merged.to_str().unwrap(),
        "--model",
        onnx.to_str().unwrap(),
        "--split",
        "all",
        "--runtimes",
        "tract",
        "--precisions",
        "fp32",
    ]);
    assert_eq!(rc, 0, "{err}");
    assert!(
        table.contains("Temporal stability on 3 camera paths (9 frame pairs"),
        "{table}"
    );
    // refusals: one line, exit 2, before any training
    let bad = dir.path().join("bad");
    for (extra, want) in [
        (
            &["--head", "kernel", "--temporal-weight", "0.5"][..],
            "add --recurrent",
        ),
        (
            &["--recurrent", "--head", "direct"][..],
            "needs --head kernel",
        ),
    ] {
        let (rc, _, err) = train(extra, &bad);
        assert_eq!(rc, 2, "{err}");
        assert!(
            err.contains(want) && err.trim().lines().count() == 1,
            "{err}"
        );
    }
    // a folder of single views has no history to train on
    let sweep = dir.path().join("sweep");
    render_random(&sweep, 3, 2, &["--angles", "1", "--resolution", "32"]);
    let (rc, _, err) = run_cli(&[
        "train",
        "--data",
        sweep.to_str().unwrap(),
        "--out",
        bad.to_str().unwrap(),
        "--width",
        "4",
        "--head",
        "kernel",
        "--kernel-size",
        "3",
        "--recurrent",
        "--epochs1",
        "1",
    ]);
    assert_eq!(rc, 2, "{err}");
    assert!(
        err.contains("a recurrent model trains on camera paths") && err.trim().lines().count() == 1,
        "{err}"
    );
}
