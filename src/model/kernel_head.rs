//! The kernel-predicting output head (Bako et al. 2017, "Kernel-Predicting Convolutional
//! Networks for Denoising Monte Carlo Renderings").
//!
//! The last 1×1 convolution emits k² logits per pixel; their softmax over the k² taps weighs
//! the k×k neighbourhood (taps `dilation` pixels apart, edge pixels repeated beyond the frame)
//! of the frame's own noisy radiance. The average is taken in *linear* (for `demod`:
//! demodulated) radiance, so that it is by construction an energy-preserving weighted mean of
//! the frame's samples: the network's transformed rgb input `r` is first mapped back,
//! `lin = exp(r) − 1` (`log1p`, `demod`; `none` uses `r`), averaged, `s = Σ_j w_j · lin_j`,
//! and returned in the transformed space the loss and the runtimes expect, `ln(1 + s)`. The
//! model's inverse transform then applies as for the direct head (`exp(y) − 1`, times
//! `albedo + ε` for `demod`). Averaging the log values instead would darken: the mean of
//! `ln(1 + x)` over 1-spp samples is below `ln(1 + mean x)` wherever they are noisy.
//!
//! Two implementations with the same numbers: [`reference`] on candle's ops (any dtype,
//! differentiable by autograd; the training path of `Kernels::Candle` and the check of the
//! other), and [`forward`] / [`backward`] on plain f32 buffers for the hand-written training
//! step and inference ([`apply`]). The fast one is checked against the reference's forward
//! and autograd gradients in `tests/gradcheck.rs`, the reference by finite differences. The
//! ONNX form (a Slice per tap of the edge-padded rgb, the softmax written out, Mul, Sum)
//! is in `onnx::build`.
//!
//! **More scales** (`kernel_scales` = S up to [`MAX_KERNEL_SCALES`]): scale `s` is a set of k²
//! taps `dilation · 2^s` apart on source `s`, an à-trous pyramid of the linear frame (source 0;
//! source `s` is source `s − 1` blurred by the separable 1-2-1 tent with its taps `2^(s−1)`
//! px apart, edge pixels repeated), which stands in for a frame downsampled by `2^s` and
//! filtered there, at full resolution and without an upsampling step. The last convolution
//! emits S·k² logits and one softmax over all of them weighs every set, so the output is still
//! a convex combination of the frame's own (blurred) samples and the network chooses per pixel
//! how far to reach: a 9×9 kernel at two scales reaches 17×17 pixels with 162 logits (fewer
//! than one 13×13 kernel's 169); a 5×5 kernel at four scales reaches 33×33 with 100. Two scales
//! are the earlier two-scale head unchanged (its tent has step 1). Multi-scale kernel
//! prediction follows Vogels et al. 2018 ("Denoising with Kernel Prediction and Asymmetric
//! Loss Functions"), which combines scales with a learned per-pixel blend after separate
//! filtering at reduced resolution; the single softmax over an à-trous pyramid is our
//! simplification of it (the pyramid of Dammertz et al. 2010's à-trous wavelet filter).
//!
//! **The pooled pyramid** ([`Pyramid::Pooled`]) is Vogels et al.'s form: source `s` is the
//! frame 2×2-average-pooled `s` times, scale `s`'s k² logits are pooled the same way and
//! soft-maxed on their own, its k×k taps (`dilation` apart) filter source `s` at its
//! `h/2^s × w/2^s` pixels, the result is doubled back `s` times ([`up2`], bilinear), and S
//! more logits blend the scales by a per-pixel softmax. Still a convex combination of the
//! frame's samples; the coarse scales cost 1/4^s of the first, where the à-trous scales cost
//! as much as it. Measured in docs/experiments.md ("Filtering at reduced resolution").

use crate::kernels::team;
use candle_core::{DType, Result, Tensor};

use super::{fast_exp, fast_ln_1p, ModelConfig, Pyramid, Transform};

/// Largest kernel size (taps per side): 15² = 225 logits per pixel, 14× the direct head's
/// share of a width-16 network's work.
pub const MAX_KERNEL_SIZE: usize = 15;
/// Largest spacing between taps.
pub const MAX_KERNEL_DILATION: usize = 4;
/// Most scales: the frame itself and three levels of its à-trous pyramid (taps 8·dilation
/// apart at the last).
pub const MAX_KERNEL_SCALES: usize = 4;

/// The offsets (dy, dx) of the taps, row-major: tap `j` is row `j / k`, column `j % k`.
pub fn taps(k: usize, dilation: usize) -> Vec<(isize, isize)> {
    let r = (k / 2) as isize;
    let d = dilation as isize;
    (0..k * k)
        .map(|j| (((j / k) as isize - r) * d, ((j % k) as isize - r) * d))
        .collect()
}

/// Every tap of every scale, in logit order: `(scale, dy, dx)`, scale `s` spaced
/// `dilation · 2^s` apart on source `s` (0 = the frame, `s` = its pyramid level `s`).
pub fn all_taps(k: usize, dilation: usize, scales: usize) -> Vec<(usize, isize, isize)> {
    (0..scales)
        .flat_map(|s| {
            taps(k, dilation << s)
                .into_iter()
                .map(move |(dy, dx)| (s, dy, dx))
        })
        .collect()
}

/// Logits per pixel the last convolution emits: `scales · k²`, plus one blend logit per scale
/// for the pooled pyramid.
pub fn logits_per_pixel(cfg: &ModelConfig) -> usize {
    let kk = cfg.kernel_scales * cfg.kernel_size * cfg.kernel_size;
    match cfg.kernel_pyramid {
        Pyramid::Atrous => kk,
        Pyramid::Pooled => kk + cfg.kernel_scales,
    }
}

