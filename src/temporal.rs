//! Camera paths (`render_cycles.py --sequence`): reprojection of one frame into the next, and
//! the temporal metrics `lightspeed eval` reports on a folder of sequences.
//!
//! Conventions are Blender's: a camera-to-world matrix (the manifest's `m00..m33`, row-major)
//! whose camera looks along its local −Z with +Y up; a horizontal field of view (`fov_deg`,
//! sensor fit horizontal); pixel `(x, y)` counted from the top-left corner, its centre at
//! `+0.5`; the Depth pass holds planar depth, the distance along the view axis (Cycles'
//! `camera_z_depth` for a perspective camera), and ≥ [`FAR`] (Blender writes 10¹⁰, or +inf in
//! half float) where a ray met no surface.
//!
//! The warp is a backward warp: every pixel of the current frame is unprojected with its own
//! depth, projected into the previous camera, and the previous image is sampled there
//! (bilinear). It is exact for a static scene up to disocclusion; a pixel is valid when its
//! point lies in the previous frame, in front of its camera, and the previous frame saw the
//! same surface there: the previous depth, interpolated at that position as the colour is,
//! within [`DEPTH_TOLERANCE`] of the point's depth in the previous camera, and the surface
//! normals within 25° (the background is reprojected by rotation alone and valid where the
//! previous frame saw background too). Planar depth was checked on Blender's frames
//! (random-family paths, 2026-12-23): read as planar, 93 % of the pixels' depths agree with
//! the previous frame's where they land; read as distance along the ray, 75 %.
//!
//! The temporal error of Bálint et al. (2023), reported beside PSNR / SSIM / ꟻLIP: the mean
//! over valid pixels and channels of |(o_t − W(o_{t−1})) − (r_t − W(r_{t−1}))| on clamped sRGB
//! (o the output, r the reference, W the warp): the part of the change between frames that
//! the reference does not have. Beside it, the plain frame-to-frame difference
//! |o_t − o_{t−1}| where the reference is unchanged (every channel within
//! [`STATIC_THRESHOLD`]): what a viewer sees as flicker on still parts of the image.

use crate::data::features::Mat4;
use crate::error::UsageError;
use crate::metrics::linear_to_srgb;

/// Depth at or beyond this (metres) is the background.
pub const FAR: f32 = 1.0e6;
/// Relative depth agreement of a valid reprojected pixel (3 %).
pub const DEPTH_TOLERANCE: f32 = 0.03;
/// Cosine of the largest normal change of a valid pixel (25°).
pub const NORMAL_COS: f32 = 0.906;
/// A reference change (clamped sRGB, every channel) below which a pixel counts as static.
pub const STATIC_THRESHOLD: f32 = 0.01;
/// Consecutive cameras this far apart (metres) or turned by this much (degrees) are a cut: the
/// pair is not compared and a recurrent state would start afresh.
pub const CUT_METRES: f32 = 1.0;
pub const CUT_DEGREES: f32 = 30.0;

/// A pinhole camera of one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    /// Camera-to-world, row-major.
    pub to_world: Mat4,
    /// Horizontal field of view, degrees.
    pub fov_deg: f32,
    pub w: usize,
    pub h: usize,
}

fn mul3(m: &Mat4, v: [f32; 3]) -> [f32; 3] {
    [
        m[0][0] * v[0] + m[0][1] * v[1] + m[0][2] * v[2],
        m[1][0] * v[0] + m[1][1] * v[1] + m[1][2] * v[2],
        m[2][0] * v[0] + m[2][1] * v[1] + m[2][2] * v[2],
    ]
}

/// Rᵀ·v: a world direction in the camera's axes (the rotation part is orthonormal; the
/// manifest's matrices carry no scale).
fn mul3_t(m: &Mat4, v: [f32; 3]) -> [f32; 3] {
    [
        m[0][0] * v[0] + m[1][0] * v[1] + m[2][0] * v[2],
        m[0][1] * v[0] + m[1][1] * v[1] + m[2][1] * v[2],
        m[0][2] * v[0] + m[1][2] * v[1] + m[2][2] * v[2],
    ]
}

impl Camera {
    /// The world point seen at pixel `(px, py)`'s centre at planar depth `depth`.
    pub fn unproject(&self, px: usize, py: usize, depth: f32) -> [f32; 3] {
        Pinhole::of(self).unproject(px, py, depth)
    }

    /// Continuous pixel position (centre of pixel i at i + 0.5) and planar depth of a world
    /// point; None behind the camera.
    pub fn project(&self, p: [f32; 3]) -> Option<(f32, f32, f32)> {
        Pinhole::of(self).project(p)
    }

    fn position(&self) -> [f32; 3] {
        [
            self.to_world[0][3],
            self.to_world[1][3],
            self.to_world[2][3],
        ]
    }

    /// Whether the step from `self` to `next` is a cut (a jump, not a camera path).
    pub fn is_cut_to(&self, next: &Camera) -> bool {
        let (a, b) = (self.position(), next.position());
        let dist = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
        // the angle between the two view directions (local −Z)
        let fa = mul3(&self.to_world, [0.0, 0.0, -1.0]);
        let fb = mul3(&next.to_world, [0.0, 0.0, -1.0]);
        let cos = (fa[0] * fb[0] + fa[1] * fb[1] + fa[2] * fb[2]).clamp(-1.0, 1.0);
        dist > CUT_METRES || cos.acos().to_degrees() > CUT_DEGREES || self.fov_deg != next.fov_deg
    }
}

