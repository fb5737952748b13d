//! Training-time augmentation, each part a flag, seeded per (seed, epoch, batch) so that a
//! resumed run draws what the uninterrupted one drew:
//!
//! - `flips`: one of the 8 symmetries of the square (identity, 3 rotations by 90°, 4 mirror
//!   images) applied to every channel of the input and to the target; the `relnormal` feature
//!   (camera-space normal: x right, y up) has its x / y components turned to match. World-space
//!   `normal` is left as it is: a mirrored image of a world-space normal is still a plausible
//!   world, and there is no camera frame to turn it in.
//! - `permute`: one of the 6 orders of the colour channels, applied together to every
//!   per-colour feature (`rgb`, `albedo`, `roughness`, which is per colour channel) and to the
//!   target, so no palette can be memorised.
//! - `exposure` a: radiance (`rgb` and the target) scaled by 2^U(−a, a).
//!
//! Augmentation works on linear values, before the model's transform; [`batch`] applies the
//! transform afterwards. Frames are 64×64 already, so there is no random crop.

use rand::{Rng, SeedableRng};

use crate::data::{Feature, FeatureList};
use crate::model::ModelConfig;

/// Which augmentations a training run uses (saved in `train_config.json`).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Augment {
    pub flips: bool,
    pub permute: bool,
    /// a in 2^U(−a, a); 0 = off.
    pub exposure: f64,
}

impl Augment {
    pub fn any(&self) -> bool {
        self.flips || self.permute || self.exposure > 0.0
    }
}

/// What one draw does to one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Draw {
    /// Swap rows and columns first.
    pub transpose: bool,
    /// Then mirror left-right / top-bottom.
    pub flip_x: bool,
    pub flip_y: bool,
    /// Output colour channel k takes input channel `perm[k]`.
    pub perm: [usize; 3],
    pub scale: f32,
}

impl Draw {
    pub const IDENTITY: Draw = Draw {
        transpose: false,
        flip_x: false,
        flip_y: false,
        perm: [0, 1, 2],
        scale: 1.0,
    };

    pub fn sample(aug: &Augment, rng: &mut impl Rng) -> Draw {
        const PERMS: [[usize; 3]; 6] = [
            [0, 1, 2],
            [0, 2, 1],
            [1, 0, 2],
            [1, 2, 0],
            [2, 0, 1],
            [2, 1, 0],
        ];
        let mut d = Draw::IDENTITY;
        if aug.flips {
            d.transpose = rng.random();
            d.flip_x = rng.random();
            d.flip_y = rng.random();
        }
        if aug.permute {
            d.perm = PERMS[rng.random_range(0..6)];
        }
        if aug.exposure > 0.0 {
            d.scale = 2f64.powf(rng.random_range(-aug.exposure..=aug.exposure)) as f32;
        }
        d
    }

    /// Where output pixel (row, col) of an h×w plane reads from (the plane must be square
    /// when transposing).
    #[inline]
    fn source(&self, row: usize, col: usize, h: usize, w: usize) -> usize {
        let r = if self.flip_y { h - 1 - row } else { row };
        let c = if self.flip_x { w - 1 - col } else { col };
        if self.transpose {
            c * w + r
        } else {
            r * w + c
        }
    }

    fn plane(&self, src: &[f32], dst: &mut [f32], h: usize, w: usize, gain: f32) {
        for row in 0..h {
            for col in 0..w {
                dst[row * w + col] = src[self.source(row, col, h, w)] * gain;
            }
        }
    }

    /// The relnormal (x, y) of a pixel after this draw's spatial part: a transpose swaps the
    /// image axes (x right ↔ y down, i.e. x' = −y, y' = −x with y up), a left-right mirror
    /// negates x, a top-bottom mirror negates y.
    fn turn_normal(&self, x: f32, y: f32) -> (f32, f32) {
        let (mut x, mut y) = if self.transpose { (-y, -x) } else { (x, y) };
        if self.flip_x {
            x = -x;
        }
        if self.flip_y {
            y = -y;
        }
        (x, y)
    }
}

/// One frame's input (C×H×W, linear) and target (3×H×W, linear) under `d`, written to
/// `x_out` / `t_out`.
pub fn apply(
    d: &Draw,
    features: &FeatureList,
    (x, t): (&[f32], &[f32]),
    (x_out, t_out): (&mut [f32], &mut [f32]),
    h: usize,
    w: usize,
) {
    assert!(!d.transpose || h == w, "transposing needs square frames");
    let hw = h * w;
    let mut c = 0;
    for f in &features.0 {
        let n = f.channels();
        let colour = matches!(f, Feature::Rgb | Feature::Albedo | Feature::Roughness);
        let gain = if *f == Feature::Rgb { d.scale } else { 1.0 };
        for k in 0..n {
            let from = if colour { d.perm[k] } else { k };
            d.plane(
                &x[(c + from) * hw..(c + from + 1) * hw],
                &mut x_out[(c + k) * hw..(c + k + 1) * hw],
                h,
                w,
                gain,
            );
        }
        if *f == Feature::RelNormal && (d.transpose || d.flip_x || d.flip_y) {
            let (xs, rest) = x_out[c * hw..(c + 2) * hw].split_at_mut(hw);
            for (nx, ny) in xs.iter_mut().zip(rest.iter_mut()) {
                (*nx, *ny) = d.turn_normal(*nx, *ny);
            }
        }
        c += n;
    }
    for k in 0..3 {
        let from = d.perm[k];
        d.plane(
            &t[from * hw..(from + 1) * hw],
            &mut t_out[k * hw..(k + 1) * hw],
            h,
            w,
            d.scale,
        );
    }
}

