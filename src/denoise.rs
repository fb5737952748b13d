//! `lightspeed denoise`: Blender EXR renders in, denoised EXR (linear R,G,B) and PNG (sRGB 8-bit)
//! out. All inputs are read and checked before anything is written, and each output is written
//! to a temporary file and renamed.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::Result;

use crate::data::{features, manifest, read_passes, DataError};
use crate::error::UsageError;
use crate::metrics::{linear_to_srgb, view_psnr};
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
                    // lossy only for the suffix test: a non-UTF-8 name keeps its bytes
                    let name = f
                        .file_name()
                        .map(|n| n.to_string_lossy().into_owned())
                        .unwrap_or_default();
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

/// The output files of each input: `OUT/STEM.exr` and / or `OUT/STEM.png`, STEM the input's
/// file name without `.exr` (bytes kept as they are, non-UTF-8 too). Refused before anything
/// is read or written: two inputs with one STEM (one output would silently replace the other)
/// and an output that is one of the inputs.
pub fn output_paths(files: &[PathBuf], out: &Outputs) -> Result<Vec<Vec<PathBuf>>> {
    use std::ffi::OsString;
    let stem = |f: &Path| -> OsString {
        let name = f.file_name().map(|n| n.to_os_string()).unwrap_or_default();
        let lossy = name.to_string_lossy();
        if lossy.to_ascii_lowercase().ends_with(".exr") {
            #[cfg(unix)]
            {
                use std::os::unix::ffi::{OsStrExt, OsStringExt};
                let b = name.as_bytes();
                return OsString::from_vec(b[..b.len() - 4].to_vec());
            }
            #[cfg(not(unix))]
            return OsString::from(&lossy[..lossy.len() - 4]);
        }
        name
    };
    let canon = |p: &Path| -> PathBuf {
        // an output does not exist yet: canonicalise its folder, keep its name
        match (p.parent(), p.file_name()) {
            (Some(d), Some(n)) => {
                let d = if d.as_os_str().is_empty() {
                    Path::new(".")
                } else {
                    d
                };
                d.canonicalize().unwrap_or_else(|_| d.to_path_buf()).join(n)
            }
            _ => p.to_path_buf(),
        }
    };
    let inputs: Vec<PathBuf> = files.iter().map(|f| canon(f)).collect();
    let mut seen: HashMap<PathBuf, &Path> = HashMap::new();
    let mut all = Vec::with_capacity(files.len());
    for f in files {
        let s = stem(f);
        let mut paths = vec![];
        for (on, ext) in [(out.exr, "exr"), (out.png, "png")] {
            if !on {
                continue;
            }
            let mut name = s.clone();
            name.push(".");
            name.push(ext);
            let p = out.dir.join(name);
            if p.is_dir() {
                return Err(UsageError(format!(
                    "{}: is a folder where the output of {} must go",
                    p.display(),
                    f.display()
                ))
                .into());
            }
            let c = canon(&p);
            if let Some(i) = inputs.iter().position(|x| *x == c) {
                return Err(UsageError(format!(
                    "{}: denoising {} would overwrite this input; choose another --out",
                    files[i].display(),
                    f.display()
                ))
                .into());
            }
            if let Some(other) = seen.insert(c, f) {
                return Err(UsageError(format!(
                    "{} and {} would both be written to {}: denoise them into separate --out \
                     folders",
                    other.display(),
                    f.display(),
                    p.display()
                ))
                .into());
            }
            paths.push(p);
        }
        all.push(paths);
    }
    Ok(all)
}