/// A [`Camera`] with the constants of its projection worked out once (the tangents of its
/// half fields of view cost two `tan` calls a pixel otherwise: 0.39–0.42 ms of a 64×64
/// reprojection on the Zen 5, `examples/warp_time.rs`, before this was hoisted out of the
/// per-pixel loop).
struct Pinhole {
    m: Mat4,
    o: [f32; 3],
    tx: f32,
    ty: f32,
    w: f32,
    h: f32,
}

impl Pinhole {
    fn of(c: &Camera) -> Pinhole {
        let tx = (c.fov_deg.to_radians() * 0.5).tan();
        Pinhole {
            m: c.to_world,
            o: c.position(),
            tx,
            ty: tx * c.h as f32 / c.w as f32,
            w: c.w as f32,
            h: c.h as f32,
        }
    }

    /// The camera-space ray through continuous pixel position `(x, y)`, with z = −1.
    fn ray(&self, x: f32, y: f32) -> [f32; 3] {
        let nx = 2.0 * x / self.w - 1.0;
        let ny = 1.0 - 2.0 * y / self.h;
        [nx * self.tx, ny * self.ty, -1.0]
    }

    fn unproject(&self, px: usize, py: usize, depth: f32) -> [f32; 3] {
        let r = self.ray(px as f32 + 0.5, py as f32 + 0.5);
        let d = mul3(&self.m, [r[0] * depth, r[1] * depth, r[2] * depth]);
        [self.o[0] + d[0], self.o[1] + d[1], self.o[2] + d[2]]
    }

    /// Continuous pixel position and planar depth of a camera-space point; None behind the
    /// camera.
    fn camera_to_pixel(&self, c: [f32; 3]) -> Option<(f32, f32, f32)> {
        let depth = -c[2];
        if depth <= 1e-6 {
            return None;
        }
        let nx = c[0] / depth / self.tx;
        let ny = c[1] / depth / self.ty;
        Some(((nx + 1.0) * 0.5 * self.w, (1.0 - ny) * 0.5 * self.h, depth))
    }

    fn project(&self, p: [f32; 3]) -> Option<(f32, f32, f32)> {
        let o = self.o;
        self.camera_to_pixel(mul3_t(&self.m, [p[0] - o[0], p[1] - o[1], p[2] - o[2]]))
    }

    /// Where the background seen at pixel `(px, py)` lies in `other` (a direction: only the
    /// rotation matters).
    fn project_direction(&self, px: usize, py: usize, other: &Pinhole) -> Option<(f32, f32)> {
        let d = mul3(&self.m, self.ray(px as f32 + 0.5, py as f32 + 0.5));
        other
            .camera_to_pixel(mul3_t(&other.m, d))
            .map(|(x, y, _)| (x, y))
    }
}

/// What reprojection needs of one frame: its camera, its Depth pass (H×W) and, optionally,
/// its world-space Normal pass (3×H×W).
#[derive(Debug, Clone)]
pub struct Geometry {
    pub camera: Camera,
    pub depth: Vec<f32>,
    pub normal: Option<Vec<f32>>,
}

/// For each pixel of the current frame, where it lies in the previous one (continuous pixel
/// position) and whether that sample is valid.
#[derive(Debug, Clone)]
pub struct Warp {
    pub w: usize,
    pub h: usize,
    pub at: Vec<(f32, f32)>,
    pub valid: Vec<bool>,
}

impl Warp {
    /// The fraction of valid pixels.
    pub fn valid_fraction(&self) -> f64 {
        self.valid.iter().filter(|&&v| v).count() as f64 / self.valid.len().max(1) as f64
    }

    /// `img` (C×H×W, the previous frame) sampled at every current pixel's position (bilinear,
    /// clamped to the border); invalid pixels are 0.
    pub fn apply(&self, img: &[f32]) -> Vec<f32> {
        let n = self.w * self.h;
        let c = img.len() / n;
        let mut out = vec![0.0; img.len()];
        for (i, (&(x, y), &ok)) in self.at.iter().zip(&self.valid).enumerate() {
            if !ok {
                continue;
            }
            let taps = bilinear_taps(x, y, self.w, self.h);
            for ch in 0..c {
                let plane = &img[ch * n..(ch + 1) * n];
                out[ch * n + i] = taps.iter().map(|&(j, wt)| plane[j] * wt).sum();
            }
        }
        out
    }
}

/// The four taps (index, weight) of a bilinear sample at continuous position `(x, y)`, clamped
/// to the image.
fn bilinear_taps(x: f32, y: f32, w: usize, h: usize) -> [(usize, f32); 4] {
    let (fx, fy) = (x - 0.5, y - 0.5);
    let (x0, y0) = (fx.floor(), fy.floor());
    let (ax, ay) = (fx - x0, fy - y0);
    let cx = |v: f32| (v.max(0.0) as usize).min(w - 1);
    let cy = |v: f32| (v.max(0.0) as usize).min(h - 1);
    let (xa, xb, ya, yb) = (cx(x0), cx(x0 + 1.0), cy(y0), cy(y0 + 1.0));
    [
        (ya * w + xa, (1.0 - ax) * (1.0 - ay)),
        (ya * w + xb, ax * (1.0 - ay)),
        (yb * w + xa, (1.0 - ax) * ay),
        (yb * w + xb, ax * ay),
    ]
}