/// Multiply-accumulates of the head's weighted sums per output pixel: 3 channels × the taps of
/// every scale, a scale filtered at 1/2^s resolution counting 1/4^s (and, pooled, 3 × S for
/// the blend). Softmax, exp, log, the pyramid's tents / pools and the upsampling are not
/// counted. The albedo detail (`model::detail`) filters 3 more channels with the same
/// weights.
pub fn macs_per_pixel(cfg: &ModelConfig) -> f64 {
    let kk = (cfg.kernel_size * cfg.kernel_size) as f64;
    let ch = if cfg.albedo_detail { 6.0 } else { 3.0 };
    match cfg.kernel_pyramid {
        Pyramid::Atrous => ch * kk * cfg.kernel_scales as f64,
        Pyramid::Pooled => (0..cfg.kernel_scales)
            .map(|s| ch * kk / 4f64.powi(s as i32) + ch)
            .sum(),
    }
}

/// Padding on each side that scale `scale` of the kernel needs: `(k / 2) · dilation · 2^scale`
/// (à-trous; pooled, every scale's taps are `dilation` apart at its own resolution).
pub fn reach_of(cfg: &ModelConfig, scale: usize) -> usize {
    match cfg.kernel_pyramid {
        Pyramid::Atrous => cfg.kernel_size / 2 * (cfg.kernel_dilation << scale),
        Pyramid::Pooled => cfg.kernel_size / 2 * cfg.kernel_dilation,
    }
}

/// Padding on each side that the whole kernel needs (its coarsest scale's).
pub fn reach(cfg: &ModelConfig) -> usize {
    reach_of(cfg, cfg.kernel_scales - 1)
}

/// Pixels between the tent's taps that make source `scale` from source `scale − 1`.
pub fn tent_step(scale: usize) -> usize {
    1 << (scale - 1)
}

/// The separable 1-2-1 tent of one `h × w` plane with its taps `step` px apart, edge pixels
/// repeated: one level of the coarse scales' à-trous pyramid.
pub fn tent(src: &[f32], h: usize, w: usize, step: usize) -> Vec<f32> {
    let mut rows = vec![0.0f32; h * w];
    for y in 0..h {
        let r = &src[y * w..(y + 1) * w];
        for x in 0..w {
            let (l, rr) = (r[x.saturating_sub(step)], r[(x + step).min(w - 1)]);
            rows[y * w + x] = 0.25 * l + 0.5 * r[x] + 0.25 * rr;
        }
    }
    let mut out = vec![0.0f32; h * w];
    for y in 0..h {
        let (u, d) = (y.saturating_sub(step), (y + step).min(h - 1));
        for x in 0..w {
            out[y * w + x] =
                0.25 * rows[u * w + x] + 0.5 * rows[y * w + x] + 0.25 * rows[d * w + x];
        }
    }
    out
}

/// Whether the rgb input is log-transformed (and the average is taken after `exp − 1`).
pub fn log_space(t: Transform) -> bool {
    matches!(t, Transform::Log1p | Transform::Demod)
}

/// A transformed tensor in linear radiance: `e^y − 1` when `log`, else `y` (what the steps
/// after the head, `model::recurrent` and `model::detail`, compute in).
pub fn linear_tensor(y: &Tensor, log: bool) -> Result<Tensor> {
    if log {
        y.exp()?.affine(1.0, -1.0)
    } else {
        Ok(y.clone())
    }
}

/// The inverse of [`linear_tensor`] for an output: `ln(1 + max(o, 0))` when `log`, else `o`.
pub fn transformed_tensor(o: Tensor, log: bool) -> Result<Tensor> {
    if log {
        o.relu()?.affine(1.0, 1.0)?.log()
    } else {
        Ok(o)
    }
}

/// Sizes of one application: `n` images of `h × w`, `k × k` taps `dilation` apart.
#[derive(Debug, Clone, Copy)]
pub struct Geom {
    pub n: usize,
    pub h: usize,
    pub w: usize,
    pub k: usize,
    pub dilation: usize,
    /// Sets of taps (see [`all_taps`]); the sources hold one rgb image per scale.
    pub scales: usize,
    pub log: bool,
    /// Scale `s` filtered at `h / 2^s × w / 2^s` ([`Pyramid::Pooled`]).
    pub pooled: bool,
}

impl Geom {
    pub fn of(cfg: &ModelConfig, n: usize, h: usize, w: usize) -> Geom {
        Geom {
            n,
            h,
            w,
            k: cfg.kernel_size,
            dilation: cfg.kernel_dilation,
            scales: cfg.kernel_scales,
            log: log_space(cfg.transform),
            pooled: cfg.kernel_pyramid == Pyramid::Pooled,
        }
    }
    /// Logits per pixel: `scales · k²` (pooled: `+ scales` blend logits).
    fn kk(&self) -> usize {
        self.scales * self.k * self.k + if self.pooled { self.scales } else { 0 }
    }
    /// Pixels of scale `s`'s image: `h · w`, pooled `(h >> s) · (w >> s)`.
    fn level_hw(&self, s: usize) -> usize {
        if self.pooled {
            (self.h >> s) * (self.w >> s)
        } else {
            self.hw()
        }
    }
    /// Where scale `s`'s 3 planes start in one image's sources (times 3: its weights' k²
    /// planes start at `k² / 3` of it).
    fn level_start(&self, s: usize) -> usize {
        (0..s).map(|t| self.level_hw(t)).sum()
    }
    /// Values of one image's sources: `3 · Σ_s level_hw(s)`.
    fn src_len(&self) -> usize {
        3 * self.level_start(self.scales)
    }
    /// Softmax weights of one image: `k² · Σ_s level_hw(s)` (pooled: `+ scales · h · w` for
    /// the blend).
    fn weights_len(&self) -> usize {
        self.k * self.k * self.level_start(self.scales)
            + if self.pooled {
                self.scales * self.hw()
            } else {
                0
            }
    }
    fn hw(&self) -> usize {
        self.h * self.w
    }
}

