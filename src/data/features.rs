//! Feature assembly: from the passes of one noisy render to a C×H×W input tensor.
//!
//! The channel order of a model's input is the order of its feature list; within a feature it
//! is the order given below. This table is the one place that defines it.
//!
//! | feature         | ch | definition                                                            |
//! |-----------------|----|-----------------------------------------------------------------------|
//! | `rgb`           | 3  | `Combined` R,G,B (linear HDR radiance)                                |
//! | `albedo`        | 3  | `Diffuse Color` + `Glossy Color`, per channel                         |
//! | `roughness`     | 3  | `1 / (1 + Glossy Direct + Glossy Indirect)`, per channel              |
//! | `roughness_aov` | 1  | the `Roughness` shader AOV (true material roughness, built-in scene)  |
//! | `normal`        | 3  | `Normal` X,Y,Z (world space, unit length; 0 on the background)        |
//! | `relnormal`     | 3  | the normal in camera space: `Rᵀ·n`, R = rotation of the camera matrix |
//! | `depth`         | 1  | `1 / (1 + Depth/1 m)`: 1 at the lens, 0.5 at 1 m, 0 for the sky       |
//!
//! `roughness` follows the published design's "inverted sum of glossy direct and indirect
//! light": the sum is HDR radiance, unbounded above, so `1 - sum` would go negative on every
//! highlight. `1 / (1 + sum)` is the same for faint glossy light (≈ `1 - sum` near 0), stays in
//! (0, 1], and is monotone: smooth surfaces that reflect light sharply read low, rough or
//! matte ones (no glossy light) read 1.
//!
//! `depth` uses inverse distance because the sweep's views span 5 cm to hundreds of metres and
//! Blender gives the background a depth of 10¹⁰: the inverse keeps near detail, maps the sky to 0
//! and needs no per-dataset constant.
//!
//! ## Noisy or clean auxiliary passes
//! Every feature but `rgb` is an auxiliary pass. A list reads them from the 1-spp render's own
//! passes ([`AuxSource::Noisy`], the default) or from the file's clean-aux view layer
//! ([`AuxSource::Clean`]: the same passes at N samples per pixel, `render_cycles.py
//! --clean-aux N`), written as a last item `aux=clean` (`rgb,albedo,normal,aux=clean`). The
//! colour is always the 1-spp layer's. Frames held in memory have one set of buffers: their aux
//! are read from those whichever the list says.
//!
//! ## Sanitising (applied to noisy inputs and references alike, and counted)
//! Cycles now and then writes NaN or ±Inf, and at 1 spp extreme fireflies.
//! - radiance (`Combined`, `Glossy Direct`, `Glossy Indirect`): NaN and -Inf → 0, negative → 0,
//!   above [`RADIANCE_MAX`] (and +Inf) → [`RADIANCE_MAX`] (counted as a firefly);
//! - colours (`Diffuse Color`, `Glossy Color`, `Denoising Albedo`): non-finite or negative → 0;
//! - normals: non-finite → 0; depth: non-finite or negative → background (feature value 0);
//! - roughness AOV: non-finite → 0, then clamped to [0, 1].
//!
//! `denoise` (files and in-memory frames) refuses NaN in an aux pass instead
//! ([`check_aux_nan`]): in a user's G-buffer it is a broken buffer, not a path-tracing sample.

use std::fmt;
use std::str::FromStr;

use super::exr::PassImage;
use super::DataError;

/// Radiance above this is clamped (a 1-spp firefly; the brightest emitter of the built-in
/// scene is 25, the sky's sun disc is the only thing brighter).
pub const RADIANCE_MAX: f32 = 256.0;

/// One input feature; see the module table for the exact definitions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Feature {
    Rgb,
    Albedo,
    Roughness,
    RoughnessAov,
    Normal,
    RelNormal,
    Depth,
}

