//! The documentation as a reader meets it: the README is short and its results table is the
//! output of the script that makes it from committed JSON (so it cannot drift), every file in
//! docs/ opens with a title and a summary, and no text file of the project speaks of how it
//! was made (work sessions, issue numbers, conversation turns) — dates are fine.

use std::path::{Path, PathBuf};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn readme_is_short_and_its_results_table_is_the_scripts_output() {
    let readme = std::fs::read_to_string(repo().join("README.md")).unwrap();
    let lines = readme.lines().count();
    assert!(lines <= 300, "README.md has {lines} lines (at most 300)");
    let out = std::process::Command::new("python3")
        .arg(repo().join("python_check/results_table.py"))
        .output()
        .expect("python3 runs python_check/results_table.py");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let table = String::from_utf8(out.stdout).unwrap();
    assert!(table.lines().count() >= 6, "{table}");
    assert!(
        readme.contains(table.trim()),
        "README.md's results table is not `python3 python_check/results_table.py`'s output; \
         paste it again:\n{table}"
    );
    // the first two screens name the main command, the tests and the results
    let head: String = readme.lines().take(80).collect::<Vec<_>>().join("\n");
    for want in [
        "denoise samples/plaza48",
        "cargo test --locked",
        "## Results",
    ] {
        assert!(head.contains(want), "README's first 80 lines lack {want:?}");
    }
}

#[test]
fn every_docs_file_opens_with_a_title_and_a_summary() {
    for e in std::fs::read_dir(repo().join("docs")).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_none_or(|x| x != "md") {
            continue;
        }
        let text = std::fs::read_to_string(&p).unwrap();
        let mut lines = text.lines().filter(|l| !l.trim().is_empty());
        assert!(
            lines.next().is_some_and(|l| l.starts_with("# ")),
            "{}: no title",
            p.display()
        );
        assert!(
            lines.next().is_some_and(|l| l.starts_with("**Summary.**")),
            "{}: the first paragraph is not its summary",
            p.display()
        );
    }
}

/// Text with Markdown code (fenced blocks and `spans`) taken out: an API's `Session` is a name,
/// not prose.
fn prose(md: &str) -> String {
    let mut out = String::new();
    let mut fenced = false;
    for line in md.lines() {
        if line.trim_start().starts_with("```") {
            fenced = !fenced;
            continue;
        }
        if fenced {
            continue;
        }
        let mut in_code = false;
        for c in line.chars() {
            if c == '`' {
                in_code = !in_code;
            } else if !in_code {
                out.push(c);
            }
        }
        out.push('\n');
    }
    out
}

fn words(text: &str) -> Vec<String> {
    text.split(|c: char| !c.is_alphanumeric())
        .filter(|w| !w.is_empty())
        .map(str::to_lowercase)
        .collect()
}

/// The comments of a code file (`//` in Rust, `#` elsewhere): its prose.
fn comments(code: &str, marker: &str) -> String {
    code.lines()
        .filter_map(|l| l.find(marker).map(|i| &l[i + marker.len()..]))
        .collect::<Vec<_>>()
        .join("\n")
}

/// The phrases about how the project was made, one per finding: "session" in Markdown prose;
/// in code comments, which may still name ONNX Runtime's session object, only after "this",
/// "that", "next" and the like; and "issue N" or "turn N" anywhere.
fn history_words(text: &str, kind: Kind) -> Vec<String> {
    let mut found = vec![];
    let markdown = kind == Kind::Markdown;
    let session_text = match kind {
        Kind::Markdown => prose(text),
        Kind::Code(marker) => comments(text, marker),
    };
    for w in words(text).windows(2) {
        let number = w[1].chars().all(|c| c.is_ascii_digit());
        if (w[0] == "issue" || w[0] == "issues" || w[0] == "turn") && number {
            found.push(format!("{} {}", w[0], w[1]));
        }
    }
    let w = words(&session_text);
    const BEFORE_SESSION: [&str; 12] = [
        "this", "that", "next", "previous", "earlier", "later", "last", "each", "every", "one",
        "same", "whole",
    ];
    for (i, x) in w.iter().enumerate() {
        let prev = if i > 0 { w[i - 1].as_str() } else { "" };
        let is_session = x == "session" || x == "sessions";
        let ordinal =
            prev.ends_with("th") || prev == "second" || prev == "third" || prev == "first";
        if is_session && (markdown || BEFORE_SESSION.contains(&prev) || ordinal) {
            found.push(format!("{prev} {x}"));
        }
    }
    found
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Kind {
    Markdown,
    /// A code file, with its comment marker.
    Code(&'static str),
}

fn text_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        if p.is_dir() {
            // build outputs, data and virtual environments are not the project's text
            if ![
                ".git",
                "target",
                "data",
                ".venv",
                "runs",
                "denoised",
                "__pycache__",
            ]
            .contains(&name.as_str())
            {
                text_files(&p, out);
            }
        } else if [".md", ".rs", ".py", ".sh", ".toml", ".txt"]
            .iter()
            .any(|x| name.ends_with(x))
            || name == "run"
        {
            out.push(p);
        }
    }
}

#[test]
fn no_text_file_speaks_of_how_the_project_was_made() {
    // the checker itself finds what it looks for, and leaves API names alone
    // the fixtures are put together from parts, so that this file does not hold the phrases
    let (s, i, t) = (
        ["ses", "sion"].concat(),
        ["is", "sue"].concat(),
        ["tu", "rn"].concat(),
    );
    let caught = history_words(
        &format!(
            "Since the seventeenth {s} and {i} 15, {t} 3.\nA raw `S{}` here.",
            &s[1..]
        ),
        Kind::Markdown,
    );
    assert_eq!(
        caught,
        [
            format!("{i} 15"),
            format!("{t} 3"),
            format!("seventeenth {s}")
        ]
    );
    let code = "let session = Mutex::new(session); // the ort session of this model";
    assert!(history_words(code, Kind::Code("//")).is_empty());
    assert_eq!(
        history_words(
            &format!("x = 1  # measured in the previous {s}"),
            Kind::Code("#")
        ),
        [format!("previous {s}")]
    );
    let mut files = vec![];
    text_files(&repo(), &mut files);
    assert!(files.len() > 50, "{} text files", files.len());
    let mut bad = vec![];
    for f in files {
        let Ok(text) = std::fs::read_to_string(&f) else {
            continue;
        };
        let kind = match f.extension().and_then(|x| x.to_str()) {
            Some("md") => Kind::Markdown,
            Some("rs") => Kind::Code("//"),
            _ => Kind::Code("#"),
        };
        for w in history_words(&text, kind) {
            bad.push(format!(
                "{}: {w}",
                f.strip_prefix(repo()).unwrap().display()
            ));
        }
    }
    assert!(bad.is_empty(), "{}", bad.join("\n"));
}