/// The head's sources, `[n, 3 · scales, h, w]`: the noisy frame in linear radiance (the 3 rgb
/// channels, from `rgb0`, of the network input `x`, `[n, c, h, w]`, with the log undone when
/// `log`), then for each further scale the next level of its [`tent`] pyramid.
pub fn linear_rgb(x: &[f32], c: usize, rgb0: usize, g: &Geom) -> Vec<f32> {
    let hw = g.hw();
    assert_eq!(x.len(), g.n * c * hw, "kernel head: input length");
    assert!(rgb0 + 3 <= c, "kernel head: rgb channels");
    let mut lin = Vec::with_capacity(g.n * g.src_len());
    for i in 0..g.n {
        let src = &x[(i * c + rgb0) * hw..(i * c + rgb0 + 3) * hw];
        let start = lin.len();
        if g.log {
            lin.extend(src.iter().map(|&r| fast_exp(r) - 1.0));
        } else {
            lin.extend_from_slice(src);
        }
        for s in 1..g.scales {
            for ch in 0..3 {
                if g.pooled {
                    let (ph, pw) = (g.h >> (s - 1), g.w >> (s - 1));
                    let prev = start + 3 * g.level_start(s - 1) + ch * ph * pw;
                    let pooled = pool2(&lin[prev..prev + ph * pw], ph, pw);
                    lin.extend(pooled);
                } else {
                    let prev = start + ((s - 1) * 3 + ch) * hw;
                    let blurred = tent(&lin[prev..prev + hw], g.h, g.w, tent_step(s));
                    lin.extend(blurred);
                }
            }
        }
    }
    lin
}

/// The 2×2 average of one `h × w` plane (`h`, `w` even): `h/2 × w/2`.
#[inline(always)]
pub fn pool2(src: &[f32], h: usize, w: usize) -> Vec<f32> {
    let (oh, ow) = (h / 2, w / 2);
    let mut out = Vec::with_capacity(oh * ow);
    for y in 0..oh {
        let (a, b) = (
            &src[2 * y * w..(2 * y + 1) * w],
            &src[(2 * y + 1) * w..(2 * y + 2) * w],
        );
        let pairs = a.chunks_exact(2).zip(b.chunks_exact(2));
        out.extend(pairs.map(|(p, q)| 0.25 * (p[0] + p[1] + q[0] + q[1])));
    }
    out
}

/// The adjoint of [`pool2`]: each `h/2 × w/2` gradient spread over its 2×2 block, a quarter each.
fn pool2_adjoint(d: &[f32], h: usize, w: usize) -> Vec<f32> {
    let ow = w / 2;
    let mut out = vec![0.0f32; h * w];
    for y in 0..h {
        for x in 0..w {
            out[y * w + x] = 0.25 * d[(y / 2) * ow + x / 2];
        }
    }
    out
}

/// One bilinear doubling of an `h × w` plane to `2h × 2w`, pixel centres aligned (ONNX
/// `Resize`, mode `linear`, `half_pixel`): output `2i` is `¾ x[i] + ¼ x[i − 1]`, `2i + 1` is
/// `¾ x[i] + ¼ x[i + 1]` on each axis, edge pixels repeated.
#[inline(always)]
pub fn up2(src: &[f32], h: usize, w: usize) -> Vec<f32> {
    let w2 = 2 * w;
    let mut rows = vec![0.0f32; h * w2];
    // each row: the neighbours as shifted slices (edge repeated), so the loops vectorise
    let mut left = vec![0.0f32; w];
    let mut right = vec![0.0f32; w];
    for y in 0..h {
        let r = &src[y * w..(y + 1) * w];
        left[0] = r[0];
        left[1..].copy_from_slice(&r[..w - 1]);
        right[..w - 1].copy_from_slice(&r[1..]);
        right[w - 1] = r[w - 1];
        let row = &mut rows[y * w2..(y + 1) * w2];
        let mut x0 = 0;
        while x0 + 8 <= w {
            let (c, l, rr): (&[f32; 8], &[f32; 8], &[f32; 8]) = (
                r[x0..x0 + 8].try_into().unwrap(),
                left[x0..x0 + 8].try_into().unwrap(),
                right[x0..x0 + 8].try_into().unwrap(),
            );
            let o: &mut [f32; 16] = (&mut row[2 * x0..2 * x0 + 16]).try_into().unwrap();
            for i in 0..8 {
                o[2 * i] = 0.75 * c[i] + 0.25 * l[i];
                o[2 * i + 1] = 0.75 * c[i] + 0.25 * rr[i];
            }
            x0 += 8;
        }
        for x in x0..w {
            row[2 * x] = 0.75 * r[x] + 0.25 * left[x];
            row[2 * x + 1] = 0.75 * r[x] + 0.25 * right[x];
        }
    }
    let mut out = vec![0.0f32; 4 * h * w];
    for y in 0..h {
        let (u, d) = (y.saturating_sub(1), (y + 1).min(h - 1));
        let c = &rows[y * w2..(y + 1) * w2];
        let (up, dn) = (&rows[u * w2..(u + 1) * w2], &rows[d * w2..(d + 1) * w2]);
        let (top, bottom) = out[2 * y * w2..(2 * y + 2) * w2].split_at_mut(w2);
        for ((t, &cv), &uv) in top.iter_mut().zip(c).zip(up) {
            *t = 0.75 * cv + 0.25 * uv;
        }
        for ((b, &cv), &dv) in bottom.iter_mut().zip(c).zip(dn) {
            *b = 0.75 * cv + 0.25 * dv;
        }
    }
    out
}