/// The backward warp of `prev` into `cur` (see the module's doc for the validity rules).
pub fn reproject(cur: &Geometry, prev: &Geometry) -> Warp {
    let (w, h) = (cur.camera.w, cur.camera.h);
    let (cam, prev_cam) = (Pinhole::of(&cur.camera), Pinhole::of(&prev.camera));
    let n = w * h;
    let mut at = vec![(0.0, 0.0); n];
    let mut valid = vec![false; n];
    let inside = |x: f32, y: f32| x >= 0.0 && y >= 0.0 && x <= w as f32 && y <= h as f32;
    for py in 0..h {
        for px in 0..w {
            let i = py * w + px;
            let d = cur.depth[i];
            if d.is_nan() || d <= 0.0 {
                continue;
            }
            if d >= FAR {
                if let Some((x, y)) = cam.project_direction(px, py, &prev_cam) {
                    at[i] = (x, y);
                    valid[i] = inside(x, y)
                        && bilinear_taps(x, y, w, h)
                            .iter()
                            .all(|&(j, wt)| wt <= 0.0 || prev.depth[j] >= FAR);
                }
                continue;
            }
            let p = cam.unproject(px, py, d);
            let Some((x, y, z)) = prev_cam.project(p) else {
                continue;
            };
            at[i] = (x, y);
            if !inside(x, y) {
                continue;
            }
            let taps = bilinear_taps(x, y, w, h);
            // the previous depth interpolated as the colour will be (a tap on the far side of
            // a silhouette pulls it off by far more than the tolerance; testing every tap on
            // its own refused most of a floor seen at a grazing angle, where neighbouring
            // pixels' depths differ by more than 3 %)
            let interpolated: f32 = taps
                .iter()
                .map(|&(j, wt)| prev.depth[j].min(FAR) * wt)
                .sum();
            let same_surface = (interpolated - z).abs() <= DEPTH_TOLERANCE * z;
            let same_facing = match (&cur.normal, &prev.normal) {
                (Some(nc), Some(np)) => {
                    let j = taps
                        .iter()
                        .max_by(|a, b| a.1.total_cmp(&b.1))
                        .expect("four taps")
                        .0;
                    let dot: f32 = (0..3).map(|c| nc[c * n + i] * np[c * n + j]).sum();
                    dot >= NORMAL_COS
                }
                _ => true,
            };
            valid[i] = same_surface && same_facing;
        }
    }
    Warp { w, h, at, valid }
}

/// The consecutive frame pairs of a set of views: for each path, its frames in order, each
/// pair (previous, current) with its warp; pairs across a cut are left out.
#[derive(Debug, Clone, Default)]
pub struct Pairs {
    /// Paths with at least one frame.
    pub paths: usize,
    /// Each path's view indices in frame order (paths by id).
    pub ordered: Vec<Vec<usize>>,
    /// (index of the previous frame, index of the current frame, warp), indices into the set.
    pub pairs: Vec<(usize, usize, Warp)>,
    /// Steps left out as cuts.
    pub cuts: usize,
}

impl Pairs {
    /// Build the pairs of frames given as (path id, frame index, geometry) in any order; `name`
    /// names view i in errors. A gap in a path's frame indices, two views with the same index
    /// or frames of different sizes on one path are refused (the warp would compare frames
    /// that are not neighbours).
    pub fn new(
        frames: &[(u32, u32, &Geometry)],
        name: impl Fn(usize) -> String,
    ) -> Result<Pairs, UsageError> {
        let mut by_path: std::collections::BTreeMap<u32, Vec<usize>> = Default::default();
        for (i, f) in frames.iter().enumerate() {
            by_path.entry(f.0).or_default().push(i);
        }
        let mut out = Pairs {
            paths: by_path.len(),
            ..Pairs::default()
        };
        for (path, mut idx) in by_path {
            idx.sort_by_key(|&i| frames[i].1);
            out.ordered.push(idx.clone());
            for win in idx.windows(2) {
                let (a, b) = (&frames[win[0]], &frames[win[1]]);
                if b.1 == a.1 {
                    return Err(UsageError(format!(
                        "{}: path {path} has frame {} twice (also {})",
                        name(win[1]),
                        b.1,
                        name(win[0])
                    )));
                }
                if b.1 != a.1 + 1 {
                    let missing = if b.1 == a.1 + 2 {
                        format!("frame {} is missing", a.1 + 1)
                    } else {
                        format!("frames {}..{} are missing", a.1 + 1, b.1 - 1)
                    };
                    return Err(UsageError(format!(
                        "{}: path {path} jumps from frame {} to frame {} ({missing})",
                        name(win[1]),
                        a.1,
                        b.1
                    )));
                }
                let (ca, cb) = (&a.2.camera, &b.2.camera);
                if (ca.w, ca.h) != (cb.w, cb.h) {
                    return Err(UsageError(format!(
                        "{}: {}×{} pixels, but frame {} of path {path} has {}×{}",
                        name(win[1]),
                        cb.w,
                        cb.h,
                        a.1,
                        ca.w,
                        ca.h
                    )));
                }
                if ca.is_cut_to(cb) {
                    out.cuts += 1;
                    continue;
                }
                out.pairs.push((win[0], win[1], reproject(b.2, a.2)));
            }
        }
        Ok(out)
    }