/// The RNG of one batch: the same (seed, epoch, batch) draws the same augmentations.
pub fn batch_rng(seed: u64, epoch: usize, batch: usize) -> rand::rngs::StdRng {
    rand::rngs::StdRng::seed_from_u64(
        seed ^ 0x9e37_79b9_7f4a_7c15u64
            .wrapping_mul(epoch as u64 + 1)
            .wrapping_add((batch as u64) << 32),
    )
}

/// Augment the frames `idx` of linear `inputs` (N×C×H×W) / `targets` (N×3×H×W) and apply the
/// model's transform: the network's input and loss target for one batch.
#[allow(clippy::too_many_arguments)]
pub fn batch(
    aug: &Augment,
    config: &ModelConfig,
    features: &FeatureList,
    (inputs, targets): (&[f32], &[f32]),
    idx: &[u32],
    (h, w): (usize, usize),
    rng: &mut impl Rng,
) -> (Vec<f32>, Vec<f32>) {
    let (x, t, _) = batch_temporal(
        aug,
        config,
        features,
        (inputs, targets, None),
        idx,
        (h, w),
        rng,
    );
    (x, t)
}

/// A recurrent model's temporal target of one batch (see [`batch_temporal`]): N×3×H×W in the
/// loss's transformed space, and the N×1×H×W mask of the pixels it holds at.
pub type TemporalTarget = (Vec<f32>, Vec<f32>);

/// [`batch`] with a recurrent model's temporal term: `temporal` (N×4×H×W, linear) holds
/// each frame's `W(o_{t−1}) − W(r_{t−1})` (the previous output's and reference's difference,
/// warped into it) and the warp's mask; augmented as the frame is, it becomes the target
/// `τ(max(0, r_t + W(o_{t−1}) − W(r_{t−1})))`: the output whose change from the warped
/// previous output is the reference's change (Bálint et al. 2023's temporal error is the
/// distance to it), with the mask.
#[allow(clippy::too_many_arguments)]
pub fn batch_temporal(
    aug: &Augment,
    config: &ModelConfig,
    features: &FeatureList,
    (inputs, targets, temporal): (&[f32], &[f32], Option<&[f32]>),
    idx: &[u32],
    (h, w): (usize, usize),
    rng: &mut impl Rng,
) -> (Vec<f32>, Vec<f32>, Option<TemporalTarget>) {
    let (c, hw) = (config.in_channels(), h * w);
    let mut x = vec![0f32; idx.len() * c * hw];
    let mut t = vec![0f32; idx.len() * 3 * hw];
    let mut tt = temporal.map(|_| (vec![0f32; idx.len() * 3 * hw], vec![0f32; idx.len() * hw]));
    for (j, &i) in idx.iter().enumerate() {
        let i = i as usize;
        let d = Draw::sample(aug, rng);
        if let (Some(src), Some((tt, mask))) = (temporal, tt.as_mut()) {
            let src = &src[i * 4 * hw..(i + 1) * 4 * hw];
            for k in 0..3 {
                d.plane(
                    &src[d.perm[k] * hw..(d.perm[k] + 1) * hw],
                    &mut tt[(j * 3 + k) * hw..(j * 3 + k + 1) * hw],
                    h,
                    w,
                    d.scale,
                );
            }
            d.plane(
                &src[3 * hw..4 * hw],
                &mut mask[j * hw..(j + 1) * hw],
                h,
                w,
                1.0,
            );
        }
        apply(
            &d,
            features,
            (
                &inputs[i * c * hw..(i + 1) * c * hw],
                &targets[i * 3 * hw..(i + 1) * 3 * hw],
            ),
            (
                &mut x[j * c * hw..(j + 1) * c * hw],
                &mut t[j * 3 * hw..(j + 1) * 3 * hw],
            ),
            h,
            w,
        );
        if config.recurrent {
            // the warped history is radiance (turned, permuted and scaled as rgb), its mask
            // a plain plane
            let p0 = features.channels();
            let (src, dst) = (
                &inputs[i * c * hw..(i + 1) * c * hw],
                &mut x[j * c * hw..(j + 1) * c * hw],
            );
            for k in 0..4 {
                let (from, gain) = if k < 3 {
                    (d.perm[k], d.scale)
                } else {
                    (3, 1.0)
                };
                d.plane(
                    &src[(p0 + from) * hw..(p0 + from + 1) * hw],
                    &mut dst[(p0 + k) * hw..(p0 + k + 1) * hw],
                    h,
                    w,
                    gain,
                );
            }
        }
    }
    if let Some((tt, _)) = tt.as_mut() {
        for (v, &r) in tt.iter_mut().zip(&t) {
            *v = (r + *v).max(0.0);
        }
        transform_target(config, tt, &x, hw);
    }
    transform_target(config, &mut t, &x, hw);
    crate::model::transform_input(config, &mut x, idx.len(), hw);
    (x, t, tt)
}

/// The loss target in the model's transformed space: each frame's linear target (3×H×W in
/// `t`) transformed like its input's rgb, with the albedo of its input `x` (linear, N×C×H×W).
pub fn transform_target(config: &ModelConfig, t: &mut [f32], x: &[f32], hw: usize) {
    let c = config.in_channels();
    let alb = config.albedo_channel();
    for (frame, inp) in t.chunks_mut(3 * hw).zip(x.chunks(c * hw)) {
        for (k, ch) in frame.chunks_mut(hw).enumerate() {
            for (p, v) in ch.iter_mut().enumerate() {
                let a = alb.map_or(0.0, |a| inp[(a + k) * hw + p]);
                *v = crate::model::transform_in(config.transform, *v, a);
            }
        }
    }
}