/// The adjoint of [`up2`]: a `2h × 2w` gradient back to `h × w`.
fn up2_adjoint(d: &[f32], h: usize, w: usize) -> Vec<f32> {
    let w2 = 2 * w;
    let mut rows = vec![0.0f32; h * w2];
    for y in 0..h {
        let (u, dn) = (y.saturating_sub(1), (y + 1).min(h - 1));
        for x in 0..w2 {
            let (a, b) = (d[2 * y * w2 + x], d[(2 * y + 1) * w2 + x]);
            rows[y * w2 + x] += 0.75 * (a + b);
            rows[u * w2 + x] += 0.25 * a;
            rows[dn * w2 + x] += 0.25 * b;
        }
    }
    let mut out = vec![0.0f32; h * w];
    for y in 0..h {
        let r = &rows[y * w2..(y + 1) * w2];
        for x in 0..w {
            let (a, b) = (r[2 * x], r[2 * x + 1]);
            out[y * w + x] += 0.75 * (a + b);
            out[y * w + x.saturating_sub(1)] += 0.25 * a;
            out[y * w + (x + 1).min(w - 1)] += 0.25 * b;
        }
    }
    out
}

/// What [`backward`] needs of a forward pass.
pub struct Fwd {
    /// The head's output, `[n, 3, h, w]`, in the transformed space.
    pub out: Vec<f32>,
    /// Softmax weights, `[n, k², h, w]`.
    pub weights: Vec<f32>,
    /// The weighted sums in linear radiance, `[n, 3, h, w]`.
    pub sums: Vec<f32>,
    /// Pooled pyramid: each scale's filtered image upsampled to full resolution, `[n, scales,
    /// 3, h, w]` (empty for the à-trous one).
    pub ups: Vec<f32>,
}

/// `acc[x] += wt[x] · src[clamp(x + dx)]` over one row of width `w`: the interior as a
/// contiguous (vectorised) zip, the clamped ends separately.
#[inline(always)]
fn shifted_fma(acc: &mut [f32], wt: &[f32], src: &[f32], dx: isize) {
    let w = acc.len() as isize;
    let lo = (-dx).clamp(0, w) as usize;
    let hi = (w - dx).clamp(0, w) as usize;
    let lo = lo.min(hi);
    let at = |x: usize| (x as isize + dx).clamp(0, w - 1) as usize;
    for x in (0..lo).chain(hi..acc.len()) {
        acc[x] += wt[x] * src[at(x)];
    }
    let s = (lo as isize + dx) as usize;
    for ((a, &b), &v) in acc[lo..hi]
        .iter_mut()
        .zip(&wt[lo..hi])
        .zip(&src[s..s + (hi - lo)])
    {
        *a += b * v;
    }
}

/// Softmax over the `kk` planes of one image's logits (`[kk, hw]`), written to `wts`.
#[inline(always)]
pub(super) fn softmax_planes(logits: &[f32], wts: &mut [f32], kk: usize, hw: usize) {
    let mut m = logits[..hw].to_vec();
    for j in 1..kk {
        for (a, &b) in m.iter_mut().zip(&logits[j * hw..(j + 1) * hw]) {
            *a = a.max(b);
        }
    }
    let mut sum = vec![0.0f32; hw];
    for j in 0..kk {
        let (l, o) = (
            &logits[j * hw..(j + 1) * hw],
            &mut wts[j * hw..(j + 1) * hw],
        );
        for ((o, &lv), (&mv, s)) in o.iter_mut().zip(l).zip(m.iter().zip(sum.iter_mut())) {
            let e = fast_exp(lv - mv);
            *o = e;
            *s += e;
        }
    }
    for s in &mut sum {
        *s = 1.0 / *s;
    }
    for j in 0..kk {
        for (o, &r) in wts[j * hw..(j + 1) * hw].iter_mut().zip(&sum) {
            *o *= r;
        }
    }
}

/// The head on plain buffers: `logits` `[n, k², h, w]`, `lin` from [`linear_rgb`].
pub fn forward(logits: &[f32], lin: &[f32], g: &Geom) -> Fwd {
    if g.pooled {
        return forward_pooled(logits, lin, g);
    }
    let (kk, hw, w) = (g.kk(), g.hw(), g.w);
    assert_eq!(logits.len(), g.n * kk * hw, "kernel head: logits length");
    assert_eq!(lin.len(), g.n * g.src_len(), "kernel head: rgb length");
    let taps = all_taps(g.k, g.dilation, g.scales);
    let mut weights = vec![0.0f32; g.n * kk * hw];
    let mut sums = vec![0.0f32; g.n * 3 * hw];
    let mut images: Vec<_> = weights
        .chunks_mut(kk * hw)
        .zip(sums.chunks_mut(3 * hw))
        .collect();
    team::for_each_mut(&mut images, |i, (wts, s)| {
        softmax_planes(&logits[i * kk * hw..(i + 1) * kk * hw], wts, kk, hw);
        let img = &lin[i * g.src_len()..(i + 1) * g.src_len()];
        for (j, &(sc, dy, dx)) in taps.iter().enumerate() {
            for y in 0..g.h {
                let sy = (y as isize + dy).clamp(0, g.h as isize - 1) as usize;
                let wrow = &wts[j * hw + y * w..j * hw + (y + 1) * w];
                for c in 0..3 {
                    let p = (sc * 3 + c) * hw;
                    let src = &img[p + sy * w..p + (sy + 1) * w];
                    shifted_fma(&mut s[c * hw + y * w..c * hw + (y + 1) * w], wrow, src, dx);
                }
            }
        }
    });
    Fwd {
        out: out_of(&sums, g.log),
        weights,
        sums,
        ups: vec![],
    }
}

/// The output `[3, h, w]` from the linear sums (`ln(1 + s)` when `log`).
fn out_of(sums: &[f32], log: bool) -> Vec<f32> {
    if log {
        sums.iter().map(|&v| fast_ln_1p(v)).collect()
    } else {
        sums.to_vec()
    }
}

