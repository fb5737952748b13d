//! Reading Blender multilayer EXR files into named render passes.
//!
//! Blender names every channel `<ViewLayer>.<Pass>.<Channel>`, e.g. `ViewLayer.Combined.R` or
//! `ViewLayer.Denoising Albedo.G`. Blender 5 writes one EXR *part* per pass (multi-part file,
//! the part named `<ViewLayer>.<Pass>`); Blender 4 writes a single part holding every channel.
//! Both load the same way here: every channel of every part is collected under its full name
//! (a bare channel name inside a named part is prefixed with the part name), then split into
//! view layer, pass and channel letter.
//!
//! A file may hold a second view layer, [`CLEAN_AUX_LAYER`]: the same auxiliary passes rendered
//! at many samples per pixel (`render_cycles.py --clean-aux N`), kept in
//! [`PassImage::clean_aux`] beside the 1-spp layer's.
//!
//! Blender 5 also renamed several passes (`DiffCol` became `Diffuse Color`, and so on);
//! [`canonical_pass`] maps the Blender 4 names onto the Blender 5 ones.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::DataError;

/// Blender 4 (and older) pass names and the Blender 5 name they are read as.
const PASS_ALIASES: &[(&str, &str)] = &[
    ("DiffCol", "Diffuse Color"),
    ("DiffDir", "Diffuse Direct"),
    ("DiffInd", "Diffuse Indirect"),
    ("GlossCol", "Glossy Color"),
    ("GlossDir", "Glossy Direct"),
    ("GlossInd", "Glossy Indirect"),
    ("TransCol", "Transmission Color"),
    ("TransDir", "Transmission Direct"),
    ("TransInd", "Transmission Indirect"),
    ("Z", "Depth"),
    ("Emit", "Emission"),
    ("Env", "Environment"),
    ("AO", "Ambient Occlusion"),
];

/// The Blender 5 name of a pass, whichever Blender version wrote it.
pub fn canonical_pass(name: &str) -> &str {
    PASS_ALIASES
        .iter()
        .find(|(old, _)| *old == name)
        .map(|(_, new)| *new)
        .unwrap_or(name)
}

/// One render pass: its channel letters (in file order, e.g. `B,G,R` or `X,Y,Z`) and the pixels
/// of each channel, row-major, top row first.
#[derive(Debug, Clone)]
pub struct Pass {
    pub channels: BTreeMap<String, Vec<f32>>,
}

impl Pass {
    pub fn channel(&self, letter: &str) -> Option<&[f32]> {
        self.channels.get(letter).map(|v| v.as_slice())
    }
}

/// The view layer of a noisy render that holds its clean auxiliary passes (albedo, normal,
/// depth, colour and glossy passes at N samples per pixel, `render_cycles.py --clean-aux N`).
/// Blender writes a `Combined` pass for it too; that is never read as the colour.
pub const CLEAN_AUX_LAYER: &str = "CleanAux";

/// All passes of one view layer of one EXR file.
#[derive(Debug, Clone)]
pub struct PassImage {
    pub path: PathBuf,
    pub width: usize,
    pub height: usize,
    /// The view layer the passes come from (the first one, other than [`CLEAN_AUX_LAYER`],
    /// that has a `Combined` pass).
    pub view_layer: String,
    pub passes: BTreeMap<String, Pass>,
    /// The file's [`CLEAN_AUX_LAYER`], when it has one.
    pub clean_aux: Option<Box<PassImage>>,
}

/// One pass of a frame held in memory: its name (Blender's), channel letters, and pixels
/// interleaved H×W×C (row-major, top row first, as numpy and most engines hold them).
pub struct InterleavedPass<'a> {
    pub name: &'a str,
    pub letters: &'a [&'a str],
    pub data: &'a [f32],
}

impl PassImage {
    /// A frame from buffers in memory instead of a file (`label` stands for the path in error
    /// messages), so that feature assembly is the same code for both: each pass's data must
    /// hold `width × height × letters.len()` values.
    pub fn from_interleaved(
        label: &str,
        width: usize,
        height: usize,
        passes: &[InterleavedPass],
    ) -> Result<PassImage, String> {
        let n = width * height;
        let mut out = BTreeMap::new();
        for p in passes {
            let c = p.letters.len();
            if p.data.len() != n * c {
                return Err(format!(
                    "{label}: pass '{}' has {} values, expected {height}x{width}x{c}",
                    p.name,
                    p.data.len()
                ));
            }
            let channels = p
                .letters
                .iter()
                .enumerate()
                .map(|(k, l)| {
                    (
                        l.to_string(),
                        p.data.iter().skip(k).step_by(c).copied().collect(),
                    )
                })
                .collect();
            out.insert(p.name.to_string(), Pass { channels });
        }
        Ok(PassImage {
            path: PathBuf::from(label),
            width,
            height,
            view_layer: "memory".into(),
            passes: out,
            clean_aux: None,
        })
    }