    /// The mean fraction of valid pixels over the pairs.
    pub fn valid_fraction(&self) -> f64 {
        if self.pairs.is_empty() {
            return 0.0;
        }
        self.pairs.iter().map(|p| p.2.valid_fraction()).sum::<f64>() / self.pairs.len() as f64
    }
}

/// The history weight of [`accumulate`]'s default: each frame adds 20 % of itself to the
/// reprojected history.
pub const ACCUMULATE_ALPHA: f32 = 0.2;

/// Temporal accumulation of per-frame outputs along each path, the non-learned baseline of
/// real-time renderers (an exponential moving average over reprojected frames, with the
/// history clamped to the current frame's 3×3 neighbourhood, Karis 2014, so that it cannot
/// drag a colour the current frame does not have): frame t gets α·o_t + (1 − α)·clamp(W(h_{t−1}))
/// where the warp is valid, o_t where it is not; a path's first frame and the frame after a
/// cut start afresh. `outputs` are 3×H×W linear RGB per view of the set the pairs index;
/// views that are on no pair keep their output.
pub fn accumulate(pairs: &Pairs, outputs: &[Vec<f32>], alpha: f32) -> Vec<Vec<f32>> {
    let mut hist: Vec<Vec<f32>> = outputs.to_vec();
    // pairs are in path order, each path's frames in order: a frame's history is final when
    // it is the previous frame of the next pair
    for (a, b, warp) in &pairs.pairs {
        if *a >= outputs.len() || *b >= outputs.len() {
            continue;
        }
        hist[*b] = blend(warp, &hist[*a], &outputs[*b], alpha);
    }
    hist
}

/// One step of [`accumulate`]: the current output `cur` (3×H×W) blended with the history
/// `hist` of the previous frame, warped by `warp` and clamped to `cur`'s 3×3 neighbourhood.
pub fn blend(warp: &Warp, hist: &[f32], cur: &[f32], alpha: f32) -> Vec<f32> {
    let (w, h) = (warp.w, warp.h);
    let n = w * h;
    let prev = warp.apply(hist);
    let mut out = cur.to_vec();
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            if !warp.valid[i] {
                continue;
            }
            for c in 0..3 {
                let plane = &cur[c * n..(c + 1) * n];
                let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
                for yy in y.saturating_sub(1)..(y + 2).min(h) {
                    for xx in x.saturating_sub(1)..(x + 2).min(w) {
                        lo = lo.min(plane[yy * w + xx]);
                        hi = hi.max(plane[yy * w + xx]);
                    }
                }
                let k = c * n + i;
                out[k] = alpha * cur[k] + (1.0 - alpha) * prev[k].clamp(lo, hi);
            }
        }
    }
    out
}

/// The state a caller carries along one camera path, frame by frame (the in-process form of
/// `denoise --sequence`): the previous frame's geometry and filtered output.
#[derive(Debug, Clone, Default)]
pub struct SequenceState {
    prev: Option<(Geometry, Vec<f32>)>,
}

impl SequenceState {
    /// Filter this frame's per-frame output (3×H×W linear RGB) with the history: the first
    /// frame, a frame after a cut or after a change of size starts afresh. Returns the
    /// filtered output and whether history was used.
    pub fn step(&mut self, geo: Geometry, output: Vec<f32>, alpha: f32) -> (Vec<f32>, bool) {
        let out = match &self.prev {
            Some((g, hist))
                if (g.camera.w, g.camera.h) == (geo.camera.w, geo.camera.h)
                    && !g.camera.is_cut_to(&geo.camera) =>
            {
                Some(blend(&reproject(&geo, g), hist, &output, alpha))
            }
            _ => None,
        };
        let used = out.is_some();
        let out = out.unwrap_or(output);
        self.prev = Some((geo, out.clone()));
        (out, used)
    }

    /// Forget the history (the next frame starts afresh).
    pub fn reset(&mut self) {
        self.prev = None;
    }

    /// For a recurrent model (`crate::model::recurrent`): the history of the frame `geo`
    /// describes, the previous output warped into it (3×H×W linear) and where that is valid;
    /// None for the first frame, after a cut or a change of size. Run the model with it, then
    /// [`SequenceState::remember`] the output.
    pub fn history(&self, geo: &Geometry) -> Option<(Vec<f32>, Vec<bool>)> {
        match &self.prev {
            Some((g, out))
                if (g.camera.w, g.camera.h) == (geo.camera.w, geo.camera.h)
                    && !g.camera.is_cut_to(&geo.camera) =>
            {
                let w = reproject(geo, g);
                Some((w.apply(out), w.valid))
            }
            _ => None,
        }
    }

    /// Keep this frame's output (3×H×W linear) and geometry for the next frame's
    /// [`SequenceState::history`].
    pub fn remember(&mut self, geo: Geometry, output: Vec<f32>) {
        self.prev = Some((geo, output));
    }
}