/// `logits` `[planes, h, w]` average-pooled by 2^`times`: `[planes, h >> times, w >> times]`.
fn pool_planes(logits: &[f32], planes: usize, h: usize, w: usize, times: usize) -> Vec<f32> {
    let mut l = logits.to_vec();
    for t in 0..times {
        let (ph, pw) = (h >> t, w >> t);
        l = (0..planes)
            .flat_map(|j| pool2(&l[j * ph * pw..(j + 1) * ph * pw], ph, pw))
            .collect();
    }
    l
}

/// [`filter_level`]'s sums over the taps for the pixels `x0..` of one row, `L` at a time in
/// registers, while `L` of them are left; returns the first pixel not done.
#[inline(always)]
fn tap_block<'a, const L: usize>(
    row: &mut [f32],
    mut x0: usize,
    offsets: &[usize],
    wrow: impl Fn(usize) -> &'a [f32],
    srow: impl Fn(usize) -> &'a [f32],
) -> usize {
    while x0 + L <= row.len() {
        let mut acc = [0.0f32; L];
        for (j, &off) in offsets.iter().enumerate() {
            let wr: &[f32; L] = wrow(j)[x0..x0 + L].try_into().expect("L values");
            let sr: &[f32; L] = srow(off)[x0..x0 + L].try_into().expect("L values");
            for i in 0..L {
                acc[i] += wr[i] * sr[i];
            }
        }
        row[x0..x0 + L].copy_from_slice(&acc);
        x0 += L;
    }
    x0
}

/// One level of the pooled pyramid filtered: `ch` planes of `h × w` (`src`), each pixel the
/// sum over the taps `(dy, dx)` of its softmax weight (`wt`, one `h × w` plane per tap) times
/// the source `(dy, dx)` away, edge pixels repeated.
#[inline(always)]
pub(super) fn filter_level(
    wt: &[f32],
    src: &[f32],
    ch: usize,
    h: usize,
    w: usize,
    taps: &[(isize, isize)],
) -> Vec<f32> {
    let lhw = h * w;
    // each plane edge-padded by the taps' reach, so that every tap's row is a plain slice
    let r = taps
        .iter()
        .map(|&(dy, dx)| dy.unsigned_abs().max(dx.unsigned_abs()))
        .max()
        .unwrap_or(0);
    let (ph, pw) = (h + 2 * r, w + 2 * r);
    let mut padded = vec![0.0f32; ch * ph * pw];
    for c in 0..ch {
        for py in 0..ph {
            let sy = py.saturating_sub(r).min(h - 1);
            let srow = &src[c * lhw + sy * w..c * lhw + (sy + 1) * w];
            let prow = &mut padded[(c * ph + py) * pw..(c * ph + py + 1) * pw];
            prow[..r].fill(srow[0]);
            prow[r..r + w].copy_from_slice(srow);
            prow[r + w..].fill(srow[w - 1]);
        }
    }
    let offsets: Vec<usize> = taps
        .iter()
        .map(|&(dy, dx)| (r as isize + dy) as usize * pw + (r as isize + dx) as usize)
        .collect();
    // the sum over the taps in registers, 32 (then 8) pixels of a row at a time (taps in
    // order, so the numbers are those of one pass per tap)
    let mut f = vec![0.0f32; ch * lhw];
    for c in 0..ch {
        for y in 0..h {
            let base = (c * ph + y) * pw;
            let row = &mut f[c * lhw + y * w..c * lhw + (y + 1) * w];
            let wrow = |j: usize| &wt[j * lhw + y * w..j * lhw + (y + 1) * w];
            let srow = |off: usize| &padded[base + off..base + off + w];
            let mut x0 = tap_block::<32>(row, 0, &offsets, wrow, srow);
            x0 = tap_block::<8>(row, x0, &offsets, wrow, srow);
            for x in x0..w {
                let mut acc = 0.0f32;
                for (j, &off) in offsets.iter().enumerate() {
                    acc += wt[j * lhw + y * w + x] * padded[base + off + x];
                }
                row[x] = acc;
            }
        }
    }
    f
}

/// [`forward`] of the pooled pyramid: per scale the logits pooled to its resolution, their
/// softmax, the weighted sum of its level's taps, upsampled back; then the blend.
fn forward_pooled(logits: &[f32], lin: &[f32], g: &Geom) -> Fwd {
    let (kk, hw, k2, ns) = (g.kk(), g.hw(), g.k * g.k, g.scales);
    assert_eq!(logits.len(), g.n * kk * hw, "kernel head: logits length");
    assert_eq!(lin.len(), g.n * g.src_len(), "kernel head: rgb length");
    let taps = taps(g.k, g.dilation);
    let mut weights = vec![0.0f32; g.n * g.weights_len()];
    let mut sums = vec![0.0f32; g.n * 3 * hw];
    let mut ups = vec![0.0f32; g.n * ns * 3 * hw];
    let mut images: Vec<_> = weights
        .chunks_mut(g.weights_len())
        .zip(sums.chunks_mut(3 * hw))
        .zip(ups.chunks_mut(ns * 3 * hw))
        .collect();
    team::for_each_mut(&mut images, |i, ((wts, sum), up)| {
        let lg = &logits[i * kk * hw..(i + 1) * kk * hw];
        let img = &lin[i * g.src_len()..(i + 1) * g.src_len()];
        for sc in 0..ns {
            let (h, w) = (g.h >> sc, g.w >> sc);
            let lhw = h * w;
            let l = pool_planes(&lg[sc * k2 * hw..(sc + 1) * k2 * hw], k2, g.h, g.w, sc);
            let wt = &mut wts[k2 * g.level_start(sc)..k2 * (g.level_start(sc) + lhw)];
            softmax_planes(&l, wt, k2, lhw);
            let src = &img[3 * g.level_start(sc)..3 * (g.level_start(sc) + lhw)];
            let f = filter_level(wt, src, 3, h, w, &taps);
            for c in 0..3 {
                let mut p = f[c * lhw..(c + 1) * lhw].to_vec();
                for t in (1..=sc).rev() {
                    p = up2(&p, g.h >> t, g.w >> t);
                }
                up[(sc * 3 + c) * hw..(sc * 3 + c + 1) * hw].copy_from_slice(&p);
            }
        }
        let bo = k2 * g.level_start(ns);
        let beta = &mut wts[bo..bo + ns * hw];
        softmax_planes(&lg[ns * k2 * hw..(ns * k2 + ns) * hw], beta, ns, hw);
        for sc in 0..ns {
            let b = &beta[sc * hw..(sc + 1) * hw];
            for c in 0..3 {
                let u = &up[(sc * 3 + c) * hw..(sc * 3 + c + 1) * hw];
                for ((o, &bv), &uv) in sum[c * hw..(c + 1) * hw].iter_mut().zip(b).zip(u) {
                    *o += bv * uv;
                }
            }
        }
    });
    Fwd {
        out: out_of(&sums, g.log),
        weights,
        sums,
        ups,
    }
}

