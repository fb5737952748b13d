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

use candle_core::{DType, Result, Tensor};
use rayon::prelude::*;

use super::{fast_exp, fast_ln_1p, ModelConfig, Transform};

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

/// Padding on each side that scale `scale` of the kernel needs: `(k / 2) · dilation · 2^scale`.
pub fn reach_of(cfg: &ModelConfig, scale: usize) -> usize {
    cfg.kernel_size / 2 * (cfg.kernel_dilation << scale)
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
        }
    }
    /// Logits per pixel: `scales · k²`.
    fn kk(&self) -> usize {
        self.scales * self.k * self.k
    }
    /// Values of one image's sources: `scales · 3 · h · w`.
    fn src_len(&self) -> usize {
        self.scales * 3 * self.hw()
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
                let prev = start + ((s - 1) * 3 + ch) * hw;
                let blurred = tent(&lin[prev..prev + hw], g.h, g.w, tent_step(s));
                lin.extend(blurred);
            }
        }
    }
    lin
}

/// What [`backward`] needs of a forward pass.
pub struct Fwd {
    /// The head's output, `[n, 3, h, w]`, in the transformed space.
    pub out: Vec<f32>,
    /// Softmax weights, `[n, k², h, w]`.
    pub weights: Vec<f32>,
    /// The weighted sums in linear radiance, `[n, 3, h, w]`.
    pub sums: Vec<f32>,
}

/// `acc[x] += wt[x] · src[clamp(x + dx)]` over one row of width `w`: the interior as a
/// contiguous (vectorised) zip, the clamped ends separately.
#[inline]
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
fn softmax_planes(logits: &[f32], wts: &mut [f32], kk: usize, hw: usize) {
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
        for p in 0..hw {
            let e = fast_exp(l[p] - m[p]);
            o[p] = e;
            sum[p] += e;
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
    let (kk, hw, w) = (g.kk(), g.hw(), g.w);
    assert_eq!(logits.len(), g.n * kk * hw, "kernel head: logits length");
    assert_eq!(lin.len(), g.n * g.src_len(), "kernel head: rgb length");
    let taps = all_taps(g.k, g.dilation, g.scales);
    let mut weights = vec![0.0f32; g.n * kk * hw];
    let mut sums = vec![0.0f32; g.n * 3 * hw];
    weights
        .par_chunks_mut(kk * hw)
        .zip(sums.par_chunks_mut(3 * hw))
        .with_max_len(crate::kernels::grain(g.n))
        .enumerate()
        .for_each(|(i, (wts, s))| {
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
    let out = if g.log {
        sums.iter().map(|&v| fast_ln_1p(v)).collect()
    } else {
        sums.clone()
    };
    Fwd { out, weights, sums }
}

/// The gradient of the logits from `dout`, the gradient of [`Fwd::out`] (the rgb input is
/// data: no gradient flows to it).
pub fn backward(dout: &[f32], lin: &[f32], fwd: &Fwd, g: &Geom) -> Vec<f32> {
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
    dlogits
        .par_chunks_mut(kk * hw)
        .with_max_len(crate::kernels::grain(g.n))
        .enumerate()
        .for_each(|(i, dl)| {
            let r3 = i * 3 * hw..(i + 1) * 3 * hw;
            // d loss / d s: through ln(1 + s) when the output is log-transformed
            let ds: Vec<f32> = if g.log {
                dout[r3.clone()]
                    .iter()
                    .zip(&fwd.sums[r3.clone()])
                    .map(|(&d, &s)| d / (1.0 + s))
                    .collect()
            } else {
                dout[r3.clone()].to_vec()
            };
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
            // softmax: dl_j = w_j · (dw_j − Σ_i w_i dw_i)
            let wts = &fwd.weights[i * kk * hw..(i + 1) * kk * hw];
            let mut dot = vec![0.0f32; hw];
            for j in 0..kk {
                for ((a, &wv), &d) in dot
                    .iter_mut()
                    .zip(&wts[j * hw..(j + 1) * hw])
                    .zip(&dl[j * hw..(j + 1) * hw])
                {
                    *a += wv * d;
                }
            }
            for j in 0..kk {
                for ((d, &wv), &t) in dl[j * hw..(j + 1) * hw]
                    .iter_mut()
                    .zip(&wts[j * hw..(j + 1) * hw])
                    .zip(&dot)
                {
                    *d = wv * (*d - t);
                }
            }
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