impl Feature {
    pub const ALL: [Feature; 7] = [
        Feature::Rgb,
        Feature::Albedo,
        Feature::Roughness,
        Feature::RoughnessAov,
        Feature::Normal,
        Feature::RelNormal,
        Feature::Depth,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Feature::Rgb => "rgb",
            Feature::Albedo => "albedo",
            Feature::Roughness => "roughness",
            Feature::RoughnessAov => "roughness_aov",
            Feature::Normal => "normal",
            Feature::RelNormal => "relnormal",
            Feature::Depth => "depth",
        }
    }

    pub fn channels(self) -> usize {
        match self {
            Feature::RoughnessAov | Feature::Depth => 1,
            _ => 3,
        }
    }

    /// The passes this feature reads.
    pub fn passes(self) -> &'static [&'static str] {
        match self {
            Feature::Rgb => &["Combined"],
            Feature::Albedo => &["Diffuse Color", "Glossy Color"],
            Feature::Roughness => &["Glossy Direct", "Glossy Indirect"],
            Feature::RoughnessAov => &["Roughness"],
            Feature::Normal | Feature::RelNormal => &["Normal"],
            Feature::Depth => &["Depth"],
        }
    }
}

impl fmt::Display for Feature {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Feature {
    type Err = DataError;
    fn from_str(s: &str) -> Result<Self, DataError> {
        Feature::ALL
            .into_iter()
            .find(|f| f.name() == s.trim())
            .ok_or_else(|| DataError::UnknownFeature(s.trim().to_string()))
    }
}

/// Where a feature list reads its auxiliary features (every feature but `rgb`) from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, clap::ValueEnum)]
pub enum AuxSource {
    /// The 1-spp render's own passes: aliased and noisy, as a path tracer's first sample
    /// gives them.
    #[default]
    Noisy,
    /// The file's `CleanAux` view layer (`exr::CLEAN_AUX_LAYER`): the same passes at N
    /// samples per pixel, anti-aliased and nearly noise-free, as a rasterising engine's
    /// G-buffer gives them.
    Clean,
}

impl AuxSource {
    pub fn name(self) -> &'static str {
        match self {
            AuxSource::Noisy => "noisy",
            AuxSource::Clean => "clean",
        }
    }
}

impl fmt::Display for AuxSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for AuxSource {
    type Err = DataError;
    fn from_str(s: &str) -> Result<Self, DataError> {
        match s.trim() {
            "noisy" => Ok(AuxSource::Noisy),
            "clean" => Ok(AuxSource::Clean),
            other => Err(DataError::UnknownAux(other.to_string())),
        }
    }
}

/// An ordered feature list, e.g. `rgb,albedo,roughness,normal`, and where its aux features
/// come from (`rgb,albedo,roughness,normal,aux=clean`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FeatureList(pub Vec<Feature>, pub AuxSource);

impl FeatureList {
    /// The published final choice: 12 channels, 1-spp aux.
    pub fn default_list() -> Self {
        FeatureList(
            vec![
                Feature::Rgb,
                Feature::Albedo,
                Feature::Roughness,
                Feature::Normal,
            ],
            AuxSource::Noisy,
        )
    }

    /// The same features, their aux read from `aux`.
    pub fn with_aux(&self, aux: AuxSource) -> Self {
        FeatureList(self.0.clone(), aux)
    }

    /// The feature names alone, without the `aux=` item.
    pub fn names(&self) -> Vec<&'static str> {
        self.0.iter().map(|f| f.name()).collect()
    }

    pub fn channels(&self) -> usize {
        self.0.iter().map(|f| f.channels()).sum()
    }

    pub fn needs_camera(&self) -> bool {
        self.0.contains(&Feature::RelNormal)
    }
}

impl Default for FeatureList {
    fn default() -> Self {
        Self::default_list()
    }
}

/// Comma-separated names; `,aux=clean` last for a clean-aux list (a noisy-aux list is written
/// as it always was).
impl fmt::Display for FeatureList {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.names().join(","))?;
        if self.1 != AuxSource::Noisy {
            write!(f, ",aux={}", self.1)?;
        }
        Ok(())
    }
}