/// The softmax's backward in place over `planes` planes of `hw`: `d_j ← w_j · (d_j − Σ_i w_i d_i)`.
fn softmax_backward(d: &mut [f32], wts: &[f32], planes: usize, hw: usize) {
    let mut dot = vec![0.0f32; hw];
    for j in 0..planes {
        for ((a, &wv), &dv) in dot
            .iter_mut()
            .zip(&wts[j * hw..(j + 1) * hw])
            .zip(&d[j * hw..(j + 1) * hw])
        {
            *a += wv * dv;
        }
    }
    for j in 0..planes {
        for ((dv, &wv), &t) in d[j * hw..(j + 1) * hw]
            .iter_mut()
            .zip(&wts[j * hw..(j + 1) * hw])
            .zip(&dot)
        {
            *dv = wv * (*dv - t);
        }
    }
}

/// d loss / d s from the output's gradient: through `ln(1 + s)` when `log`.
fn dsums(dout: &[f32], sums: &[f32], log: bool) -> Vec<f32> {
    if log {
        dout.iter()
            .zip(sums)
            .map(|(&d, &s)| d / (1.0 + s))
            .collect()
    } else {
        dout.to_vec()
    }
}

/// [`backward`] of the pooled pyramid.
fn backward_pooled(dout: &[f32], lin: &[f32], fwd: &Fwd, g: &Geom) -> Vec<f32> {
    let (kk, hw, k2, ns) = (g.kk(), g.hw(), g.k * g.k, g.scales);
    assert_eq!(
        dout.len(),
        g.n * 3 * hw,
        "kernel head: output gradient length"
    );
    assert_eq!(lin.len(), g.n * g.src_len(), "kernel head: rgb length");
    assert_eq!(
        fwd.weights.len(),
        g.n * g.weights_len(),
        "kernel head: weights length"
    );
    assert_eq!(
        fwd.ups.len(),
        g.n * ns * 3 * hw,
        "kernel head: upsampled length"
    );
    let taps = taps(g.k, g.dilation);
    let mut dlogits = vec![0.0f32; g.n * kk * hw];
    let mut images: Vec<_> = dlogits.chunks_mut(kk * hw).collect();
    team::for_each_mut(&mut images, |i, dl| {
        let r3 = i * 3 * hw..(i + 1) * 3 * hw;
        let ds = dsums(&dout[r3.clone()], &fwd.sums[r3], g.log);
        let img = &lin[i * g.src_len()..(i + 1) * g.src_len()];
        let wts = &fwd.weights[i * g.weights_len()..(i + 1) * g.weights_len()];
        let up = &fwd.ups[i * ns * 3 * hw..(i + 1) * ns * 3 * hw];
        let bo = k2 * g.level_start(ns);
        let beta = &wts[bo..bo + ns * hw];
        // the blend: d β_s = Σ_c ds_c · up_s,c
        let db = &mut dl[ns * k2 * hw..(ns * k2 + ns) * hw];
        for sc in 0..ns {
            for c in 0..3 {
                let u = &up[(sc * 3 + c) * hw..(sc * 3 + c + 1) * hw];
                for ((d, &a), &b) in db[sc * hw..(sc + 1) * hw]
                    .iter_mut()
                    .zip(&ds[c * hw..(c + 1) * hw])
                    .zip(u)
                {
                    *d += a * b;
                }
            }
        }
        softmax_backward(db, beta, ns, hw);
        for sc in 0..ns {
            let (h, w) = (g.h >> sc, g.w >> sc);
            let lhw = h * w;
            // d filtered_s: β_s · ds, back through the doublings
            let mut df = Vec::with_capacity(3 * lhw);
            for c in 0..3 {
                let mut p: Vec<f32> = ds[c * hw..(c + 1) * hw]
                    .iter()
                    .zip(&beta[sc * hw..(sc + 1) * hw])
                    .map(|(&a, &b)| a * b)
                    .collect();
                for t in 1..=sc {
                    p = up2_adjoint(&p, g.h >> t, g.w >> t);
                }
                df.extend(p);
            }
            let src = &img[3 * g.level_start(sc)..3 * (g.level_start(sc) + lhw)];
            let wt = &wts[k2 * g.level_start(sc)..k2 * (g.level_start(sc) + lhw)];
            let mut dw = vec![0.0f32; k2 * lhw];
            for (j, &(dy, dx)) in taps.iter().enumerate() {
                for y in 0..h {
                    let sy = (y as isize + dy).clamp(0, h as isize - 1) as usize;
                    let row = &mut dw[j * lhw + y * w..j * lhw + (y + 1) * w];
                    for c in 0..3 {
                        let srow = &src[c * lhw + sy * w..c * lhw + (sy + 1) * w];
                        shifted_fma(row, &df[c * lhw + y * w..c * lhw + (y + 1) * w], srow, dx);
                    }
                }
            }
            softmax_backward(&mut dw, wt, k2, lhw);
            for t in (0..sc).rev() {
                let (ph, pw) = (g.h >> t, g.w >> t);
                let qhw = (ph / 2) * (pw / 2);
                dw = (0..k2)
                    .flat_map(|j| pool2_adjoint(&dw[j * qhw..(j + 1) * qhw], ph, pw))
                    .collect();
            }
            dl[sc * k2 * hw..(sc + 1) * k2 * hw].copy_from_slice(&dw);
        }
    });
    dlogits
}