/// Camera matrices from a `manifest.csv` beside an input, keyed by file name.
fn cameras_for(
    dir: &Path,
    cache: &mut HashMap<PathBuf, HashMap<String, manifest::Record>>,
) -> Result<()> {
    if cache.contains_key(dir) {
        return Ok(());
    }
    let mut m = HashMap::new();
    let path = dir.join("manifest.csv");
    if path.is_file() {
        for (rec, _) in manifest::read(&path)? {
            m.insert(rec.noisy_file.clone(), rec);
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

/// Where and what `denoise` writes.
pub struct Outputs {
    pub dir: PathBuf,
    pub exr: bool,
    pub png: bool,
    /// A reference file (one input) or a folder of references; None: `NAME.ref.exr` beside
    /// each `NAME.noisy.exr` when present.
    pub reference: Option<PathBuf>,
    /// Frames per call into the runtime.
    pub batch: usize,
    /// Where to read the aux features from; None: where the model was trained to (its
    /// feature list's `aux=`).
    pub aux: Option<crate::data::AuxSource>,
    /// The inputs are frames of camera paths (`render_cycles.py --sequence`, its manifest
    /// beside them): each path's outputs are accumulated over time
    /// ([`crate::temporal::accumulate`]), a cut starting afresh.
    pub sequence: bool,
    /// With `sequence`: the new frame's weight in the blend, in (0, 1].
    pub alpha: f32,
}

/// Mirror index `i` into `0..n` (reflect without repeating the edge, as numpy's 'reflect').
fn reflect(i: isize, n: usize) -> usize {
    if n == 1 {
        return 0;
    }
    let period = 2 * (n as isize - 1);
    let m = i.rem_euclid(period);
    (if m < n as isize { m } else { period - m }) as usize
}

/// Reflect-pad a C×H×W image to C×PH×PW (padding at the bottom and right).
pub fn reflect_pad(x: &[f32], c: usize, h: usize, w: usize, ph: usize, pw: usize) -> Vec<f32> {
    if (ph, pw) == (h, w) {
        return x.to_vec();
    }
    let mut out = vec![0.0; c * ph * pw];
    for ch in 0..c {
        for y in 0..ph {
            let sy = reflect(y as isize, h);
            for xx in 0..pw {
                out[(ch * ph + y) * pw + xx] = x[(ch * h + sy) * w + reflect(xx as isize, w)];
            }
        }
    }
    out
}

/// Crop a C×PH×PW image back to C×H×W.
pub fn crop(x: &[f32], c: usize, ph: usize, pw: usize, h: usize, w: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(c * h * w);
    for ch in 0..c {
        for y in 0..h {
            out.extend_from_slice(&x[(ch * ph + y) * pw..(ch * ph + y) * pw + w]);
        }
    }
    out
}

/// The reference of input `f` (named `name`), if any.
fn reference_for(f: &Path, name: &str, reference: Option<&Path>) -> Option<PathBuf> {
    let stem = name.strip_suffix(".noisy.exr");
    match reference {
        Some(r) if r.is_file() => Some(r.to_path_buf()),
        Some(dir) => stem
            .map(|s| dir.join(format!("{s}.ref.exr")))
            .filter(|p| p.is_file())
            .or_else(|| Some(dir.join(name)).filter(|p| p.is_file())),
        None => stem
            .map(|s| {
                f.parent()
                    .unwrap_or(Path::new("."))
                    .join(format!("{s}.ref.exr"))
            })
            .filter(|p| p.is_file()),
    }
}

struct Input {
    x: Vec<f32>,
    w: usize,
    h: usize,
    noisy: Option<Vec<f32>>,
    reference: Option<Vec<f32>>,
}

/// Denoise `files` with `model` into `out.dir`. Any resolution: frames are reflect-padded to a
/// multiple of 2^depth and cropped back; consecutive frames of one size are batched together.
pub fn denoise(model: &dyn Denoiser, files: &[PathBuf], out: &Outputs) -> Result<Summary> {
    let cfg = model.config().clone();
    let list = cfg.feature_list();
    let list = list.with_aux(out.aux.unwrap_or(list.1));
    let c = cfg.in_channels();
    let m = cfg.multiple();
    let mut cams = HashMap::new();
    let mut inputs: Vec<Input> = Vec::new();
    let outputs = output_paths(files, out)?;
    let (mut geometry, mut path_ids) = (Vec::new(), Vec::new());
    // 1. read and check every input before writing anything
    let pb = crate::progress_bar(files.len() as u64, "reading");
    for f in files {
        let img = read_passes(f)?;
        let dir = f.parent().unwrap_or(Path::new(".")).to_path_buf();
        cameras_for(&dir, &mut cams)?;
        let name = f
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or_default()
            .to_string();
        let rec = cams[&dir].get(&name);
        let cam = rec.map(|r| r.camera());
        if out.sequence {
            let on_path = rec.and_then(|r| Some((r.path?, r.frame?, r.fov_deg?)));
            let Some((path, frame, fov)) = on_path else {
                let why = if rec.is_some() {
                    "its row there has no path, frame and fov_deg"
                } else {
                    "not listed"
                };
                return Err(UsageError(format!(
                    "{}: {why} in {} (--sequence needs the manifest render_cycles.py --sequence \
                     writes beside the frames)",
                    f.display(),
                    dir.join("manifest.csv").display()
                ))
                .into());
            };
            // paths are numbered per folder and family
            let family = rec.map(|r| r.family.clone()).unwrap_or_default();
            let key = (dir.clone(), family, path);
            let id = match path_ids.iter().position(|k| *k == key) {
                Some(i) => i,
                None => {
                    path_ids.push(key);
                    path_ids.len() - 1
                }
            };
            geometry.push((
                id as u32,
                frame,
                crate::temporal::geometry(&img, cam.expect("a row"), fov)?,
            ));
        }
        features::check_aux_nan(&img, &list)?;
        let (x, _) = features::assemble(&img, &list, cam.as_ref())?;
        let x = crate::model::recurrent::widen(&cfg, x, img.width * img.height);
        let noisy = features::assemble(&img, &"rgb".parse()?, None)
            .ok()
            .map(|(v, _)| v);
        let reference = reference_for(f, &name, out.reference.as_deref())
            .map(|r| -> Result<Vec<f32>> {
                let i = read_passes(&r)?;
                if (i.width, i.height) != (img.width, img.height) {
                    return Err(DataError::Resolution {
                        path: r.clone(),
                        got_w: i.width,
                        got_h: i.height,
                        want_w: img.width,
                        want_h: img.height,
                    }
                    .into());
                }
                Ok(features::reference_rgb(&i)?.0)
            })
            .transpose()?;
        inputs.push(Input {
            x,
            w: img.width,
            h: img.height,
            noisy,
            reference,
        });
        pb.inc(1);
    }
    pb.finish_and_clear();
    // a path's frames in order, no gaps (checked before anything is written)
    let pairs = if out.sequence {
        let list: Vec<(u32, u32, &crate::temporal::Geometry)> =
            geometry.iter().map(|(p, f, g)| (*p, *f, g)).collect();
        let pairs = crate::temporal::Pairs::new(&list, |i| files[i].display().to_string())?;
        if pairs.pairs.is_empty() {
            eprintln!(
                "denoise: --sequence: no two consecutive frames of a path among the inputs; each is denoised as a still"
            );
        }
        Some(pairs)
    } else {
        None
    };
    std::fs::create_dir_all(&out.dir).map_err(|e| {
        UsageError(format!(
            "{}: cannot create the output folder: {e}",
            out.dir.display()
        ))
    })?;
    // 2. run in batches of one size and write
    let (mut pn, mut pd, mut nref) = (0.0, 0.0, 0usize);
    let mut held: Vec<Vec<f32>> = Vec::new();
    let pb = crate::progress_bar(files.len() as u64, "denoising");
    if let (true, Some(pairs)) = (cfg.recurrent, &pairs) {
        // a recurrent model carries its own state: each frame is run given the previous
        // output warped into it (no accumulation on top)
        let mut xs: Vec<Vec<f32>> = inputs
            .iter_mut()
            .map(|i| std::mem::take(&mut i.x))
            .collect();
        held = crate::temporal::run_recurrent(&cfg, pairs, &mut xs, |i, x| -> Result<Vec<f32>> {
            let (w, h) = (inputs[i].w, inputs[i].h);
            let (ph, pw) = (h.div_ceil(m) * m, w.div_ceil(m) * m);
            let y = model.run(&reflect_pad(x, c, h, w, ph, pw), 1, ph, pw)?;
            pb.inc(1);
            Ok(crop(&y, 3, ph, pw, h, w))
        })?;
    }
    let mut start = if cfg.recurrent && pairs.is_some() {
        inputs.len()
    } else {
        0
    };
    while start < inputs.len() {
        let (w, h) = (inputs[start].w, inputs[start].h);
        let mut end = start + 1;
        while end < inputs.len()
            && end - start < out.batch.max(1)
            && (inputs[end].w, inputs[end].h) == (w, h)
        {
            end += 1;
        }
        let (ph, pw) = (h.div_ceil(m) * m, w.div_ceil(m) * m);
        let mut flat = Vec::with_capacity((end - start) * c * ph * pw);
        for inp in &inputs[start..end] {
            flat.extend(reflect_pad(&inp.x, c, h, w, ph, pw));
        }
        let y = model.run(&flat, end - start, ph, pw)?;
        for (k, i) in (start..end).enumerate() {
            let img = crop(&y[k * 3 * ph * pw..(k + 1) * 3 * ph * pw], 3, ph, pw, h, w);
            if pairs.is_some() {
                // written once the whole sequence is filtered
                held.push(img);
            } else {
                write_output(&outputs[i], &img, w, h)?;
                if let (Some(noisy), Some(r)) = (&inputs[i].noisy, &inputs[i].reference) {
                    pn += view_psnr(noisy, r);
                    pd += view_psnr(&img, r);
                    nref += 1;
                }
            }
            pb.inc(1);
        }
        start = end;
    }
    pb.finish_and_clear();
    if let Some(pairs) = &pairs {
        let filtered = if cfg.recurrent {
            held
        } else {
            crate::temporal::accumulate(pairs, &held, out.alpha)
        };
        for (i, img) in filtered.iter().enumerate() {
            write_output(&outputs[i], img, inputs[i].w, inputs[i].h)?;
            if let (Some(noisy), Some(r)) = (&inputs[i].noisy, &inputs[i].reference) {
                pn += view_psnr(noisy, r);
                pd += view_psnr(img, r);
                nref += 1;
            }
        }
    }
    Ok(Summary {
        frames: files.len(),
        psnr_noisy: (nref > 0).then(|| pn / nref as f64),
        psnr_denoised: (nref > 0).then(|| pd / nref as f64),
        with_reference: nref,
    })
}

/// Write one output image to each of its paths (EXR or PNG by extension).
fn write_output(paths: &[PathBuf], img: &[f32], w: usize, h: usize) -> Result<()> {
    for p in paths {
        if p.extension().is_some_and(|e| e == "png") {
            write_png(p, img, w, h)?;
        } else {
            write_exr(p, img, w, h)?;
        }
    }
    Ok(())
}

/// Frames held in memory: `n` frames of `h`×`w` pixels, each buffer interleaved N×H×W×C
/// (row-major, top row first), linear as Cycles renders them. `color` is the radiance (C = 3);
/// `albedo` (3) is Diffuse + Glossy Color; `normal` (3) world-space; `roughness` the glossy
/// radiance (Glossy Direct + Indirect, 3) that the `roughness` feature is made of, or a
/// Roughness AOV (1) for `roughness_aov`; `depth` (1) the distance.
pub struct FrameBuffers<'a> {
    pub n: usize,
    pub h: usize,
    pub w: usize,
    pub color: &'a [f32],
    pub albedo: Option<&'a [f32]>,
    pub normal: Option<&'a [f32]>,
    pub roughness: Option<&'a [f32]>,
    pub depth: Option<&'a [f32]>,
    /// A recurrent model's history of each frame (see [`crate::model::recurrent`]): the
    /// previous output warped into it (N×3×H×W, planar, linear) and where that is valid
    /// (N×H×W); None: every frame starts afresh, as a still. What
    /// [`crate::temporal::SequenceState::history`] returns.
    pub history: Option<(&'a [f32], &'a [bool])>,
}

/// Denoise frames held in memory: each frame's buffers become the passes of a `PassImage`, so
/// the model's features are assembled (and NaN, Inf and negative values treated) by the same
/// code as for EXR files; padded and cropped as `denoise` does. Returns N×H×W×3 linear RGB. A
/// buffer the model needs and did not get, or one of the wrong length, is a usage error.
pub fn denoise_buffers(model: &dyn Denoiser, b: &FrameBuffers) -> Result<Vec<f32>> {
    use crate::data::exr::InterleavedPass;
    use crate::data::{Feature, PassImage};
    let cfg = model.config();
    let feats = &cfg.features;
    let need = |f: Feature| feats.0.contains(&f);
    if feats.needs_camera() {
        return Err(UsageError(
            "this model needs camera-space normals (relnormal), which need the camera: \
             denoise its frames from EXR files with a manifest"
                .into(),
        )
        .into());
    }
    let aov = need(Feature::RoughnessAov);
    let frame = b.h * b.w;
    const RGB: &[&str] = &["R", "G", "B"];
    // each buffer: its name, channels, whether the model needs it, and the passes it becomes
    // (the first holds it; the others, which the EXR path adds to it, are zeros)
    let (rough_passes, rough_letters, rough_c): (&[&str], &[&str], usize) = if aov {
        (&["Roughness"], &["X"], 1)
    } else {
        (&["Glossy Direct", "Glossy Indirect"], RGB, 3)
    };
    type Row<'b> = (
        &'static str,
        Option<&'b [f32]>,
        usize,
        bool,
        &'b [&'b str],
        &'b [&'b str],
    );
    let given: [Row; 5] = [
        ("color", Some(b.color), 3, true, &["Combined"], RGB),
        (
            "albedo",
            b.albedo,
            3,
            need(Feature::Albedo),
            &["Diffuse Color", "Glossy Color"],
            RGB,
        ),
        (
            "normal",
            b.normal,
            3,
            need(Feature::Normal),
            &["Normal"],
            &["X", "Y", "Z"],
        ),
        (
            "roughness",
            b.roughness,
            rough_c,
            need(Feature::Roughness) || aov,
            rough_passes,
            rough_letters,
        ),
        (
            "depth",
            b.depth,
            1,
            need(Feature::Depth),
            &["Depth"],
            &["Z"],
        ),
    ];
    for &(name, buf, c, needed, _, _) in &given {
        match buf {
            None if needed => {
                return Err(UsageError(format!(
                    "the model needs the '{name}' buffer (its features: {feats})"
                ))
                .into())
            }
            Some(v) if v.len() != b.n * frame * c => {
                return Err(UsageError(format!(
                    "{name}: {} values, expected {}x{}x{}x{c}",
                    v.len(),
                    b.n,
                    b.h,
                    b.w
                ))
                .into())
            }
            _ => {}
        }
    }
    if b.n == 0 || frame == 0 {
        return Err(UsageError(format!("no pixels: {}x{}x{} frames", b.n, b.h, b.w)).into());
    }
    if let Some((prev, valid)) = b.history {
        if !cfg.recurrent {
            return Err(UsageError(
                "history: this model is not recurrent (it denoises each frame on its own)".into(),
            )
            .into());
        }
        if prev.len() != b.n * 3 * frame || valid.len() != b.n * frame {
            return Err(UsageError(format!(
                "history: {} values and {} mask values, expected {}x3x{}x{} and {}x{}x{}",
                prev.len(),
                valid.len(),
                b.n,
                b.h,
                b.w,
                b.n,
                b.h,
                b.w
            ))
            .into());
        }
    }
    // NaN in a G-buffer is refused, as in files (features::check_aux_nan); the colour, and the
    // glossy light that `roughness` is without the AOV, are radiance and sanitised
    for &(name, buf, _, needed, _, _) in &given {
        let aux = matches!(name, "albedo" | "normal" | "depth") || (name == "roughness" && aov);
        if let (true, true, Some(v)) = (aux, needed, buf) {
            let count = v.iter().filter(|x| x.is_nan()).count();
            if count > 0 {
                return Err(UsageError(format!(
                    "{name}: {count} NaN values: an aux buffer must be finite (NaN in the colour is set to 0)"
                ))
                .into());
            }
        }
    }
    let zeros = vec![0f32; 3 * frame];
    let m = cfg.multiple();
    let (ph, pw) = (b.h.div_ceil(m) * m, b.w.div_ceil(m) * m);
    let c = cfg.in_channels();
    let mut flat = Vec::with_capacity(b.n * c * ph * pw);
    for i in 0..b.n {
        let mut passes = vec![];
        for &(_, buf, c, _, names, letters) in &given {
            let Some(a) = buf else { continue };
            for (k, name) in names.iter().enumerate() {
                let data = if k == 0 {
                    frame_of(a, i, frame, c)
                } else {
                    &zeros[..frame * c]
                };
                passes.push(InterleavedPass {
                    name,
                    letters,
                    data,
                });
            }
        }
        let img = PassImage::from_interleaved(&format!("frame {i}"), b.w, b.h, &passes)
            .map_err(UsageError)?;
        let (x, _) = features::assemble(&img, feats, None)?;
        let mut x = crate::model::recurrent::widen(cfg, x, b.w * b.h);
        if let Some((prev, valid)) = b.history {
            crate::model::recurrent::fill_frame(
                cfg,
                &mut x,
                frame,
                Some((
                    &prev[i * 3 * frame..(i + 1) * 3 * frame],
                    &valid[i * frame..(i + 1) * frame],
                )),
            );
        }
        flat.extend(reflect_pad(&x, c, b.h, b.w, ph, pw));
    }
    let y = model.run(&flat, b.n, ph, pw)?;
    let mut hwc = vec![0f32; b.n * frame * 3];
    for i in 0..b.n {
        let img = crop(
            &y[i * 3 * ph * pw..(i + 1) * 3 * ph * pw],
            3,
            ph,
            pw,
            b.h,
            b.w,
        );
        let dst = &mut hwc[i * frame * 3..(i + 1) * frame * 3];
        for p in 0..frame {
            for k in 0..3 {
                dst[p * 3 + k] = img[k * frame + p];
            }
        }
    }
    Ok(hwc)
}

/// Frame `i` of an interleaved N×H×W×`ch` buffer.
fn frame_of(v: &[f32], i: usize, frame: usize, ch: usize) -> &[f32] {
    &v[i * frame * ch..(i + 1) * frame * ch]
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