impl FromStr for FeatureList {
    type Err = DataError;
    fn from_str(s: &str) -> Result<Self, DataError> {
        let mut aux = None;
        let mut list = Vec::new();
        for item in s.split(',').filter(|p| !p.trim().is_empty()) {
            match item.trim().strip_prefix("aux=") {
                Some(_) if aux.is_some() => return Err(DataError::DuplicateFeature("aux=".into())),
                Some(v) => aux = Some(v.parse()?),
                None => list.push(Feature::from_str(item)?),
            }
        }
        if list.is_empty() {
            return Err(DataError::UnknownFeature(String::new()));
        }
        for (i, f) in list.iter().enumerate() {
            if list[..i].contains(f) {
                return Err(DataError::DuplicateFeature(f.name().to_string()));
            }
        }
        Ok(FeatureList(list, aux.unwrap_or_default()))
    }
}

/// Written as its comma-separated names (`"rgb,albedo,roughness,normal"`, as `config.json`
/// and the ONNX metadata have always held it), parsed and checked when read.
impl serde::Serialize for FeatureList {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&self.to_string())
    }
}

impl<'de> serde::Deserialize<'de> for FeatureList {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// How many values the sanitiser changed, by rule.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct SanitizeStats {
    /// NaN or ±Inf values replaced.
    pub nonfinite: u64,
    /// Negative values set to 0.
    pub negative: u64,
    /// Radiance values above [`RADIANCE_MAX`] clamped (fireflies).
    pub clamped: u64,
}

impl SanitizeStats {
    pub fn add(&mut self, o: SanitizeStats) {
        self.nonfinite += o.nonfinite;
        self.negative += o.negative;
        self.clamped += o.clamped;
    }
    pub fn total(&self) -> u64 {
        self.nonfinite + self.negative + self.clamped
    }
}

/// The sanitising rule for one kind of pass.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rule {
    Radiance,
    Color,
    Normal,
    Unit,
}

/// Apply `rule` to one value, counting what changed.
#[inline]
pub fn sanitize(v: f32, rule: Rule, st: &mut SanitizeStats) -> f32 {
    if !v.is_finite() {
        st.nonfinite += 1;
        return match rule {
            Rule::Radiance if v == f32::INFINITY => RADIANCE_MAX,
            _ => 0.0,
        };
    }
    match rule {
        Rule::Normal => v,
        Rule::Radiance | Rule::Color | Rule::Unit if v < 0.0 => {
            st.negative += 1;
            0.0
        }
        Rule::Radiance if v > RADIANCE_MAX => {
            st.clamped += 1;
            RADIANCE_MAX
        }
        Rule::Unit if v > 1.0 => {
            st.clamped += 1;
            1.0
        }
        _ => v,
    }
}

/// The rule that applies to a pass, by its (Blender 5) name.
pub fn rule_for_pass(pass: &str) -> Option<Rule> {
    Some(match pass {
        "Combined"
        | "Glossy Direct"
        | "Glossy Indirect"
        | "Diffuse Direct"
        | "Diffuse Indirect"
        | "Transmission Direct"
        | "Transmission Indirect"
        | "Emission"
        | "Environment" => Rule::Radiance,
        "Diffuse Color" | "Glossy Color" | "Transmission Color" | "Denoising Albedo" => Rule::Color,
        "Normal" | "Denoising Normal" => Rule::Normal,
        "Roughness" => Rule::Unit,
        _ => return None,
    })
}

/// A camera-to-world matrix, row-major (`m[row][col]`), as in the manifest.
pub type Mat4 = [[f32; 4]; 4];

