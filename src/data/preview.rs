//! Contact sheets: one strip per view, tiles `noisy | reference | albedo | normal`.

use image::{Rgb, RgbImage};

use super::dataset::View;
use super::exr::read_passes;
use super::features::{self, FeatureList};
use super::DataError;
use crate::metrics::linear_to_srgb;

/// Tiles per strip, in order.
pub const TILES: [&str; 4] = ["noisy", "reference", "albedo", "normal"];

fn to_u8(v: f32) -> u8 {
    (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8
}

/// Build a contact sheet of `views` arranged in `columns` strips per row, each tile upscaled
/// by `scale` (nearest neighbour). All views must have the same resolution.
pub fn contact_sheet(views: &[&View], columns: usize, scale: usize) -> Result<RgbImage, DataError> {
    let columns = columns.max(1).min(views.len().max(1));
    let scale = scale.max(1);
    let gap = 2 * scale as u32;
    let list: FeatureList = "rgb,albedo,normal".parse()?;
    let mut sheet: Option<RgbImage> = None;
    let mut size = (0usize, 0usize);
    for (i, v) in views.iter().enumerate() {
        let noisy = read_passes(&v.noisy)?;
        if i == 0 {
            size = (noisy.width, noisy.height);
            let rows = views.len().div_ceil(columns) as u32;
            let strip_w = (TILES.len() * size.0 * scale) as u32;
            let w = columns as u32 * strip_w + (columns as u32 - 1) * gap;
            let h = rows * (size.1 * scale) as u32 + (rows - 1) * gap;
            sheet = Some(RgbImage::from_pixel(w, h, Rgb([24, 24, 24])));
        } else if (noisy.width, noisy.height) != size {
            return Err(DataError::Resolution {
                path: v.noisy.clone(),
                got_w: noisy.width,
                got_h: noisy.height,
                want_w: size.0,
                want_h: size.1,
            });
        }
        let (feat, _) = features::assemble(&noisy, &list, None)?;
        let n = size.0 * size.1;
        let reference = match &v.reference {
            Some(r) => {
                let img = read_passes(r)?;
                if (img.width, img.height) != size {
                    return Err(DataError::Resolution {
                        path: r.clone(),
                        got_w: img.width,
                        got_h: img.height,
                        want_w: size.0,
                        want_h: size.1,
                    });
                }
                Some(features::reference_rgb(&img)?.0)
            }
            None => None,
        };
        let sheet = sheet.as_mut().expect("sheet allocated at the first view");
        let (cx, cy) = ((i % columns) as u32, (i / columns) as u32);
        let strip_w = (TILES.len() * size.0 * scale) as u32;
        let x0 = cx * (strip_w + gap);
        let y0 = cy * ((size.1 * scale) as u32 + gap);
        for t in 0..TILES.len() {
            for y in 0..size.1 {
                for x in 0..size.0 {
                    let p = y * size.0 + x;
                    let rgb = match t {
                        0 => [0, 1, 2].map(|c| to_u8(linear_to_srgb(feat[c * n + p]))),
                        1 => match &reference {
                            Some(r) => [0, 1, 2].map(|c| to_u8(linear_to_srgb(r[c * n + p]))),
                            None => [64, 64, 64],
                        },
                        2 => [3, 4, 5].map(|c| to_u8(linear_to_srgb(feat[c * n + p]))),
                        _ => [6, 7, 8].map(|c| to_u8(feat[c * n + p] * 0.5 + 0.5)),
                    };
                    for dy in 0..scale {
                        for dx in 0..scale {
                            sheet.put_pixel(
                                x0 + ((t * size.0 + x) * scale + dx) as u32,
                                y0 + (y * scale + dy) as u32,
                                Rgb(rgb),
                            );
                        }
                    }
                }
            }
        }
    }
    sheet.ok_or_else(|| DataError::NoViews {
        dir: std::path::PathBuf::from("."),
    })
}