/// The gradient of the logits from `dout`, the gradient of [`Fwd::out`] (the rgb input is
/// data: no gradient flows to it).
pub fn backward(dout: &[f32], lin: &[f32], fwd: &Fwd, g: &Geom) -> Vec<f32> {
    if g.pooled {
        return backward_pooled(dout, lin, fwd, g);
    }
    let (kk, hw, w) = (g.kk(), g.hw(), g.w);
    assert_eq!(
        dout.len(),
        g.n * 3 * hw,
        "kernel head: output gradient length"
    );
    assert_eq!(lin.len(), g.n * g.src_len(), "kernel head: rgb length");
    assert_eq!(
        fwd.weights.len(),
        g.n * kk * hw,
        "kernel head: weights length"
    );
    let taps = all_taps(g.k, g.dilation, g.scales);
    let mut dlogits = vec![0.0f32; g.n * kk * hw];
    let mut images: Vec<_> = dlogits.chunks_mut(kk * hw).collect();
    team::for_each_mut(&mut images, |i, dl| {
        let r3 = i * 3 * hw..(i + 1) * 3 * hw;
        // d loss / d s: through ln(1 + s) when the output is log-transformed
        let ds = dsums(&dout[r3.clone()], &fwd.sums[r3], g.log);
        let img = &lin[i * g.src_len()..(i + 1) * g.src_len()];
        // d loss / d w_j = Σ_c ds_c · src_c(shifted by tap j), into dl
        for (j, &(sc, dy, dx)) in taps.iter().enumerate() {
            for y in 0..g.h {
                let sy = (y as isize + dy).clamp(0, g.h as isize - 1) as usize;
                let row = &mut dl[j * hw + y * w..j * hw + (y + 1) * w];
                for c in 0..3 {
                    let p = (sc * 3 + c) * hw;
                    let src = &img[p + sy * w..p + (sy + 1) * w];
                    shifted_fma(row, &ds[c * hw + y * w..c * hw + (y + 1) * w], src, dx);
                }
            }
        }
        softmax_backward(dl, &fwd.weights[i * kk * hw..(i + 1) * kk * hw], kk, hw);
    });
    dlogits
}

fn rgb0(cfg: &ModelConfig) -> Result<usize> {
    cfg.radiance_channels()
        .first()
        .copied()
        .ok_or_else(|| candle_core::Error::Msg(cfg.check_head().unwrap_err()))
}

/// The head on tensors: `logits` `[n, scales · k², h, w]`, `x` the network's (transformed) input →
/// `[n, 3, h, w]` transformed radiance. f32 on the CPU runs [`forward`]; anything else the
/// [`reference`] (f16 in f32: the exp of demodulated radiance nears float16's range).
pub fn apply(cfg: &ModelConfig, logits: &Tensor, x: &Tensor) -> Result<Tensor> {
    if logits.dtype() != DType::F32 || !logits.device().is_cpu() {
        let dt = logits.dtype();
        return reference(cfg, &logits.to_dtype(DType::F32)?, &x.to_dtype(DType::F32)?)?
            .to_dtype(dt);
    }
    let (n, c, h, w) = x.dims4()?;
    let g = Geom::of(cfg, n, h, w);
    let lin = linear_rgb(&x.flatten_all()?.to_vec1::<f32>()?, c, rgb0(cfg)?, &g);
    let l = logits.flatten_all()?.to_vec1::<f32>()?;
    if l.len() != n * g.kk() * h * w {
        candle_core::bail!(
            "kernel head: logits {:?} for input {:?}",
            logits.dims(),
            x.dims()
        );
    }
    let f = forward(&l, &lin, &g);
    Tensor::from_vec(f.out, (n, 3, h, w), x.device())
}

/// The head's weighted sums of a linear 3-channel image `lin` (`[n, 3, h, w]`, no transform
/// in or out) with the softmax of `logits`: what the albedo detail filters the albedo with
/// (`model::detail`). f32 on the CPU runs [`forward`], anything else [`reference_linear`].
pub fn apply_linear(cfg: &ModelConfig, logits: &Tensor, lin: &Tensor) -> Result<Tensor> {
    if logits.dtype() != DType::F32 || !logits.device().is_cpu() {
        let dt = logits.dtype();
        return reference_linear(
            cfg,
            &logits.to_dtype(DType::F32)?,
            &lin.to_dtype(DType::F32)?,
        )?
        .to_dtype(dt);
    }
    let (n, c, h, w) = lin.dims4()?;
    let g = Geom {
        log: false,
        ..Geom::of(cfg, n, h, w)
    };
    let src = linear_rgb(&lin.flatten_all()?.to_vec1::<f32>()?, c, 0, &g);
    let f = forward(&logits.flatten_all()?.to_vec1::<f32>()?, &src, &g);
    Tensor::from_vec(f.out, (n, 3, h, w), lin.device())
}

/// [`apply_linear`] with candle's ops (differentiable; the pooled pyramid).
pub fn reference_linear(cfg: &ModelConfig, logits: &Tensor, lin: &Tensor) -> Result<Tensor> {
    if cfg.kernel_pyramid != Pyramid::Pooled {
        candle_core::bail!("kernel head: the linear form is the pooled pyramid's");
    }
    reference_pooled(cfg, logits, lin.clone())
}