/// Assemble the input tensor (C×H×W, row-major, C = `features.channels()`).
pub fn assemble(
    img: &PassImage,
    features: &FeatureList,
    camera: Option<&Mat4>,
) -> Result<(Vec<f32>, SanitizeStats), DataError> {
    let n = img.width * img.height;
    let mut out = Vec::with_capacity(features.channels() * n);
    let mut st = SanitizeStats::default();
    let colour = img;
    let img = if features.0.iter().any(|&f| f != Feature::Rgb) {
        aux_layer(img, features.1)?
    } else {
        img
    };
    for &f in &features.0 {
        match f {
            Feature::Rgb => {
                for c in colour.color3("Combined")? {
                    out.extend(c.iter().map(|&v| sanitize(v, Rule::Radiance, &mut st)));
                }
            }
            Feature::Albedo => {
                let d = img.color3("Diffuse Color")?;
                let g = img.color3("Glossy Color")?;
                for c in 0..3 {
                    out.extend(d[c].iter().zip(g[c]).map(|(&a, &b)| {
                        sanitize(a, Rule::Color, &mut st) + sanitize(b, Rule::Color, &mut st)
                    }));
                }
            }
            Feature::Roughness => {
                let d = img.color3("Glossy Direct")?;
                let i = img.color3("Glossy Indirect")?;
                for c in 0..3 {
                    out.extend(d[c].iter().zip(i[c]).map(|(&a, &b)| {
                        let s = sanitize(a, Rule::Radiance, &mut st)
                            + sanitize(b, Rule::Radiance, &mut st);
                        1.0 / (1.0 + s)
                    }));
                }
            }
            Feature::RoughnessAov => {
                let r = img.scalar("Roughness")?;
                out.extend(r.iter().map(|&v| sanitize(v, Rule::Unit, &mut st)));
            }
            Feature::Normal => {
                for c in img.color3("Normal")? {
                    out.extend(c.iter().map(|&v| sanitize(v, Rule::Normal, &mut st)));
                }
            }
            Feature::RelNormal => {
                let m = camera.ok_or_else(|| DataError::NoCamera(img.path.clone()))?;
                let nrm = img.color3("Normal")?;
                let r = camera_rotation(m);
                let start = out.len();
                out.resize(start + 3 * n, 0.0);
                for p in 0..n {
                    let w = [
                        sanitize(nrm[0][p], Rule::Normal, &mut st),
                        sanitize(nrm[1][p], Rule::Normal, &mut st),
                        sanitize(nrm[2][p], Rule::Normal, &mut st),
                    ];
                    for (k, axis) in r.iter().enumerate() {
                        out[start + k * n + p] = axis[0] * w[0] + axis[1] * w[1] + axis[2] * w[2];
                    }
                }
            }
            Feature::Depth => {
                let z = img.scalar("Depth")?;
                out.extend(z.iter().map(|&v| {
                    if !v.is_finite() || v < 0.0 {
                        st.nonfinite += u64::from(!v.is_finite());
                        st.negative += u64::from(v < 0.0);
                        0.0
                    } else {
                        1.0 / (1.0 + v)
                    }
                }));
            }
        }
    }
    Ok((out, st))
}

/// Refuses NaN in the aux passes `features` read (albedo's colour passes, the normal, depth,
/// the roughness AOV; the glossy light that `roughness` reads is radiance, sanitised like the
/// colour): [`DataError::NanInAux`] naming the file and the first such pass. `denoise` calls
/// it on a user's frames, where NaN in a G-buffer is a broken buffer to report, not a sample to
/// zero; the training reader sanitises and counts instead (one bad pixel in a corpus of
/// thousands of renders is no reason to stop a run). ±Inf keeps the sanitising rules (Blender
/// writes the background's depth as +Inf in half float).
pub fn check_aux_nan(img: &PassImage, features: &FeatureList) -> Result<(), DataError> {
    if features.0.iter().all(|&f| f == Feature::Rgb) {
        return Ok(());
    }
    let img = aux_layer(img, features.1)?;
    for &f in &features.0 {
        let passes: &[&str] = match f {
            Feature::Rgb | Feature::Roughness => &[],
            Feature::Albedo => &["Diffuse Color", "Glossy Color"],
            Feature::RoughnessAov => &["Roughness"],
            Feature::Normal | Feature::RelNormal => &["Normal"],
            Feature::Depth => &["Depth"],
        };
        for &name in passes {
            let Some(pass) = img.passes.get(name) else {
                continue; // assemble names the missing pass
            };
            let count: usize = pass
                .channels
                .values()
                .map(|px| px.iter().filter(|v| v.is_nan()).count())
                .sum();
            if count > 0 {
                return Err(DataError::NanInAux {
                    path: img.path.clone(),
                    pass: name.to_string(),
                    count,
                });
            }
        }
    }
    Ok(())
}

