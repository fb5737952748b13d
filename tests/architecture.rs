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
            for (i, _) in text.match_indices(prefix) {
                let rest = &text[i + prefix.len()..];
                let name: String = rest
                    .chars()
                    .take_while(|c| c.is_alphanumeric() || *c == '_')
                    .collect();
                if name != m && modules.contains(&name) {
                    g.entry(m.clone()).or_default().insert(name);
                }
            }
        }
        g.entry(m).or_default();
    }
    g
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
    assert!(g["error"].is_empty() && g["kernels"].is_empty(), "{g:?}");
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
