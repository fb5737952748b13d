//! `lightspeed denoise`: Blender EXR renders in, denoised EXR (linear R,G,B) and PNG (sRGB 8-bit)
//! out. All inputs are read and checked before anything is written, and each output is written
//! to a temporary file and renamed.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::Result;

use crate::cli::UsageError;
use crate::data::{features, manifest, read_passes, DataError};
use crate::metrics::{linear_to_srgb, psnr_srgb};
use crate::runtime::Denoiser;

/// Expand folders into their `*.exr` files (without `*.ref.exr` references), sorted.
pub fn expand_inputs(inputs: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut out = vec![];
    for p in inputs {
        if p.is_dir() {
            let mut v: Vec<PathBuf> = std::fs::read_dir(p)
                .map_err(|e| DataError::Io {
                    path: p.clone(),
                    source: e,
                })?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| {
                    let name = f.file_name().and_then(|n| n.to_str()).unwrap_or("");
                    f.is_file()
                        && name.to_ascii_lowercase().ends_with(".exr")
                        && !name.ends_with(".ref.exr")
                })
                .collect();
            v.sort();
            out.extend(v);
        } else if p.is_file() {
            out.push(p.clone());
        } else {
            return Err(DataError::Io {
                path: p.clone(),
                source: std::io::Error::new(std::io::ErrorKind::NotFound, "no such file or folder"),
            }
            .into());
        }
    }
    if out.is_empty() {
        return Err(UsageError("no EXR inputs found".into()).into());
    }
    Ok(out)
}

/// Camera matrices from a `manifest.csv` beside an input, keyed by file name.
fn cameras_for(
    dir: &Path,
    cache: &mut HashMap<PathBuf, HashMap<String, features::Mat4>>,
) -> Result<()> {
    if cache.contains_key(dir) {
        return Ok(());
    }
    let mut m = HashMap::new();
    let path = dir.join("manifest.csv");
    if path.is_file() {
        for (rec, _) in manifest::read(&path)? {
            m.insert(rec.noisy_file.clone(), rec.camera());
        }
    }
    cache.insert(dir.to_path_buf(), m);
    Ok(())
}

pub struct Summary {
    pub frames: usize,
    pub psnr_noisy: Option<f64>,
    pub psnr_denoised: Option<f64>,
    pub with_reference: usize,
}

/// Denoise `files` into `out_dir` with `model`.
pub fn denoise(
    model: &dyn Denoiser,
    files: &[PathBuf],
    out_dir: &Path,
    exr: bool,
    png: bool,
) -> Result<Summary> {
    let cfg = model.config().clone();
    let list = cfg.feature_list()?;
    let mut cams = HashMap::new();
    let (mut inputs, mut size) = (Vec::new(), None::<(usize, usize)>);
    let mut refs = Vec::new();
    // 1. read and check every input
    for f in files {
        let img = read_passes(f)?;
        let dir = f.parent().unwrap_or(Path::new(".")).to_path_buf();
        cameras_for(&dir, &mut cams)?;
        let name = f
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or_default()
            .to_string();
        let cam = cams[&dir].get(&name);
        let (x, _) = features::assemble(&img, &list, cam)?;
        let m = cfg.multiple();
        if img.width % m != 0 || img.height % m != 0 {
            return Err(UsageError(format!(
                "{}: {}x{} is not a multiple of {m} (the model has {} levels)",
                f.display(),
                img.width,
                img.height,
                cfg.depth
            ))
            .into());
        }
        if let Some((w, h)) = size {
            if (w, h) != (img.width, img.height) {
                return Err(DataError::Resolution {
                    path: f.clone(),
                    got_w: img.width,
                    got_h: img.height,
                    want_w: w,
                    want_h: h,
                }
                .into());
            }
        }
        size = Some((img.width, img.height));
        let noisy_rgb = features::assemble(&img, &"rgb".parse()?, None)
            .ok()
            .map(|(v, _)| v);
        let reference = name
            .strip_suffix(".noisy.exr")
            .map(|stem| dir.join(format!("{stem}.ref.exr")))
            .filter(|r| r.is_file())
            .map(|r| {
                read_passes(&r)
                    .and_then(|i| features::reference_rgb(&i))
                    .map(|(v, _)| v)
            })
            .transpose()?;
        refs.push((noisy_rgb, reference));
        inputs.push(x);
    }
    std::fs::create_dir_all(out_dir).map_err(|e| {
        UsageError(format!(
            "{}: cannot create the output folder: {e}",
            out_dir.display()
        ))
    })?;
    let (w, h) = size.expect("at least one input");
    // 2. run in batches and write
    let batch = 64;
    let (mut pn, mut pd, mut nref) = (0.0, 0.0, 0usize);
    let pb = crate::progress_bar(files.len() as u64, "denoising");
    for (start, chunk) in inputs
        .chunks(batch)
        .enumerate()
        .map(|(i, ch)| (i * batch, ch))
    {
        let flat: Vec<f32> = chunk.iter().flatten().copied().collect();
        let y = model.run(&flat, chunk.len(), h, w)?;
        for k in 0..chunk.len() {
            let i = start + k;
            let img = &y[k * 3 * h * w..(k + 1) * 3 * h * w];
            let stem = files[i]
                .file_stem()
                .and_then(|s| s.to_str())
                .unwrap_or("out")
                .to_string();
            if exr {
                write_exr(&out_dir.join(format!("{stem}.exr")), img, w, h)?;
            }
            if png {
                write_png(&out_dir.join(format!("{stem}.png")), img, w, h)?;
            }
            if let (Some(noisy), Some(r)) = &refs[i] {
                pn += psnr_srgb(noisy, r).min(100.0);
                pd += psnr_srgb(img, r).min(100.0);
                nref += 1;
            }
            pb.inc(1);
        }
    }
    pb.finish_and_clear();
    Ok(Summary {
        frames: files.len(),
        psnr_noisy: (nref > 0).then(|| pn / nref as f64),
        psnr_denoised: (nref > 0).then(|| pd / nref as f64),
        with_reference: nref,
    })
}

/// Linear RGB, channels R, G, B (f32).
pub fn write_exr(path: &Path, img: &[f32], w: usize, h: usize) -> Result<()> {
    let n = w * h;
    crate::io::write_atomic(path, |tmp| {
        exr::prelude::write_rgb_file(tmp, w, h, |x, y| {
            (img[y * w + x], img[n + y * w + x], img[2 * n + y * w + x])
        })
    })
}

/// sRGB, 8 bits per channel.
pub fn write_png(path: &Path, img: &[f32], w: usize, h: usize) -> Result<()> {
    let n = w * h;
    let buf = image::RgbImage::from_fn(w as u32, h as u32, |x, y| {
        let p = y as usize * w + x as usize;
        image::Rgb([0, 1, 2].map(|c| (linear_to_srgb(img[c * n + p]) * 255.0 + 0.5) as u8))
    });
    crate::io::write_atomic(path, |tmp| {
        buf.save_with_format(tmp, image::ImageFormat::Png)
    })
}
