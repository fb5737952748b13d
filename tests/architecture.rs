//! The house rules of `src/`, checked on the source itself: the top-level modules depend on
//! each other without a loop, the CLI is private to the binary, and no build-machine path is
//! baked into the code.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The source without `//` comments (doc comments name modules freely).
fn code(text: &str) -> String {
    text.lines()
        .map(|l| match l.find("//") {
            Some(i) => &l[..i],
            None => l,
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// Top-level module of a file under src/: `src/model/tape.rs` → `model`, `src/io.rs` → `io`.
fn module_of(src: &Path, file: &Path) -> String {
    let rel = file.strip_prefix(src).unwrap();
    let first = rel
        .components()
        .next()
        .unwrap()
        .as_os_str()
        .to_string_lossy();
    first.trim_end_matches(".rs").to_string()
}

/// The first path segments named after `prefix` in `text`: `crate::model::X` → `model`, and
/// every member of a group, `crate::{data::Split, model}` → `data`, `model`.
fn named_after(text: &str, prefix: &str) -> Vec<String> {
    let ident = |s: &str| -> String {
        s.trim_start()
            .chars()
            .take_while(|c| c.is_alphanumeric() || *c == '_')
            .collect()
    };
    let mut out = vec![];
    for (i, _) in text.match_indices(prefix) {
        // `lightspeed::` inside `other_lightspeed::` or `crate::` inside `my_crate::` is not it
        if text[..i]
            .chars()
            .next_back()
            .is_some_and(|c| c.is_alphanumeric() || c == '_')
        {
            continue;
        }
        let rest = &text[i + prefix.len()..];
        if let Some(group) = rest.strip_prefix('{') {
            // the group's top-level members, up to its closing brace
            let (mut depth, mut start) = (0usize, 0usize);
            for (j, c) in group.char_indices() {
                match c {
                    '{' => depth += 1,
                    '}' if depth == 0 => {
                        out.push(ident(&group[start..j]));
                        break;
                    }
                    '}' => depth -= 1,
                    ',' if depth == 0 => {
                        out.push(ident(&group[start..j]));
                        start = j + 1;
                    }
                    _ => {}
                }
            }
        } else {
            out.push(ident(rest));
        }
    }
    out.retain(|n| !n.is_empty());
    out
}

/// Which top-level module names which: `crate::X` in the library, `lightspeed::X` in the
/// binary (main.rs and cli/).
fn module_graph() -> BTreeMap<String, BTreeSet<String>> {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = vec![];
    rust_files(&src, &mut files);
    let modules: BTreeSet<String> = files.iter().map(|f| module_of(&src, f)).collect();
    let mut g: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for f in &files {
        let m = module_of(&src, f);
        let text = code(&std::fs::read_to_string(f).unwrap());
        for prefix in ["crate::", "lightspeed::"] {
            for name in named_after(&text, prefix) {
                if name != m && modules.contains(&name) {
                    g.entry(m.clone()).or_default().insert(name);
                }
            }
        }
        g.entry(m).or_default();
    }
    g
}

/// For each folder module under src/ (`data`, `model`, …), which of its files names which
/// sibling (`super::X` or `crate::M::X`); `mod.rs`, which declares and re-exports them all,
/// is left out.
fn file_graphs() -> BTreeMap<String, BTreeMap<String, BTreeSet<String>>> {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut out = BTreeMap::new();
    for e in std::fs::read_dir(&src).unwrap() {
        let dir = e.unwrap().path();
        if !dir.is_dir() {
            continue;
        }
        let m = dir.file_name().unwrap().to_string_lossy().into_owned();
        let stems: BTreeMap<String, PathBuf> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|x| x == "rs"))
            .map(|p| (p.file_stem().unwrap().to_string_lossy().into_owned(), p))
            .filter(|(s, _)| s != "mod")
            .collect();
        let mut g: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
        for (stem, path) in &stems {
            let text = code(&std::fs::read_to_string(path).unwrap());
            let mut names = named_after(&text, "super::");
            names.extend(named_after(&text, &format!("crate::{m}::")));
            for n in names {
                if &n != stem && stems.contains_key(&n) {
                    g.entry(stem.clone()).or_default().insert(n);
                }
            }
            g.entry(stem.clone()).or_default();
        }
        out.insert(m, g);
    }
    out
}

/// A dependency loop among the top-level modules, if any (depth-first search).
fn find_loop(g: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        g: &BTreeMap<String, BTreeSet<String>>,
        m: &str,
        path: &mut Vec<String>,
        done: &mut BTreeSet<String>,
    ) -> Option<Vec<String>> {
        if let Some(i) = path.iter().position(|p| p == m) {
            let mut cycle = path[i..].to_vec();
            cycle.push(m.to_string());
            return Some(cycle);
        }
        if done.contains(m) {
            return None;
        }
        path.push(m.to_string());
        for d in g.get(m).into_iter().flatten() {
            if let Some(c) = visit(g, d, path, done) {
                return Some(c);
            }
        }
        path.pop();
        done.insert(m.to_string());
        None
    }
    let mut done = BTreeSet::new();
    for m in g.keys() {
        if let Some(c) = visit(g, m, &mut vec![], &mut done) {
            return Some(c);
        }
    }
    None
}

