//! `eval --report DIR`: one self-contained `report.html` (images inline, no network) — the
//! results table, per-scene bars against OIDN and the blur, and the worst and best frames —
//! beside `report.json`, the same rows as `eval --json` writes; `study --report DIR` the same
//! for a study (its table and its quality-against-cost plot). Every number of a table carries
//! its exact JSON value and its place in report.json (`data-value`, `data-pointer`), so a test
//! can hold the two equal.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::Result;

use super::eval::EvalReport;
use crate::error::UsageError;

/// The files a report writes; a folder holding any other file is refused, never overwritten.
pub const FILES: [&str; 2] = ["report.html", "report.json"];

/// Refuse `dir` before any work when it is a file, or a folder holding files a report did not
/// write (one line, exit 2).
pub fn check_dir(dir: &Path) -> Result<()> {
    if dir.exists() && !dir.is_dir() {
        return Err(UsageError(format!(
            "{}: exists and is not a folder (--report writes a folder)",
            dir.display()
        ))
        .into());
    }
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if !FILES.contains(&name.as_str()) {
                return Err(UsageError(format!(
                    "{}: holds {name}, which a report did not write; give an empty or new folder",
                    dir.display()
                ))
                .into());
            }
        }
    }
    Ok(())
}

/// One image of the report: a heading, the PNG's bytes and a caption.
pub struct Figure {
    pub title: String,
    pub png: Vec<u8>,
    pub caption: String,
}

pub fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// A table cell showing `v` with `decimals`, its exact value in `data-value` (JSON's shortest
/// round-trip form) and where report.json holds it in `data-pointer` (a JSON pointer, e.g.
/// `/rows/2/psnr_db`).
pub fn num(pointer: &str, v: Option<f64>, decimals: usize) -> String {
    match v {
        Some(v) if v.is_finite() => format!(
            "<td class=\"num\" data-pointer=\"{pointer}\" data-value=\"{}\">{v:.decimals$}</td>",
            serde_json::to_string(&v).unwrap_or_default()
        ),
        _ => "<td class=\"num\">-</td>".into(),
    }
}