    /// Names of the passes found, sorted.
    pub fn pass_names(&self) -> Vec<String> {
        self.passes.keys().cloned().collect()
    }

    /// The pixels of `pass` for the given channel letters, as `letters.len()` planes of
    /// `width*height` values; a clear error naming the file and the passes that do exist.
    pub fn planes(&self, pass: &str, letters: &[&str]) -> Result<Vec<&[f32]>, DataError> {
        let p = self
            .passes
            .get(pass)
            .ok_or_else(|| DataError::MissingPass {
                path: self.path.clone(),
                pass: pass.to_string(),
                found: self.pass_names(),
            })?;
        letters
            .iter()
            .map(|l| {
                p.channel(l).ok_or_else(|| DataError::MissingChannel {
                    path: self.path.clone(),
                    pass: pass.to_string(),
                    channel: l.to_string(),
                    found: p.channels.keys().cloned().collect(),
                })
            })
            .collect()
    }

    /// An RGB(-like) pass, accepting `R,G,B` or `X,Y,Z` channel letters.
    pub fn color3(&self, pass: &str) -> Result<[&[f32]; 3], DataError> {
        let has_rgb = self
            .passes
            .get(pass)
            .map(|p| p.channel("R").is_some())
            .unwrap_or(false);
        let letters: &[&str] = if has_rgb {
            &["R", "G", "B"]
        } else {
            &["X", "Y", "Z"]
        };
        let v = self.planes(pass, letters)?;
        Ok([v[0], v[1], v[2]])
    }

    /// A single-channel pass (`Depth.Z`, an AOV's `X`, or the first channel there is).
    pub fn scalar(&self, pass: &str) -> Result<&[f32], DataError> {
        let p = self
            .passes
            .get(pass)
            .ok_or_else(|| DataError::MissingPass {
                path: self.path.clone(),
                pass: pass.to_string(),
                found: self.pass_names(),
            })?;
        for l in ["Z", "X", "V", "R", "Y", "A"] {
            if let Some(c) = p.channel(l) {
                return Ok(c);
            }
        }
        p.channels
            .values()
            .next()
            .map(|v| v.as_slice())
            .ok_or_else(|| DataError::MissingChannel {
                path: self.path.clone(),
                pass: pass.to_string(),
                channel: "any".into(),
                found: vec![],
            })
    }
}

/// Split a full channel name into (view layer, pass, channel letter).
fn split_name(full: &str) -> Option<(&str, &str, &str)> {
    let last = full.rfind('.')?;
    let (head, letter) = (&full[..last], &full[last + 1..]);
    let first = head.find('.')?;
    Some((&head[..first], &head[first + 1..], letter))
}

/// Most pixels one part of an EXR may declare (8192 × 8192), and most values (pixels ×
/// channels, over all parts) a file may declare: checked on the headers, before any pixel
/// buffer exists. A 1 MB file declaring a 100000×100000 window made the decoder ask for 20 GB
/// and abort the process (an abort, which `catch_unwind` cannot catch). lightspeed's frames
/// are 64×64; 8192² leaves room for any render a user would denoise.
pub const MAX_PART_PIXELS: usize = 8192 * 8192;
pub const MAX_FILE_VALUES: usize = 1 << 30;

static PART_PIXEL_LIMIT: std::sync::atomic::AtomicUsize =
    std::sync::atomic::AtomicUsize::new(MAX_PART_PIXELS);

/// Raise (or lower) the per-part pixel limit for this process (`lightspeed --max-exr-pixels`).
pub fn set_part_pixel_limit(n: usize) {
    PART_PIXEL_LIMIT.store(n.max(1), std::sync::atomic::Ordering::Relaxed);
}

/// The file-wide value limit follows a raised part limit (32 channels per pixel).
fn limit_values() -> usize {
    PART_PIXEL_LIMIT
        .load(std::sync::atomic::Ordering::Relaxed)
        .saturating_mul(32)
}

/// Read every pass of a Blender multilayer EXR file (either layout).
pub fn read_passes(path: &Path) -> Result<PassImage, DataError> {
    let bytes = std::fs::read(path).map_err(|e| DataError::Io {
        path: path.to_path_buf(),
        source: e,
    })?;
    parse_passes(&bytes, path)
}