#[test]
fn top_level_modules_depend_on_each_other_without_a_loop() {
    let g = module_graph();
    assert!(g.contains_key("model") && g.contains_key("cli"), "{g:?}");
    // the checker itself catches a loop
    let mut bad = g.clone();
    bad.get_mut("error").unwrap().insert("cli".into());
    assert!(find_loop(&bad).is_some());
    assert_eq!(find_loop(&g), None, "{g:#?}");
    // the layers that matter: nothing below the CLI names it, running a model does not need
    // the trainer, and the bottom of the house imports nothing of ours
    for (m, deps) in &g {
        if m != "main" {
            assert!(!deps.contains("cli"), "{m} imports cli");
        }
    }
    for m in [
        "runtime",
        "onnx",
        "checkpoint",
        "model",
        "kernels",
        "denoise",
    ] {
        assert!(!g[m].contains("train"), "{m} imports train: {:?}", g[m]);
    }
    // training does not reach up into inference (the transforms both use live in model)
    assert!(
        !g["train"].contains("runtime"),
        "train imports runtime: {:?}",
        g["train"]
    );
    // the ground floor: the CPU's capabilities, errors and kernels import nothing of ours
    assert!(g["cpu"].is_empty(), "{g:?}");
    assert!(g["error"].is_empty() && g["kernels"].is_empty(), "{g:?}");
}

#[test]
fn grouped_imports_are_read_and_no_files_of_a_module_import_each_other_in_a_loop() {
    let names = named_after(
        "use crate::{data::{Split, View}, model};\nuse crate::io; let x = my_crate::bench;",
        "crate::",
    );
    assert_eq!(names, ["data", "model", "io"]);
    for (m, g) in file_graphs() {
        assert_eq!(find_loop(&g), None, "src/{m}/: {g:#?}");
    }
    // the checker sees a loop between two files
    let mut g = file_graphs()["data"].clone();
    g.get_mut("manifest").unwrap().insert("dataset".into());
    assert!(find_loop(&g).is_some(), "{g:#?}");
}

#[test]
fn the_cli_is_private_to_the_binary_and_no_build_path_is_baked_in() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let lib = code(&std::fs::read_to_string(src.join("lib.rs")).unwrap());
    assert!(!lib.contains("mod cli"), "lib.rs exports the CLI");
    let main = code(&std::fs::read_to_string(src.join("main.rs")).unwrap());
    assert!(main.contains("mod cli;"));
    let mut files = vec![];
    rust_files(&src, &mut files);
    for f in files {
        let text = code(&std::fs::read_to_string(&f).unwrap());
        // a test module may use it; the code that ships may not
        let shipped = text.split("#[cfg(test)]").next().unwrap();
        assert!(
            !shipped.contains("CARGO_MANIFEST_DIR"),
            "{}: bakes the build machine's path into the binary",
            f.display()
        );
    }
}
