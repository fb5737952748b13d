//! Plots of `bench` and `eval` (plotters, bitmap backend).

use std::path::Path;

use anyhow::Result;
use plotters::prelude::*;

use super::eval::EvalRow;
use super::BenchReport;
use crate::metrics::linear_to_srgb;

const COLORS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

/// frames/s against batch (log-log), one line per runtime × precision; OIDN as flat lines.
pub fn fps_vs_batch(path: &Path, r: &BenchReport, oidn: &[(String, f64)]) -> Result<()> {
    crate::train::plot::ensure_font()?;
    let mut series: Vec<(String, Vec<(f64, f64)>)> = vec![];
    for row in &r.rows {
        let key = format!("{} {}", row.runtime, row.precision);
        let pt = (row.batch as f64, row.frames_per_s.max(1e-3));
        match series.iter_mut().find(|(k, _)| *k == key) {
            Some((_, v)) => v.push(pt),
            None => series.push((key, vec![pt])),
        }
    }
    let xs = r.rows.iter().map(|x| x.batch as f64);
    let (x0, x1) = (
        xs.clone().fold(f64::INFINITY, f64::min).max(1.0) / 1.5,
        xs.fold(1.0, f64::max) * 1.5,
    );
    let ys = r
        .rows
        .iter()
        .map(|x| x.frames_per_s.max(1e-3))
        .chain(oidn.iter().map(|o| o.1));
    let (y0, y1) = (
        ys.clone().fold(f64::INFINITY, f64::min) / 2.0,
        ys.fold(0.0, f64::max) * 2.0,
    );
    crate::io::write_atomic(path, |tmp| -> Result<()> {
        let root = BitMapBackend::new(tmp, (900, 560)).into_drawing_area();
        root.fill(&WHITE)?;
        let mut c = ChartBuilder::on(&root)
            .caption(
                format!(
                    "frames/s against batch, {}x{} frames, {} threads",
                    r.width, r.height, r.threads
                ),
                ("sans-serif", 20),
            )
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d((x0..x1).log_scale(), (y0..y1).log_scale())?;
        c.configure_mesh()
            .x_desc("batch (frames per call)")
            .y_desc("frames/s")
            .draw()?;
        for (i, (name, pts)) in series.iter().enumerate() {
            let color = COLORS[i % COLORS.len()];
            c.draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))?
                .label(name.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
            c.draw_series(pts.iter().map(|&p| Circle::new(p, 3, color.filled())))?;
        }
        for (j, (name, fps)) in oidn.iter().enumerate() {
            let color = COLORS[(series.len() + j) % COLORS.len()];
            c.draw_series(LineSeries::new(
                vec![(x0, *fps), (x1, *fps)],
                color.mix(0.7).stroke_width(1),
            ))?
            .label(format!("{name} (per frame)"))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
        }
        c.configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()?;
        root.present()?;
        Ok(())
    })
}

/// Scatter of denoised against reference sRGB values (a deterministic subsample of pixels),
/// for the noisy input and one denoiser, with their R in the legend.
pub fn scatter(
    path: &Path,
    refs: &[Vec<f32>],
    noisy: (&EvalRow, &[Vec<f32>]),
    best: (&EvalRow, &[Vec<f32>]),
) -> Result<()> {
    crate::train::plot::ensure_font()?;
    let pick = |imgs: &[Vec<f32>]| -> Vec<(f64, f64)> {
        let total: usize = imgs.iter().map(|v| v.len()).sum();
        let step = (total / 20_000).max(1);
        let mut pts = vec![];
        let mut k = 0usize;
        for (i, img) in imgs.iter().enumerate() {
            for (j, &v) in img.iter().enumerate() {
                if k.is_multiple_of(step) {
                    pts.push((
                        f64::from(linear_to_srgb(refs[i][j])),
                        f64::from(linear_to_srgb(v)),
                    ));
                }
                k += 1;
            }
        }
        pts
    };
    let (pn, pb) = (pick(noisy.1), pick(best.1));
    crate::io::write_atomic(path, |tmp| -> Result<()> {
        let root = BitMapBackend::new(tmp, (640, 640)).into_drawing_area();
        root.fill(&WHITE)?;
        let mut c = ChartBuilder::on(&root)
            .caption(
                "Pixel values against the 512-spp reference (sRGB)",
                ("sans-serif", 18),
            )
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(0.0..1.0, 0.0..1.0)?;
        c.configure_mesh()
            .x_desc("reference")
            .y_desc("estimate")
            .draw()?;
        let grey = RGBColor(150, 150, 150);
        c.draw_series(
            pn.iter()
                .map(|&p| Circle::new(p, 1, grey.mix(0.3).filled())),
        )?
        .label(format!("{} (R = {:.3})", noisy.0.method, noisy.0.r))
        .legend(move |(x, y)| Circle::new((x + 10, y), 4, grey.filled()));
        let blue = COLORS[0];
        c.draw_series(
            pb.iter()
                .map(|&p| Circle::new(p, 1, blue.mix(0.3).filled())),
        )?
        .label(format!("{} (R = {:.3})", best.0.method, best.0.r))
        .legend(move |(x, y)| Circle::new((x + 10, y), 4, blue.filled()));
        c.draw_series(LineSeries::new(
            vec![(0.0, 0.0), (1.0, 1.0)],
            BLACK.mix(0.6),
        ))?;
        c.configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()?;
        root.present()?;
        Ok(())
    })
}

