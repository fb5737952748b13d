//! Losses: L1, HFEN (high-frequency error norm), L2 and 1 − SSIM.

use candle_core::{DType, Result, Tensor};

/// The scaled-integer 9×9 Laplacian-of-Gaussian kernel for σ = 1.4 (the classic table; its
/// entries sum to 0).
pub const LOG_9X9: [[f32; 9]; 9] = [
    [0., 1., 1., 2., 2., 2., 1., 1., 0.],
    [1., 2., 4., 5., 5., 5., 4., 2., 1.],
    [1., 4., 5., 3., 0., 3., 5., 4., 1.],
    [2., 5., 3., -12., -24., -12., 3., 5., 2.],
    [2., 5., 0., -24., -40., -24., 0., 5., 2.],
    [2., 5., 3., -12., -24., -12., 3., 5., 2.],
    [1., 4., 5., 3., 0., 3., 5., 4., 1.],
    [1., 2., 4., 5., 5., 5., 4., 2., 1.],
    [0., 1., 1., 2., 2., 2., 1., 1., 0.],
];

/// LoG filter applied to each channel separately (grouped convolution, zero padding 4).
pub fn log_filter(x: &Tensor) -> Result<Tensor> {
    let c = x.dim(1)?;
    let k: Vec<f32> = (0..c)
        .flat_map(|_| LOG_9X9.iter().flatten().copied())
        .collect();
    let k = Tensor::from_vec(k, (c, 1, 9, 9), x.device())?.to_dtype(x.dtype())?;
    x.conv2d(&k, 4, 1, 1, c)
}

/// Mean absolute error.
pub fn l1(out: &Tensor, target: &Tensor) -> Result<Tensor> {
    (out - target)?.abs()?.mean_all()
}

/// Mean squared error.
pub fn l2(out: &Tensor, target: &Tensor) -> Result<Tensor> {
    (out - target)?.sqr()?.mean_all()
}

/// HFEN = ‖LoG(out) − LoG(target)‖² / ‖LoG(target)‖² over the whole batch.
pub fn hfen(out: &Tensor, target: &Tensor) -> Result<Tensor> {
    let lt = log_filter(target)?;
    let num = (log_filter(out)? - &lt)?.sqr()?.sum_all()?;
    let den = (lt.sqr()?.sum_all()? + 1e-8)?;
    num.div(&den)
}

/// Separable 'valid' Gaussian filtering of `[n, c, h, w]` → `[n, c, h − 10, w − 10]`, as
/// shifted copies (no convolution: 22 scaled narrows, cheap for candle's autograd).
fn blur_valid(x: &Tensor) -> Result<Tensor> {
    let g = crate::metrics::gaussian_window();
    let (_, _, h, w) = x.dims4()?;
    let mut r = (x.narrow(3, 0, w - 10)? * g[0])?;
    for (k, &gk) in g.iter().enumerate().skip(1) {
        r = (r + (x.narrow(3, k, w - 10)? * gk)?)?;
    }
    let mut o = (r.narrow(2, 0, h - 10)? * g[0])?;
    for (k, &gk) in g.iter().enumerate().skip(1) {
        o = (o + (r.narrow(2, k, h - 10)? * gk)?)?;
    }
    Ok(o)
}

/// 1 − SSIM of the batch, with the window and constants of `metrics::ssim_srgb` (11×11
/// Gaussian σ = 1.5, K1 = 0.01, K2 = 0.03, 'valid' region, mean over pixels and channels),
/// taken on the values the loss sees (the transformed radiance: for `log1p`, ln(1 + x),
/// which like sRGB compresses highlights), not on clamped sRGB: no clamp to stop gradients.
pub fn dssim(out: &Tensor, target: &Tensor) -> Result<Tensor> {
    let (c1, c2) = crate::metrics::SSIM_C1_C2;
    let (mx, my) = (blur_valid(out)?, blur_valid(target)?);
    let (mxx, myy, mxy) = (mx.sqr()?, my.sqr()?, (&mx * &my)?);
    let vx = (blur_valid(&out.sqr()?)? - &mxx)?;
    let vy = (blur_valid(&target.sqr()?)? - &myy)?;
    let cov = (blur_valid(&(out * target)?)? - &mxy)?;
    let num = ((mxy.affine(2.0, c1))? * cov.affine(2.0, c2)?)?;
    let den = (((mxx + myy)? + c1)? * ((vx + vy)? + c2)?)?;
    (num / den)?.mean_all()?.affine(-1.0, 1.0)
}

/// Phase 1 loss: α·L1 + (1−α)·HFEN + s·(1 − SSIM) (HFEN is skipped when α = 1, SSIM when
/// s = 0).
pub fn phase1(out: &Tensor, target: &Tensor, alpha: f64, ssim: f64) -> Result<Tensor> {
    let mut a = l1(out, target)?.affine(alpha, 0.0)?;
    if alpha < 1.0 {
        a = (a + hfen(out, target)?.affine(1.0 - alpha, 0.0)?)?;
    }
    if ssim > 0.0 {
        a = (a + dssim(out, target)?.affine(ssim, 0.0)?)?;
    }
    Ok(a)
}