/// Run a recurrent model (`crate::model::recurrent`) along camera paths: `inputs` are the
/// frames' raw (untransformed) C×H×W model inputs, C the model's `in_channels`, in any order;
/// each path's frames are run in frame order by `run(i, input)` (returning frame `i`'s linear
/// 3×H×W output), each given the previous frame's output warped into it and the warp's mask
/// (written into `inputs`); a path's first frame and a frame after a cut get their own noisy
/// rgb and a zero mask. A frame on no path of `pairs` is run as a still. Returns every frame's
/// output, in `inputs`' order.
pub fn run_recurrent<E>(
    cfg: &crate::model::ModelConfig,
    pairs: &Pairs,
    inputs: &mut [Vec<f32>],
    mut run: impl FnMut(usize, &[f32]) -> Result<Vec<f32>, E>,
) -> Result<Vec<Vec<f32>>, E> {
    use crate::model::recurrent::fill_frame;
    let c = cfg.in_channels();
    let mut warp_into = std::collections::HashMap::new();
    for (p, cur, w) in &pairs.pairs {
        warp_into.insert(*cur, (*p, w));
    }
    let mut outs: Vec<Option<Vec<f32>>> = vec![None; inputs.len()];
    let on_paths = pairs.ordered.iter().flatten().copied();
    let mut on_a_path = vec![false; inputs.len()];
    on_paths.clone().for_each(|i| on_a_path[i] = true);
    let stills: Vec<usize> = (0..inputs.len()).filter(|&i| !on_a_path[i]).collect();
    for i in on_paths.chain(stills) {
        let hw = inputs[i].len() / c;
        let hist = warp_into
            .get(&i)
            .and_then(|(p, w)| Some((w.apply(outs[*p].as_ref()?), &w.valid)));
        match &hist {
            Some((h, valid)) => fill_frame(cfg, &mut inputs[i], hw, Some((h, valid))),
            None => fill_frame(cfg, &mut inputs[i], hw, None),
        }
        outs[i] = Some(run(i, &inputs[i])?);
    }
    Ok(outs.into_iter().map(Option::unwrap_or_default).collect())
}

/// The temporal metrics of one method's outputs.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TemporalScore {
    /// Frame pairs compared (those whose two outputs exist).
    pub pairs: usize,
    /// Bálint et al.'s temporal error (clamped sRGB), pooled over the valid pixels and
    /// channels of every pair; lower is better, 0 for the reference.
    pub temporal_error: f64,
    /// Mean |o_t − o_{t−1}| (clamped sRGB) over the pixels where the reference is unchanged;
    /// None when no pair has such a pixel.
    pub flicker: Option<f64>,
    /// The fraction of pixels that counted as static.
    pub static_fraction: f64,
}

/// Score `outputs` (3×H×W linear RGB per view, possibly fewer than the set: pairs past the end
/// are skipped) against `refs` over `pairs`.
pub fn score(pairs: &Pairs, outputs: &[Vec<f32>], refs: &[Vec<f32>]) -> TemporalScore {
    let srgb = |v: &[f32]| -> Vec<f32> { v.iter().map(|&x| linear_to_srgb(x)).collect() };
    let (mut err, mut n_err) = (0.0f64, 0usize);
    let (mut flick, mut n_static, mut n_px) = (0.0f64, 0usize, 0usize);
    let mut used = 0;
    for (a, b, warp) in &pairs.pairs {
        if *a >= outputs.len() || *b >= outputs.len() {
            continue;
        }
        used += 1;
        let (oa, ob, ra, rb) = (
            srgb(&outputs[*a]),
            srgb(&outputs[*b]),
            srgb(&refs[*a]),
            srgb(&refs[*b]),
        );
        let (woa, wra) = (warp.apply(&oa), warp.apply(&ra));
        let n = warp.w * warp.h;
        for i in 0..n {
            let still = (0..3).all(|c| (rb[c * n + i] - ra[c * n + i]).abs() < STATIC_THRESHOLD);
            n_px += 1;
            if still {
                n_static += 1;
                for c in 0..3 {
                    flick += f64::from((ob[c * n + i] - oa[c * n + i]).abs()) / 3.0;
                }
            }
            if !warp.valid[i] {
                continue;
            }
            for c in 0..3 {
                let k = c * n + i;
                err += f64::from(((ob[k] - woa[k]) - (rb[k] - wra[k])).abs());
                n_err += 1;
            }
        }
    }
    TemporalScore {
        pairs: used,
        temporal_error: if n_err > 0 { err / n_err as f64 } else { 0.0 },
        flicker: (n_static > 0).then(|| flick / n_static as f64),
        static_fraction: if n_px > 0 {
            n_static as f64 / n_px as f64
        } else {
            0.0
        },
    }
}