/// A contact sheet: one row per frame — noisy | denoised | reference — scaled by `scale`,
/// labelled with the frame's name and PSNRs.
pub fn contact_sheet(
    path: &Path,
    w: usize,
    h: usize,
    scale: usize,
    rows: &[(String, Vec<&[f32]>)],
) -> Result<()> {
    crate::train::plot::ensure_font()?;
    let (tw, th) = (w * scale, h * scale);
    let label_h = 22;
    let cols = rows.iter().map(|r| r.1.len()).max().unwrap_or(0);
    // wide enough for the longest label too (~8 px per character at this font size)
    let label_w = rows
        .iter()
        .map(|r| r.0.chars().count() * 8 + 12)
        .max()
        .unwrap_or(0);
    let sw = (cols * tw + (cols + 1) * 4).max(label_w);
    let sh = rows.len() * (th + label_h + 4) + 4;
    crate::io::write_atomic(path, |tmp| -> Result<()> {
        let root = BitMapBackend::new(tmp, (sw as u32, sh as u32)).into_drawing_area();
        root.fill(&WHITE)?;
        for (r, (label, imgs)) in rows.iter().enumerate() {
            let y0 = 4 + r * (th + label_h + 4);
            root.draw(&Text::new(
                label.clone(),
                (6, y0 as i32 + 3),
                ("sans-serif", 15).into_font(),
            ))?;
            for (k, img) in imgs.iter().enumerate() {
                let x0 = 4 + k * (tw + 4);
                for y in 0..th {
                    for x in 0..tw {
                        let p = (y / scale) * w + x / scale;
                        let [r8, g8, b8] = [0, 1, 2]
                            .map(|c| (linear_to_srgb(img[c * w * h + p]) * 255.0 + 0.5) as u8);
                        root.draw_pixel(
                            ((x0 + x) as i32, (y0 + label_h + y) as i32),
                            &RGBColor(r8, g8, b8),
                        )?;
                    }
                }
            }
        }
        root.present()?;
        Ok(())
    })
}

/// An animated PNG of camera paths: one row per path, one column per method (`columns`: a
/// name and one 3×H×W linear frame per view), frame t of the animation showing frame t of
/// every path (`paths`: each path's view indices in order; a shorter path holds its last
/// frame), scaled by `scale`, under a header naming the columns; `fps` frames a second,
/// looping.
pub fn path_animation(
    path: &Path,
    w: usize,
    h: usize,
    scale: usize,
    columns: &[(String, &[Vec<f32>])],
    paths: &[Vec<usize>],
    fps: u16,
) -> Result<()> {
    crate::train::plot::ensure_font()?;
    let (tw, th) = (w * scale, h * scale);
    let (gap, label_h) = (4, 22);
    let col_w = tw.max(120);
    let (sw, sh) = (
        columns.len() * (col_w + gap) + gap,
        label_h + paths.len() * (th + gap) + gap,
    );
    let frames = paths.iter().map(Vec::len).max().unwrap_or(0).max(1);
    crate::io::write_atomic(path, |tmp| -> Result<()> {
        let file = std::io::BufWriter::new(std::fs::File::create(tmp)?);
        let mut enc = png::Encoder::new(file, sw as u32, sh as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_animated(frames as u32, 0)?;
        enc.set_frame_delay(1, fps.max(1))?;
        let mut writer = enc.write_header()?;
        for t in 0..frames {
            let mut buf = vec![255u8; sw * sh * 3];
            {
                let root = BitMapBackend::with_buffer(&mut buf, (sw as u32, sh as u32))
                    .into_drawing_area();
                for (k, (name, _)) in columns.iter().enumerate() {
                    root.draw(&Text::new(
                        name.clone(),
                        ((gap + k * (col_w + gap)) as i32, 3),
                        ("sans-serif", 14).into_font(),
                    ))?;
                }
                root.present()?;
            }
            for (r, views) in paths.iter().enumerate() {
                let Some(&i) = views.get(t.min(views.len().saturating_sub(1))) else {
                    continue;
                };
                let y0 = label_h + r * (th + gap);
                for (k, (_, imgs)) in columns.iter().enumerate() {
                    let img = &imgs[i];
                    let x0 = gap + k * (col_w + gap);
                    for y in 0..th {
                        for x in 0..tw {
                            let p = (y / scale) * w + x / scale;
                            let o = ((y0 + y) * sw + x0 + x) * 3;
                            for c in 0..3 {
                                buf[o + c] =
                                    (linear_to_srgb(img[c * w * h + p]) * 255.0 + 0.5) as u8;
                            }
                        }
                    }
                }
            }
            writer.write_image_data(&buf)?;
        }
        writer.finish()?;
        Ok(())
    })
}