/// A scalar tensor as f64.
pub fn scalar(t: &Tensor) -> Result<f64> {
    t.to_dtype(DType::F64)?.to_scalar::<f64>()
}

/// The loss of a training phase.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Objective {
    /// α·L1 + (1−α)·HFEN + ssim·(1 − SSIM) ([`phase1`]).
    Phase1 { alpha: f64, ssim: f64 },
    /// L2 ([`l2`]).
    L2,
}

impl Objective {
    /// The loss as a candle graph (for candle's autograd).
    pub fn loss(&self, out: &Tensor, target: &Tensor) -> Result<Tensor> {
        match *self {
            Objective::Phase1 { alpha, ssim } => phase1(out, target, alpha, ssim),
            Objective::L2 => l2(out, target),
        }
    }

    /// The loss and its gradient with respect to `out` (f32). The L1 and L2 terms are one
    /// pass over the values: as a candle graph (subtract, abs, mean) with its backward they
    /// took 17 ms of a 0.16 s width-16 step at batch 32 (timed around the loss and its backward
    /// in `train_step` with a temporary timer).
    /// HFEN's term goes through candle's autograd. The gradient of |d| at d = 0 is +1, as in
    /// candle.
    pub fn value_and_grad(&self, out: &Tensor, target: &Tensor) -> Result<(f64, Tensor)> {
        let o = out.flatten_all()?.to_vec1::<f32>()?;
        let t = target.flatten_all()?.to_vec1::<f32>()?;
        if o.len() != t.len() {
            candle_core::bail!(
                "loss: output {:?}, target {:?}",
                out.shape(),
                target.shape()
            );
        }
        let n = o.len() as f64;
        let (w1, w2) = match *self {
            Objective::Phase1 { alpha, .. } => (alpha, 0.0),
            Objective::L2 => (0.0, 1.0),
        };
        let (g1, g2) = ((w1 / n) as f32, (2.0 * w2 / n) as f32);
        let mut grad = vec![0f32; o.len()];
        let (mut s1, mut s2) = (0f64, 0f64);
        for ((g, &a), &b) in grad.iter_mut().zip(&o).zip(&t) {
            let d = a - b;
            s1 += d.abs() as f64;
            s2 += (d * d) as f64;
            *g = if d >= 0.0 { g1 } else { -g1 } + g2 * d;
        }
        let mut value = (w1 * s1 + w2 * s2) / n;
        let mut grad = Tensor::from_vec(grad, out.shape(), out.device())?;
        if let Objective::Phase1 { alpha, ssim } = *self {
            if alpha < 1.0 {
                let v = candle_core::Var::from_tensor(out)?;
                let h = hfen(v.as_tensor(), target)?;
                let gh = h.backward()?;
                let gh = gh.get(v.as_tensor()).expect("HFEN depends on the output");
                grad = (grad + (gh * (1.0 - alpha))?)?;
                value += (1.0 - alpha) * scalar(&h)?;
            }
            if ssim > 0.0 {
                let v = candle_core::Var::from_tensor(out)?;
                let d = dssim(v.as_tensor(), target)?;
                let gd = d.backward()?;
                let gd = gd.get(v.as_tensor()).expect("SSIM depends on the output");
                grad = (grad + (gd * ssim)?)?;
                value += ssim * scalar(&d)?;
            }
        }
        Ok((value, grad))
    }
}

/// A recurrent model's temporal term (`train --temporal-weight`): `weight` times the mean
/// over every output value of `mask · |y − target|`, `target` the batch's temporal target
/// (N×3×H×W, the loss's transformed space) and `mask` its N×1×H×W validity (see
/// `augment::batch_temporal`).
#[derive(Debug, Clone)]
pub struct TemporalTerm {
    pub weight: f64,
    pub target: Vec<f32>,
    pub mask: Vec<f32>,
}

impl TemporalTerm {
    /// The term on candle ops (differentiable).
    pub fn loss(&self, y: &Tensor) -> Result<Tensor> {
        let (n, c, h, w) = y.dims4()?;
        let t = Tensor::from_vec(self.target.clone(), (n, c, h, w), y.device())?;
        let m = Tensor::from_vec(self.mask.clone(), (n, 1, h, w), y.device())?;
        (y - t)?.abs()?.broadcast_mul(&m)?.mean_all()? * self.weight
    }

    /// Its value and its gradient with respect to `y`.
    pub fn value_and_grad(&self, y: &Tensor) -> Result<(f64, Tensor)> {
        let (_, c, h, w) = y.dims4()?;
        let hw = h * w;
        let o = y.flatten_all()?.to_vec1::<f32>()?;
        let count = o.len() as f64;
        let g = (self.weight / count) as f32;
        let mut grad = vec![0f32; o.len()];
        let mut sum = 0f64;
        for (k, (gr, &v)) in grad.iter_mut().zip(&o).enumerate() {
            let m = self.mask[(k / (c * hw)) * hw + k % hw];
            let d = v - self.target[k];
            sum += f64::from(m * d.abs());
            *gr = m * if d >= 0.0 { g } else { -g };
        }
        Ok((
            self.weight * sum / count,
            Tensor::from_vec(grad, y.shape(), y.device())?,
        ))
    }
}