/// The sequence geometry of the views named `names` (noisy file names, as
/// [`crate::data::frames::Frames::names`]) of a dataset: None when no view of the dataset is
/// on a camera path; an error naming the file when one of them is not (a set mixing sweeps
/// and paths), lacks its field of view, or its noisy render has no Depth pass. Each view's
/// path is given as an index into the set's paths, ordered by (manifest path id, family).
pub fn load(
    ds: &crate::data::Dataset,
    names: &[String],
) -> anyhow::Result<Option<Vec<(u32, u32, Geometry)>>> {
    let by_name: std::collections::HashMap<String, &crate::data::View> = ds
        .views
        .iter()
        .filter_map(|v| Some((v.noisy.file_name()?.to_string_lossy().into_owned(), v)))
        .collect();
    let on_path = |v: &crate::data::View| v.record.as_ref().is_some_and(|r| r.path.is_some());
    if !names
        .iter()
        .any(|n| by_name.get(n).is_some_and(|v| on_path(v)))
    {
        return Ok(None);
    }
    let mut out = Vec::with_capacity(names.len());
    for n in names {
        let v = by_name
            .get(n)
            .ok_or_else(|| UsageError(format!("{n}: not a view of the dataset")))?;
        let shown = v.noisy.display();
        let r = v
            .record
            .as_ref()
            .filter(|r| r.path.is_some())
            .ok_or_else(|| {
                UsageError(format!(
                    "{shown}: not on a camera path (the set mixes sequences and single views)"
                ))
            })?;
        let (Some(path), Some(frame), Some(fov)) = (r.path, r.frame, r.fov_deg) else {
            return Err(UsageError(format!(
                "{shown}: its manifest row has a path but no frame index or fov_deg"
            ))
            .into());
        };
        let img = crate::data::exr::read_passes(&v.noisy)?;
        out.push((
            (r.family.clone(), path),
            frame,
            geometry(&img, r.camera(), fov)?,
        ));
    }
    // path ids are numbered per family (each from 1,000,000): a folder merged from both
    // families holds a random and a structured path 1000004, two paths, not one
    let mut keys: Vec<(u32, String)> = out.iter().map(|((f, p), _, _)| (*p, f.clone())).collect();
    keys.sort();
    keys.dedup();
    Ok(Some(
        out.into_iter()
            .map(|((f, p), frame, g)| {
                let id = keys.binary_search(&(p, f)).expect("a key of its own") as u32;
                (id, frame, g)
            })
            .collect(),
    ))
}

/// The consecutive frame pairs of the views `names` of a dataset ([`load`], then
/// [`Pairs::new`], `name` naming view i in errors); None when none is on a camera path.
pub fn load_pairs(
    ds: &crate::data::Dataset,
    names: &[String],
    name: impl Fn(usize) -> String,
) -> anyhow::Result<Option<Pairs>> {
    let Some(geo) = load(ds, names)? else {
        return Ok(None);
    };
    let list: Vec<(u32, u32, &Geometry)> = geo.iter().map(|(p, f, g)| (*p, *f, g)).collect();
    Ok(Some(Pairs::new(&list, name)?))
}