/// The passes the aux features of a frame are read from: its own, or its clean-aux layer (an
/// error naming the file when it has none; frames in memory are their own buffers).
fn aux_layer(img: &PassImage, aux: AuxSource) -> Result<&PassImage, DataError> {
    match (aux, img.clean_aux.as_deref()) {
        (AuxSource::Noisy, _) => Ok(img),
        (AuxSource::Clean, Some(clean)) => Ok(clean),
        (AuxSource::Clean, None) if img.view_layer == "memory" => Ok(img),
        (AuxSource::Clean, None) => Err(DataError::NoCleanAux(img.path.clone())),
    }
}

/// The camera's axes (right, up, backward) in world space, normalised: the rows of Rᵀ.
fn camera_rotation(m: &Mat4) -> [[f32; 3]; 3] {
    let mut axes = [[0.0f32; 3]; 3];
    for (k, axis) in axes.iter_mut().enumerate() {
        let col = [m[0][k], m[1][k], m[2][k]];
        let len = (col[0] * col[0] + col[1] * col[1] + col[2] * col[2])
            .sqrt()
            .max(1e-12);
        *axis = [col[0] / len, col[1] / len, col[2] / len];
    }
    axes
}

/// The reference image (3×H×W linear RGB) of a reference render, sanitised as radiance.
pub fn reference_rgb(img: &PassImage) -> Result<(Vec<f32>, SanitizeStats), DataError> {
    let mut st = SanitizeStats::default();
    let mut out = Vec::with_capacity(3 * img.width * img.height);
    for c in img.color3("Combined")? {
        out.extend(c.iter().map(|&v| sanitize(v, Rule::Radiance, &mut st)));
    }
    Ok((out, st))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_feature_lists() {
        let l: FeatureList = "rgb,albedo,roughness,normal".parse().unwrap();
        assert_eq!(l, FeatureList::default_list());
        assert_eq!(l.channels(), 12);
        assert_eq!(l.to_string(), "rgb,albedo,roughness,normal");
        assert!("rgb,foo".parse::<FeatureList>().is_err());
        assert!("rgb,rgb".parse::<FeatureList>().is_err());
        assert_eq!(
            "depth,roughness_aov"
                .parse::<FeatureList>()
                .unwrap()
                .channels(),
            2
        );
    }

    #[test]
    fn sanitize_rules() {
        let mut st = SanitizeStats::default();
        assert_eq!(sanitize(f32::NAN, Rule::Radiance, &mut st), 0.0);
        assert_eq!(
            sanitize(f32::INFINITY, Rule::Radiance, &mut st),
            RADIANCE_MAX
        );
        assert_eq!(sanitize(-1.0, Rule::Radiance, &mut st), 0.0);
        assert_eq!(sanitize(1e6, Rule::Radiance, &mut st), RADIANCE_MAX);
        assert_eq!(sanitize(-0.5, Rule::Normal, &mut st), -0.5);
        assert_eq!(sanitize(1.5, Rule::Unit, &mut st), 1.0);
        assert_eq!(
            st,
            SanitizeStats {
                nonfinite: 2,
                negative: 1,
                clamped: 2
            }
        );
    }
}