/// [`read_passes`] on a file's bytes already in memory (`path` names it in errors).
pub fn parse_passes(bytes: &[u8], path: &Path) -> Result<PassImage, DataError> {
    use exr::prelude::*;
    let bad = |msg: String| DataError::BadExr {
        path: path.to_path_buf(),
        msg,
    };
    // Sizes first, from the headers alone.
    let meta = std::panic::catch_unwind(|| {
        exr::meta::MetaData::read_from_buffered(std::io::Cursor::new(bytes), false)
    })
    .map_err(|_| bad("the EXR decoder failed on this file's headers".into()))?
    .map_err(|e| bad(e.to_string()))?;
    let mut values = 0usize;
    for h in &meta.headers {
        let (w, ht) = (h.layer_size.0, h.layer_size.1);
        let limit = PART_PIXEL_LIMIT.load(std::sync::atomic::Ordering::Relaxed);
        let px = w.checked_mul(ht).filter(|&n| n > 0 && n <= limit);
        let Some(px) = px else {
            return Err(bad(format!(
                "declares a {w}x{ht} data window (at most {limit} pixels per part; \
                 lightspeed --max-exr-pixels N raises it)"
            )));
        };
        values = values.saturating_add(px.saturating_mul(h.channels.list.len()));
    }
    if values > MAX_FILE_VALUES.max(limit_values()) {
        return Err(bad(format!(
            "declares {values} pixel values (at most {MAX_FILE_VALUES})"
        )));
    }
    // The exr crate reports malformed files as errors; a panic on some unforeseen input is
    // still turned into an error naming the file rather than aborting a long job.
    let image = std::panic::catch_unwind(|| {
        read()
            .no_deep_data()
            .largest_resolution_level()
            .all_channels()
            .all_layers()
            .all_attributes()
            .non_parallel()
            .from_buffered(std::io::Cursor::new(bytes))
    })
    .map_err(|_| bad("the EXR decoder failed on this file".into()))?
    .map_err(|e| bad(e.to_string()))?;

    let mut size: Option<(usize, usize, String)> = None;
    // view layer -> pass -> channel letter -> pixels
    let mut layers: BTreeMap<String, BTreeMap<String, Pass>> = BTreeMap::new();
    for layer in &image.layer_data {
        let (w, h) = (layer.size.x(), layer.size.y());
        let part_name = layer.attributes.layer_name.as_ref().map(|t| t.to_string());
        let label = part_name.clone().unwrap_or_else(|| "unnamed".into());
        match &size {
            None => size = Some((w, h, label)),
            Some((sw, sh, first)) if (*sw, *sh) != (w, h) => {
                return Err(bad(format!(
                    "part '{label}' is {w}x{h}, part '{first}' {sw}x{sh}: every pass must have the colour's size"
                )))
            }
            _ => {}
        }
        for ch in &layer.channel_data.list {
            let name = ch.name.to_string();
            let full = match &part_name {
                Some(p) if !name.starts_with(&format!("{p}.")) && !name.contains('.') => {
                    format!("{p}.{name}")
                }
                _ => name,
            };
            let Some((vl, pass, letter)) = split_name(&full) else {
                continue; // not a Blender pass channel (e.g. a plain `R`): ignore
            };
            if ch.sampling != Vec2(1, 1) {
                return Err(bad(format!("channel {full} is subsampled")));
            }
            let pixels: Vec<f32> = ch.sample_data.values_as_f32().collect();
            if pixels.len() != w * h {
                return Err(bad(format!(
                    "channel {full} has {} of {} pixels",
                    pixels.len(),
                    w * h
                )));
            }
            layers
                .entry(vl.to_string())
                .or_default()
                .entry(canonical_pass(pass).to_string())
                .or_insert_with(|| Pass {
                    channels: BTreeMap::new(),
                })
                .channels
                .insert(letter.to_string(), pixels);
        }
    }
    let (width, height, _) = size.ok_or_else(|| bad("no image parts".into()))?;
    let clean_aux = layers.remove(CLEAN_AUX_LAYER).map(|passes| {
        Box::new(PassImage {
            // errors about its passes name the layer beside the file
            path: PathBuf::from(format!("{} (view layer {CLEAN_AUX_LAYER})", path.display())),
            width,
            height,
            view_layer: CLEAN_AUX_LAYER.to_string(),
            passes,
            clean_aux: None,
        })
    });
    let chosen = layers
        .iter()
        .find(|(_, passes)| passes.contains_key("Combined"))
        .or_else(|| layers.iter().next())
        .map(|(name, _)| name.clone())
        .ok_or_else(|| {
            bad("no Blender render passes (channels named <ViewLayer>.<Pass>.<Channel>)".into())
        })?;
    let passes = layers.remove(&chosen).unwrap_or_default();
    Ok(PassImage {
        path: path.to_path_buf(),
        width,
        height,
        view_layer: chosen,
        passes,
        clean_aux,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splits_blender_channel_names() {
        assert_eq!(
            split_name("ViewLayer.Denoising Albedo.R"),
            Some(("ViewLayer", "Denoising Albedo", "R"))
        );
        assert_eq!(
            split_name("View Layer.Combined.A"),
            Some(("View Layer", "Combined", "A"))
        );
        assert_eq!(split_name("R"), None);
        assert_eq!(canonical_pass("GlossInd"), "Glossy Indirect");
        assert_eq!(canonical_pass("Normal"), "Normal");
    }
}