/// The geometry of one frame: its Depth pass and (when there is one) its Normal pass, with the
/// camera of its manifest row.
pub fn geometry(
    img: &crate::data::PassImage,
    to_world: Mat4,
    fov_deg: f32,
) -> Result<Geometry, crate::data::DataError> {
    let depth = img.scalar("Depth")?.to_vec();
    let normal = img
        .planes("Normal", &["X", "Y", "Z"])
        .ok()
        .map(|p| p.concat());
    let camera = Camera {
        to_world,
        fov_deg,
        w: img.width,
        h: img.height,
    };
    Ok(Geometry {
        camera,
        depth,
        normal,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A camera at `pos` looking along +Y (Blender: rotation X = 90°), turned by `yaw`
    /// degrees about +Z.
    fn cam(pos: [f32; 3], yaw: f32, w: usize) -> Camera {
        let (s, c) = yaw.to_radians().sin_cos();
        // columns: camera x (right), y (up), z (backward) in world space
        let right = [c, s, 0.0];
        let up = [0.0, 0.0, 1.0];
        let back = [s, -c, 0.0];
        Camera {
            to_world: [
                [right[0], up[0], back[0], pos[0]],
                [right[1], up[1], back[1], pos[1]],
                [right[2], up[2], back[2], pos[2]],
                [0.0, 0.0, 0.0, 1.0],
            ],
            fov_deg: 90.0,
            w,
            h: w,
        }
    }

    /// A wall at y = `wall` with a box face at y = `near` for |x| < `half` (world), seen by
    /// `c`: depth per pixel by ray casting, and a pattern painted on the surfaces by their
    /// world x and z.
    fn render(c: &Camera, wall: f32, near: f32, half: f32) -> (Geometry, Vec<f32>) {
        let n = c.w * c.h;
        let (mut depth, mut img) = (vec![0.0; n], vec![0.0; 3 * n]);
        for py in 0..c.h {
            for px in 0..c.w {
                let o = c.position();
                let r = Pinhole::of(c).ray(px as f32 + 0.5, py as f32 + 0.5);
                let d = mul3(&c.to_world, r);
                let hit = |y: f32| (y - o[1]) / d[1];
                let mut t = hit(wall);
                let tb = hit(near);
                if tb > 0.0 && (o[0] + tb * d[0]).abs() < half {
                    t = tb;
                }
                let p = [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
                let i = py * c.w + px;
                depth[i] = t; // planar: the ray has z = −1 in camera space
                let v = 0.5 + 0.4 * (p[0] * 1.3).sin() * (p[2] * 0.9).cos();
                for ch in 0..3 {
                    img[ch * n + i] = v * (1.0 + 0.1 * ch as f32);
                }
            }
        }
        let normal = (0..3)
            .flat_map(|ch| std::iter::repeat_n(if ch == 1 { -1.0 } else { 0.0 }, n))
            .collect();
        (
            Geometry {
                camera: *c,
                depth,
                normal: Some(normal),
            },
            img,
        )
    }

    #[test]
    fn project_inverts_unproject() {
        let c = cam([0.3, -1.0, 1.2], 17.0, 16);
        for (px, py, d) in [(0, 0, 2.0), (7, 11, 5.5), (15, 15, 0.7)] {
            let (x, y, z) = c.project(c.unproject(px, py, d)).unwrap();
            assert!((x - (px as f32 + 0.5)).abs() < 1e-4, "{x}");
            assert!((y - (py as f32 + 0.5)).abs() < 1e-4, "{y}");
            assert!((z - d).abs() < 1e-4, "{z}");
        }
        // the image's top row looks up, its left column left (camera looks along +Y, yaw 0)
        let c = cam([0.0, 0.0, 0.0], 0.0, 8);
        let top = c.unproject(4, 0, 1.0);
        let left = c.unproject(0, 4, 1.0);
        assert!(top[2] > 0.5 && left[0] < -0.5 && top[1] > 0.99);
    }

    #[test]
    fn a_sideways_step_moves_the_wall_by_the_expected_pixels() {
        // 90° fov, 32 px: at 4 m a pixel spans 8 m / 32 = 0.25 m; a 0.5 m step right moves the
        // wall 2 px left in the new frame, so the current pixel x lies at x + 2 in the previous
        let w = 32;
        let (a, b) = (cam([0.0, 0.0, 1.0], 0.0, w), cam([0.5, 0.0, 1.0], 0.0, w));
        let (ga, ia) = render(&a, 4.0, 4.0, 0.0);
        let (gb, ib) = render(&b, 4.0, 4.0, 0.0);
        let warp = reproject(&gb, &ga);
        for py in 0..w {
            for px in 0..w {
                let i = py * w + px;
                let (x, y) = warp.at[i];
                assert!((x - (px as f32 + 2.5)).abs() < 1e-3, "{x} at {px}");
                assert!((y - (py as f32 + 0.5)).abs() < 1e-3);
                // the two right-most columns were outside the previous frame
                assert_eq!(warp.valid[i], px + 2 < w, "pixel {px},{py}");
            }
        }
        // the warped previous frame is the current one wherever it is valid
        let warped = warp.apply(&ia);
        let n = w * w;
        for c in 0..3 {
            for i in (0..n).filter(|&i| warp.valid[i]) {
                assert!((warped[c * n + i] - ib[c * n + i]).abs() < 1e-4);
            }
        }
    }

    #[test]
    fn disoccluded_pixels_are_masked() {
        // a box face 1.5 m in front of a wall at 6 m; stepping right uncovers wall on the box's
        // left side (the previous frame saw the box there)
        let w = 48;
        let (a, b) = (cam([0.0, 0.0, 1.0], 0.0, w), cam([0.4, 0.0, 1.0], 0.0, w));
        let (ga, ia) = render(&a, 6.0, 1.5, 0.3);
        let (gb, ib) = render(&b, 6.0, 1.5, 0.3);
        let warp = reproject(&gb, &ga);
        let n = w * w;
        let row = w / 2;
        let mut uncovered = 0;
        for px in 0..w {
            let i = row * w + px;
            let (x, _) = warp.at[i];
            let src = (x - 0.5).round() as isize;
            if gb.depth[i] > 5.0 && (0..w as isize).contains(&src) {
                // a wall pixel whose previous position showed the box: disoccluded
                if ga.depth[row * w + src as usize] < 2.0 {
                    uncovered += 1;
                    assert!(!warp.valid[i], "disoccluded pixel {px} marked valid");
                }
            }
        }
        assert!(
            uncovered >= 2,
            "the step uncovers some wall ({uncovered} px)"
        );
        // and wherever the warp is valid, it reproduces the current frame (the pattern is
        // smooth, so bilinear sampling is close)
        let warped = warp.apply(&ia);
        let valid = (0..n).filter(|&i| warp.valid[i]).count();
        assert!(valid > n / 2, "{valid} of {n} valid");
        let err: f32 = (0..n)
            .filter(|&i| warp.valid[i])
            .map(|i| (warped[i] - ib[i]).abs())
            .sum::<f32>()
            / valid as f32;
        assert!(err < 0.01, "mean error {err}");
    }

    #[test]
    fn background_follows_the_rotation_and_cuts_are_found() {
        let w = 16;
        let a = cam([0.0, 0.0, 1.0], 0.0, w);
        let b = cam([0.0, 0.0, 1.0], 5.0, w);
        let sky = |c: &Camera| Geometry {
            camera: *c,
            depth: vec![1e10; w * w],
            normal: None,
        };
        let warp = reproject(&sky(&b), &sky(&a));
        // a turn left (counter-clockwise seen from above) moves the image right: the current
        // centre lies right of the previous centre
        let (x, _) = warp.at[(w / 2) * w + w / 2];
        assert!(x < w as f32 / 2.0 + 0.5, "{x}");
        assert!(warp.valid_fraction() > 0.8);
        assert!(!a.is_cut_to(&b));
        assert!(a.is_cut_to(&cam([0.0, 0.0, 1.0], 45.0, w)));
        assert!(a.is_cut_to(&cam([2.0, 0.0, 1.0], 0.0, w)));
    }

    #[test]
    fn temporal_error_is_zero_for_the_reference_and_counts_flicker() {
        let w = 32;
        let cams = [0.0, 0.25, 0.5].map(|x| cam([x, 0.0, 1.0], 0.0, w));
        let rendered: Vec<(Geometry, Vec<f32>)> =
            cams.iter().map(|c| render(c, 4.0, 4.0, 0.0)).collect();
        let frames: Vec<(u32, u32, &Geometry)> = rendered
            .iter()
            .enumerate()
            .map(|(i, (g, _))| (7, i as u32, g))
            .collect();
        let pairs = Pairs::new(&frames, |i| format!("view {i}")).unwrap();
        assert_eq!((pairs.paths, pairs.pairs.len(), pairs.cuts), (1, 2, 0));
        let refs: Vec<Vec<f32>> = rendered.iter().map(|r| r.1.clone()).collect();
        let s = score(&pairs, &refs, &refs);
        assert_eq!(s.pairs, 2);
        assert!(s.temporal_error < 1e-3, "{}", s.temporal_error);
        // outputs with noise that changes every frame: a temporal error about the noise's size
        let noisy: Vec<Vec<f32>> = refs
            .iter()
            .enumerate()
            .map(|(f, r)| {
                r.iter()
                    .enumerate()
                    .map(|(k, &v)| v * (1.0 + 0.2 * (((k * 7 + f * 13) % 5) as f32 - 2.0) / 2.0))
                    .collect()
            })
            .collect();
        let s2 = score(&pairs, &noisy, &refs);
        assert!(s2.temporal_error > 0.02, "{}", s2.temporal_error);
        // only the frames that exist are compared
        assert_eq!(score(&pairs, &noisy[..2], &refs).pairs, 1);
    }

    #[test]
    fn accumulation_averages_noise_along_a_path_and_keeps_a_still_frame() {
        let w = 32;
        let cams: Vec<Camera> = (0..8)
            .map(|k| cam([0.05 * k as f32, 0.0, 1.0], 0.0, w))
            .collect();
        let rendered: Vec<(Geometry, Vec<f32>)> =
            cams.iter().map(|c| render(c, 4.0, 4.0, 0.0)).collect();
        let frames: Vec<(u32, u32, &Geometry)> = rendered
            .iter()
            .enumerate()
            .map(|(i, (g, _))| (3, i as u32, g))
            .collect();
        let pairs = Pairs::new(&frames, |i| format!("view {i}")).unwrap();
        let refs: Vec<Vec<f32>> = rendered.iter().map(|r| r.1.clone()).collect();
        // the reference itself is (nearly) a fixed point
        let same = accumulate(&pairs, &refs, ACCUMULATE_ALPHA);
        let d: f32 = same[7]
            .iter()
            .zip(&refs[7])
            .map(|(a, b)| (a - b).abs())
            .sum::<f32>()
            / refs[7].len() as f32;
        assert!(d < 0.01, "{d}");
        // noise that changes every frame shrinks
        let noisy: Vec<Vec<f32>> = refs
            .iter()
            .enumerate()
            .map(|(f, r)| {
                r.iter()
                    .enumerate()
                    .map(|(k, &v)| v + 0.1 * ((((k * 7919 + f * 104729) % 13) as f32) / 6.0 - 1.0))
                    .collect()
            })
            .collect();
        let acc = accumulate(&pairs, &noisy, ACCUMULATE_ALPHA);
        let err = |x: &[f32]| -> f32 {
            x.iter()
                .zip(&refs[7])
                .map(|(a, b)| (a - b).abs())
                .sum::<f32>()
                / x.len() as f32
        };
        assert!(
            err(&acc[7]) < 0.8 * err(&noisy[7]),
            "{} vs {}",
            err(&acc[7]),
            err(&noisy[7])
        );
        assert!(
            score(&pairs, &acc, &refs).temporal_error < score(&pairs, &noisy, &refs).temporal_error
        );
        // the first frame of a path is its own output
        assert_eq!(acc[0], noisy[0]);
        // frame by frame, the state gives the same frames
        let mut st = SequenceState::default();
        for (k, (g, _)) in rendered.iter().enumerate() {
            let (y, used) = st.step(g.clone(), noisy[k].clone(), ACCUMULATE_ALPHA);
            assert_eq!(used, k > 0);
            assert_eq!(y, acc[k], "frame {k}");
        }
        // a jump is a cut: no history
        let far = render(&cam([5.0, 0.0, 1.0], 0.0, w), 4.0, 4.0, 0.0);
        assert!(!st.step(far.0, far.1.clone(), ACCUMULATE_ALPHA).1);
    }

    #[test]
    fn gaps_and_repeats_in_a_path_are_refused() {
        let c = cam([0.0, 0.0, 1.0], 0.0, 8);
        let g = Geometry {
            camera: c,
            depth: vec![3.0; 64],
            normal: None,
        };
        let name = |i: usize| format!("view_{i}.noisy.exr");
        let e = Pairs::new(&[(1, 0, &g), (1, 2, &g)], name).unwrap_err();
        assert!(e.0.contains("jumps from frame 0 to frame 2"), "{}", e.0);
        let e = Pairs::new(&[(1, 3, &g), (1, 3, &g)], name).unwrap_err();
        assert!(e.0.contains("frame 3 twice"), "{}", e.0);
        // one frame per path: nothing to compare, no error
        let p = Pairs::new(&[(1, 0, &g), (2, 5, &g)], name).unwrap();
        assert_eq!((p.paths, p.pairs.len()), (2, 0));
    }
}