/// The tent of [`tent`] with candle's ops, on `[n, c, h, w]`, taps `step` px apart.
fn tent_reference(t: &Tensor, step: usize) -> Result<Tensor> {
    let (_, _, h, w) = t.dims4()?;
    let p = t.pad_with_same(3, step, step)?;
    let rows = ((p.narrow(3, 0, w)? * 0.25)? + (p.narrow(3, step, w)? * 0.5)?)?;
    let rows = (rows + (p.narrow(3, 2 * step, w)? * 0.25)?)?;
    let p = rows.pad_with_same(2, step, step)?;
    let out = ((p.narrow(2, 0, h)? * 0.25)? + (p.narrow(2, step, h)? * 0.5)?)?;
    out + (p.narrow(2, 2 * step, h)? * 0.25)?
}

/// The head with candle's ops (differentiable): pad the linear rgb (and for more scales its
/// tent pyramid) by repeating its edges, then sum the shifted copies weighted by the
/// softmax of the logits.
pub fn reference(cfg: &ModelConfig, logits: &Tensor, x: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    let r = x.narrow(1, rgb0(cfg)?, 3)?;
    let log = log_space(cfg.transform);
    let lin = if log { r.exp()?.affine(1.0, -1.0)? } else { r };
    if cfg.kernel_pyramid == Pyramid::Pooled {
        let s = reference_pooled(cfg, logits, lin)?;
        return if log {
            s.affine(1.0, 1.0)?.log()
        } else {
            Ok(s)
        };
    }
    let p = reach(cfg);
    let mut sources = vec![lin];
    for s in 1..cfg.kernel_scales {
        let blurred = tent_reference(&sources[s - 1], tent_step(s))?;
        sources.push(blurred);
    }
    let padded = sources
        .iter()
        .map(|t| t.pad_with_same(2, p, p)?.pad_with_same(3, p, p))
        .collect::<Result<Vec<_>>>()?;
    let wts = candle_nn::ops::softmax(logits, 1)?;
    let mut s: Option<Tensor> = None;
    for (j, (sc, dy, dx)) in all_taps(cfg.kernel_size, cfg.kernel_dilation, cfg.kernel_scales)
        .into_iter()
        .enumerate()
    {
        let shifted = padded[sc]
            .narrow(2, (p as isize + dy) as usize, h)?
            .narrow(3, (p as isize + dx) as usize, w)?;
        let term = shifted.broadcast_mul(&wts.narrow(1, j, 1)?)?;
        s = Some(match s {
            None => term,
            Some(a) => (a + term)?,
        });
    }
    let s = s.expect("at least one tap");
    if log {
        s.affine(1.0, 1.0)?.log()
    } else {
        Ok(s)
    }
}

/// [`up2`] with candle's ops on `[n, c, h, w]`: a matmul by the doubling's matrix on each axis.
fn up2_reference(t: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = t.dims4()?;
    // m[o][i]: weight of input i in output o of a length-n doubling
    let matrix = |n: usize| -> Vec<f32> {
        let mut m = vec![0.0f32; 2 * n * n];
        for i in 0..n {
            m[2 * i * n + i] += 0.75;
            m[2 * i * n + i.saturating_sub(1)] += 0.25;
            m[(2 * i + 1) * n + i] += 0.75;
            m[(2 * i + 1) * n + (i + 1).min(n - 1)] += 0.25;
        }
        m
    };
    let mw = Tensor::from_vec(matrix(w), (2 * w, w), t.device())?
        .to_dtype(t.dtype())?
        .t()?;
    let mh = Tensor::from_vec(matrix(h), (2 * h, h), t.device())?.to_dtype(t.dtype())?;
    mh.broadcast_matmul(&t.broadcast_matmul(&mw)?)
}

/// [`reference`] of the pooled pyramid, from the linear frame `lin`: the sum in linear radiance.
fn reference_pooled(cfg: &ModelConfig, logits: &Tensor, lin: Tensor) -> Result<Tensor> {
    let (_, _, h, w) = lin.dims4()?;
    let (k2, ns) = (cfg.kernel_size * cfg.kernel_size, cfg.kernel_scales);
    let p = reach_of(cfg, 0);
    let blend = candle_nn::ops::softmax(&logits.narrow(1, ns * k2, ns)?, 1)?;
    let mut src = lin;
    let mut out: Option<Tensor> = None;
    for sc in 0..ns {
        let mut l = logits.narrow(1, sc * k2, k2)?;
        if sc > 0 {
            src = src.avg_pool2d(2)?;
            l = l.avg_pool2d(1 << sc)?;
        }
        let wts = candle_nn::ops::softmax(&l, 1)?;
        let padded = src.pad_with_same(2, p, p)?.pad_with_same(3, p, p)?;
        let (hs, ws) = (h >> sc, w >> sc);
        let mut f: Option<Tensor> = None;
        for (j, (dy, dx)) in taps(cfg.kernel_size, cfg.kernel_dilation)
            .into_iter()
            .enumerate()
        {
            let shifted = padded.narrow(2, (p as isize + dy) as usize, hs)?.narrow(
                3,
                (p as isize + dx) as usize,
                ws,
            )?;
            let term = shifted.broadcast_mul(&wts.narrow(1, j, 1)?)?;
            f = Some(match f {
                None => term,
                Some(a) => (a + term)?,
            });
        }
        let mut f = f.expect("at least one tap");
        for _ in 0..sc {
            f = up2_reference(&f)?;
        }
        let term = f.broadcast_mul(&blend.narrow(1, sc, 1)?)?;
        out = Some(match out {
            None => term,
            Some(a) => (a + term)?,
        });
    }
    Ok(out.expect("at least one scale"))
}
