//! Training plots (plotters, bitmap backend): validation PSNR against epoch across both phases,
//! and the training loss of each phase.

use std::path::Path;
use std::sync::OnceLock;

use anyhow::{anyhow, Result};
use plotters::prelude::*;

use super::EpochLog;

const FONT_PATHS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
];

/// plotters' ab_glyph backend draws text with a font registered at run time.
pub(crate) fn ensure_font() -> Result<()> {
    static FONT: OnceLock<bool> = OnceLock::new();
    let ok = *FONT.get_or_init(|| {
        for p in FONT_PATHS {
            if let Ok(bytes) = std::fs::read(p) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        false
    });
    if ok {
        Ok(())
    } else {
        Err(anyhow!(
            "no DejaVuSans.ttf found (apt-get install fonts-dejavu-core)"
        ))
    }
}

fn range(v: impl Iterator<Item = f64> + Clone) -> (f64, f64) {
    let lo = v.clone().fold(f64::INFINITY, f64::min);
    let hi = v.fold(f64::NEG_INFINITY, f64::max);
    let pad = ((hi - lo) * 0.08).max(1e-6);
    (lo - pad, hi + pad)
}

/// Write `val_psnr.png` and `train_loss.png` into `dir`.
pub fn plots(dir: &Path, history: &[EpochLog], epochs_phase1: usize) -> Result<()> {
    if history.is_empty() {
        return Ok(());
    }
    ensure_font()?;
    let n = history.len() as f64;
    let psnr_path = dir.join("val_psnr.png");
    crate::io::write_atomic(&psnr_path, |tmp| -> Result<()> {
        let root = BitMapBackend::new(tmp, (800, 500)).into_drawing_area();
        root.fill(&WHITE)?;
        let (lo, hi) = range(history.iter().map(|h| h.val_psnr));
        let mut c = ChartBuilder::on(&root)
            .caption("Validation PSNR (clamped sRGB, peak 1)", ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0.5..n + 0.5, lo..hi)?;
        c.configure_mesh()
            .x_desc("epoch")
            .y_desc("PSNR (dB)")
            .draw()?;
        for phase in [1u8, 2] {
            let pts: Vec<(f64, f64)> = history
                .iter()
                .filter(|h| h.phase == phase)
                .map(|h| (h.epoch as f64, h.val_psnr))
                .collect();
            if pts.is_empty() {
                continue;
            }
            let color = if phase == 1 { BLUE } else { RED };
            let label = if phase == 1 {
                "phase 1 (L1 / HFEN)"
            } else {
                "phase 2 (L2)"
            };
            c.draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))?
                .label(label)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
            c.draw_series(pts.into_iter().map(|p| Circle::new(p, 3, color.filled())))?;
        }
        if epochs_phase1 > 0 && (epochs_phase1 as f64) < n {
            let x = epochs_phase1 as f64 + 0.5;
            c.draw_series(LineSeries::new(vec![(x, lo), (x, hi)], BLACK.mix(0.4)))?;
        }
        c.configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
        root.present()?;
        Ok(())
    })?;
    let loss_path = dir.join("train_loss.png");
    crate::io::write_atomic(&loss_path, |tmp| -> Result<()> {
        let root = BitMapBackend::new(tmp, (1000, 420)).into_drawing_area();
        root.fill(&WHITE)?;
        let panels = root.split_evenly((1, 2));
        for (i, area) in panels.iter().enumerate() {
            let phase = i as u8 + 1;
            let pts: Vec<(f64, f64)> = history
                .iter()
                .filter(|h| h.phase == phase)
                .map(|h| (h.epoch as f64, h.train_loss))
                .collect();
            let title = if phase == 1 {
                "Training loss, phase 1 (α·L1 + (1−α)·HFEN)"
            } else {
                "Training loss, phase 2 (L2)"
            };
            if pts.is_empty() {
                area.titled(title, ("sans-serif", 18))?;
                continue;
            }
            let (lo, hi) = range(pts.iter().map(|p| p.1));
            let (x0, x1) = (pts[0].0 - 0.5, pts[pts.len() - 1].0 + 0.5);
            let mut c = ChartBuilder::on(area)
                .caption(title, ("sans-serif", 18))
                .margin(12)
                .x_label_area_size(36)
                .y_label_area_size(70)
                .build_cartesian_2d(x0..x1, lo..hi)?;
            c.configure_mesh()
                .x_desc("epoch")
                .y_desc("loss (transformed space)")
                .draw()?;
            let color = if phase == 1 { BLUE } else { RED };
            c.draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))?;
            c.draw_series(pts.into_iter().map(|p| Circle::new(p, 3, color.filled())))?;
        }
        root.present()?;
        Ok(())
    })?;
    Ok(())
}