/// The start of a report page: its title, styles and heading.
pub fn page_start(title: &str) -> String {
    format!(
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n<title>{}</title>\n\
         <style>body{{font-family:sans-serif;margin:2em}}table{{border-collapse:collapse}}\
         td,th{{border:1px solid #ccc;padding:.25em .6em;white-space:nowrap}}td.num{{text-align:right}}\
         .bar{{display:inline-block;height:.8em;background:#4a7;margin-right:.4em}}\
         .oidn{{background:#c84}}.blur{{background:#999}}</style>\n</head>\n<body>\n<h1>{}</h1>\n",
        esc(title),
        esc(title)
    )
}

/// The figures as inline PNGs and the end of the page appended to `h`, then `report.html` and
/// `report.json` written (each to a temporary file, then renamed).
pub fn finish(dir: &Path, mut h: String, figures: &[Figure], json: &str) -> Result<()> {
    use base64::Engine as _;
    std::fs::create_dir_all(dir)
        .map_err(|e| UsageError(format!("{}: cannot create the folder: {e}", dir.display())))?;
    let b64 = base64::engine::general_purpose::STANDARD;
    for f in figures {
        let _ = write!(
            h,
            "<h2>{}</h2>\n<p><img alt=\"{}\" src=\"data:image/png;base64,{}\"></p>\n<p>{}</p>\n",
            esc(&f.title),
            esc(&f.title),
            b64.encode(&f.png),
            esc(&f.caption)
        );
    }
    h += "</body>\n</html>\n";
    crate::io::write_atomic(&dir.join("report.json"), |tmp| {
        std::fs::write(tmp, json.as_bytes())
    })?;
    crate::io::write_atomic(&dir.join("report.html"), |tmp| {
        std::fs::write(tmp, h.as_bytes())
    })?;
    Ok(())
}

/// Write `dir/report.html` and `dir/report.json`. `scenes` is the scene id of each frame (in
/// the report's frame order), for the per-scene bars; `figures` go in as inline PNGs.
pub fn write(dir: &Path, report: &EvalReport, scenes: &[u32], figures: &[Figure]) -> Result<()> {
    let title = format!(
        "lightspeed eval: {} on {} ({} split, {} views)",
        report.model, report.dataset, report.split, report.frames
    );
    let mut h = page_start(&title);
    let _ = writeln!(
        h,
        "<p>PSNR (dB), SSIM and ꟻLIP on clamped sRGB values, peak 1; R: the correlation of \
         denoised against reference pixel values. The blur baseline's σ is {} px ({}).</p>",
        report.blur_sigma,
        if report.blur_val_frames > 0 {
            format!("chosen on {} val views", report.blur_val_frames)
        } else {
            "no val views to choose it on".into()
        }
    );
    h += "<h2>Results</h2>\n<table id=\"results\">\n<thead><tr><th>method</th><th>runtime</th>\
          <th>precision</th><th>frames</th><th>PSNR dB</th><th>SSIM</th><th>ꟻLIP</th><th>R</th>\
          <th>ms/frame</th></tr></thead>\n<tbody>\n";
    for (i, r) in report.rows.iter().enumerate() {
        let timed = r.ms_per_frame > 0.0;
        let _ = writeln!(
            h,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td class=\"num\">{}</td>{}{}{}{}{}</tr>",
            esc(&r.method),
            esc(&r.runtime),
            esc(&r.precision),
            r.frames,
            num(&format!("/rows/{i}/psnr_db"), Some(r.psnr_db), 3),
            num(&format!("/rows/{i}/ssim"), Some(r.ssim), 4),
            num(&format!("/rows/{i}/flip"), r.flip, 4),
            num(&format!("/rows/{i}/r"), Some(r.r), 4),
            num(
                &format!("/rows/{i}/ms_per_frame"),
                timed.then_some(r.ms_per_frame),
                3
            ),
        );
    }
    h += "</tbody>\n</table>\n";
    // per scene: mean PSNR of each method that scored every frame
    let full: Vec<usize> = (0..report.rows.len())
        .filter(|&i| report.rows[i].per_frame_psnr.len() == scenes.len() && !scenes.is_empty())
        .collect();
    let mut ids: Vec<u32> = scenes.to_vec();
    ids.sort_unstable();
    ids.dedup();
    if !full.is_empty() {
        h += "<h2>Per scene</h2>\n<p>Mean PSNR of each scene's views; bars start at the lowest \
              value of the table.</p>\n<table id=\"scenes\">\n<thead><tr><th>scene</th><th>views</th>";
        for &i in &full {
            let _ = write!(h, "<th>{}</th>", esc(&report.rows[i].method));
        }
        h += "</tr></thead>\n<tbody>\n";
        let means: Vec<Vec<f64>> = ids
            .iter()
            .map(|s| {
                full.iter()
                    .map(|&i| {
                        let v: Vec<f64> = scenes
                            .iter()
                            .zip(&report.rows[i].per_frame_psnr)
                            .filter(|(sc, _)| *sc == s)
                            .map(|(_, p)| *p)
                            .collect();
                        v.iter().sum::<f64>() / v.len().max(1) as f64
                    })
                    .collect()
            })
            .collect();
        let lo = means
            .iter()
            .flatten()
            .copied()
            .fold(f64::INFINITY, f64::min);
        let hi = means
            .iter()
            .flatten()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max);
        for (s, m) in ids.iter().zip(&means) {
            let views = scenes.iter().filter(|x| *x == s).count();
            let _ = write!(h, "<tr><td>{s}</td><td class=\"num\">{views}</td>");
            for (k, &i) in full.iter().enumerate() {
                let method = &report.rows[i].method;
                let class = if method.starts_with("oidn") {
                    "bar oidn"
                } else if method.starts_with("Gaussian") || method.starts_with("noisy") {
                    "bar blur"
                } else {
                    "bar"
                };
                let width = 1.0 + 5.0 * (m[k] - lo) / (hi - lo).max(1e-9);
                let _ = write!(
                    h,
                    "<td><span class=\"{class}\" style=\"width:{width:.2}em\"></span>{:.2}</td>",
                    m[k]
                );
            }
            h += "</tr>\n";
        }
        h += "</tbody>\n</table>\n";
    }
    if let Some(t) = &report.temporal {
        let _ = writeln!(
            h,
            "<h2>Temporal stability</h2>\n<p>{} camera paths, {} frame pairs ({} cuts left out), \
             {:.1} % of the pixels reproject validly into the previous frame. Temporal error \
             (Bálint et al.): the mean of |(o<sub>t</sub> − W o<sub>t−1</sub>) − (r<sub>t</sub> − \
             W r<sub>t−1</sub>)| over valid pixels; flicker: |o<sub>t</sub> − o<sub>t−1</sub>| where \
             the reference is unchanged; both on clamped sRGB, lower is better.</p>\n\
             <table id=\"temporal\">\n<thead><tr><th>method</th><th>pairs</th>\
             <th>temporal error</th><th>flicker</th></tr></thead>\n<tbody>",
            t.paths,
            t.pairs,
            t.cuts,
            100.0 * t.valid_fraction
        );
        for (i, r) in t.rows.iter().enumerate() {
            let _ = writeln!(
                h,
                "<tr><td>{}</td><td class=\"num\">{}</td>{}{}</tr>",
                esc(&r.method),
                r.score.pairs,
                num(
                    &format!("/temporal/rows/{i}/temporal_error"),
                    Some(r.score.temporal_error),
                    5
                ),
                num(&format!("/temporal/rows/{i}/flicker"), r.score.flicker, 5),
            );
        }
        h += "</tbody>\n</table>\n";
    }
    let json = serde_json::to_string_pretty(report)?;
    finish(dir, h, figures, &json)
}
