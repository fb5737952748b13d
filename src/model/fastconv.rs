//! Faster CPU convolutions for the UNet, built from candle's matrix multiply.
//!
//! candle 0.11's CPU `conv2d` runs at 1–3 % of this CPU's peak, and its input gradient goes
//! through a naive `conv_transpose2d` loop. Matrix multiplies run an order of magnitude
//! faster, so each convolution here is a matmul plus a cheap, linear data rearrangement whose
//! adjoint is its backward pass:
//!
//! - 3×3 conv, padding 1: `W[co, c·9] × im2col(x)[n, c·9, h·w]`; im2col's backward is col2im
//!   (and col2im's is im2col), both custom ops below, so autograd gives exact gradients;
//! - 2×2 stride-2 transposed conv: a 1×1 matmul to `4·co` channels, then depth-to-space
//!   (reshape + permute), all candle ops;
//! - 1×1 conv: a matmul.
//!
//! Each op is checked against candle's reference op (forward and gradients) and by finite
//! differences in `tests/gradcheck.rs`; the measured step times are in the README.

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};

/// Shape of the image that im2col reads / col2im writes.
#[derive(Debug, Clone, Copy)]
struct Geom {
    n: usize,
    c: usize,
    h: usize,
    w: usize,
}

/// im2col into the layout `[c·9, n·h·w]` (row `c·9 + ky·3 + kx`, column `n·h·w + y·w + x`), so
/// that one matrix multiply `W[co, c·9] × cols` covers the whole batch: measured here, one
/// `[16,144]×[144,131072]` matmul took 13 ms where the batched `[16,144]×[32,144,4096]` took 53.
fn im2col<T: Copy + Default + Send + Sync>(x: &[T], g: Geom) -> Vec<T> {
    use rayon::prelude::*;
    let hw = g.h * g.w;
    let cols = g.n * hw;
    let mut out = vec![T::default(); g.c * 9 * cols];
    // one output row (channel c, tap ky,kx) at a time: rows are independent
    out.par_chunks_mut(cols).enumerate().for_each(|(row, dst)| {
        let (c, tap) = (row / 9, row % 9);
        let (ky, kx) = (tap / 3, tap % 3);
        for n in 0..g.n {
            let src = &x[(n * g.c + c) * hw..(n * g.c + c + 1) * hw];
            let d_img = &mut dst[n * hw..(n + 1) * hw];
            for y in 0..g.h {
                let sy = y as isize + ky as isize - 1;
                if sy < 0 || sy >= g.h as isize {
                    continue; // stays zero (padding)
                }
                let s = &src[sy as usize * g.w..(sy as usize + 1) * g.w];
                let d = &mut d_img[y * g.w..(y + 1) * g.w];
                match kx {
                    0 => d[1..].copy_from_slice(&s[..g.w - 1]),
                    1 => d.copy_from_slice(s),
                    _ => d[..g.w - 1].copy_from_slice(&s[1..]),
                }
            }
        }
    });
    out
}

/// The adjoint of [`im2col`]: `[c·9, n·h·w]` → `[n, c, h, w]`, summing the nine taps.
fn col2im<T: Copy + Default + Send + Sync + std::ops::AddAssign>(cols: &[T], g: Geom) -> Vec<T> {
    use rayon::prelude::*;
    let hw = g.h * g.w;
    let ncols = g.n * hw;
    let mut out = vec![T::default(); g.n * g.c * hw];
    out.par_chunks_mut(hw).enumerate().for_each(|(nc, dst)| {
        let (n, c) = (nc / g.c, nc % g.c);
        for tap in 0..9 {
            let (ky, kx) = (tap / 3, tap % 3);
            let row = &cols[(c * 9 + tap) * ncols + n * hw..(c * 9 + tap) * ncols + (n + 1) * hw];
            for y in 0..g.h {
                let sy = y as isize + ky as isize - 1;
                if sy < 0 || sy >= g.h as isize {
                    continue;
                }
                let d = &mut dst[sy as usize * g.w..(sy as usize + 1) * g.w];
                let s = &row[y * g.w..(y + 1) * g.w];
                match kx {
                    0 => d[..g.w - 1]
                        .iter_mut()
                        .zip(&s[1..])
                        .for_each(|(a, b)| *a += *b),
                    1 => d.iter_mut().zip(s).for_each(|(a, b)| *a += *b),
                    _ => d[1..]
                        .iter_mut()
                        .zip(&s[..g.w - 1])
                        .for_each(|(a, b)| *a += *b),
                }
            }
        }
    });
    out
}

fn contiguous<'a, T>(v: &'a [T], l: &Layout) -> Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("fastconv: input must be contiguous"),
    }
}

/// `[n, c, h, w]` → `[c·9, n·h·w]` for a 3×3 kernel with zero padding 1.
struct Im2Col3x3;

/// `[c·9, n·h·w]` → `[n, c, h, w]`, summing overlapping taps: the adjoint of [`Im2Col3x3`].
struct Col2Im3x3 {
    n: usize,
    h: usize,
    w: usize,
}

impl CustomOp1 for Im2Col3x3 {
    fn name(&self) -> &'static str {
        "im2col3x3"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, c, h, w) = l.shape().dims4()?;
        let g = Geom { n, c, h, w };
        let shape = Shape::from((c * 9, n * h * w));
        Ok(match s {
            CpuStorage::F32(v) => (CpuStorage::F32(im2col(contiguous(v, l)?, g)), shape),
            CpuStorage::F64(v) => (CpuStorage::F64(im2col(contiguous(v, l)?, g)), shape),
            _ => candle_core::bail!("im2col3x3: f32 or f64 only"),
        })
    }
    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (n, _, h, w) = arg.dims4()?;
        Ok(Some(grad.contiguous()?.apply_op1(Col2Im3x3 { n, h, w })?))
    }
}

impl CustomOp1 for Col2Im3x3 {
    fn name(&self) -> &'static str {
        "col2im3x3"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (k, cols) = l.shape().dims2()?;
        if k % 9 != 0 || cols != self.n * self.h * self.w {
            candle_core::bail!("col2im3x3: bad shape {:?}", l.shape());
        }
        let g = Geom {
            n: self.n,
            c: k / 9,
            h: self.h,
            w: self.w,
        };
        let shape = Shape::from((g.n, g.c, g.h, g.w));
        Ok(match s {
            CpuStorage::F32(v) => (CpuStorage::F32(col2im(contiguous(v, l)?, g)), shape),
            CpuStorage::F64(v) => (CpuStorage::F64(col2im(contiguous(v, l)?, g)), shape),
            _ => candle_core::bail!("col2im3x3: f32 or f64 only"),
        })
    }
    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1(Im2Col3x3)?))
    }
}

/// 3×3 convolution, stride 1, zero padding 1, no bias: `x [n, c, h, w]`, `w [co, c, 3, 3]`.
pub fn conv3x3(x: &Tensor, weight: &Tensor) -> Result<Tensor> {
    let (n, c, h, w) = x.dims4()?;
    let co = weight.dim(0)?;
    let cols = x.contiguous()?.apply_op1(Im2Col3x3)?; // [c·9, n·h·w]
    let y = weight.reshape((co, c * 9))?.matmul(&cols)?; // [co, n·h·w]
    y.reshape((co, n, h, w))?.transpose(0, 1)?.contiguous()
}

/// 1×1 convolution with optional bias: `weight [co, c, 1, 1]`.
pub fn conv1x1(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let (n, c, h, w) = x.dims4()?;
    let co = weight.dim(0)?;
    let y = weight
        .reshape((co, c))?
        .broadcast_matmul(&x.reshape((n, c, h * w))?)?;
    let y = match bias {
        Some(b) => y.broadcast_add(&b.reshape((1, co, 1))?)?,
        None => y,
    };
    y.reshape((n, co, h, w))
}

/// 2×2 transposed convolution, stride 2: `weight [c, co, 2, 2]` (candle / ONNX layout).
pub fn conv_transpose2x2(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let (n, c, h, w) = x.dims4()?;
    let co = weight.dim(1)?;
    // [co·4, c]: row co·4 + ky·2 + kx
    let wm = weight.reshape((c, co * 4))?.t()?;
    let y = wm.broadcast_matmul(&x.reshape((n, c, h * w))?)?; // [n, co·4, h·w]
    let y = y
        .reshape((n, co, 2, 2, h, w))?
        .permute((0, 1, 4, 2, 5, 3))? // n, co, h, ky, w, kx
        .contiguous()?
        .reshape((n, co, 2 * h, 2 * w))?;
    match bias {
        Some(b) => y.broadcast_add(&b.reshape((1, co, 1, 1))?),
        None => Ok(y),
    }
}

/// Batch statistics of the last training-mode [`bn_relu_train`] call: per-channel mean and
/// biased variance, for the running-statistics update.
pub type BatchStats = Arc<Mutex<Option<(Vec<f64>, Vec<f64>)>>>;

use std::sync::{Arc, Mutex};

/// Per-channel mean and biased variance of a contiguous `[n, c, hw]` buffer (f64 sums).
fn channel_stats<T: Copy + Into<f64> + Sync>(
    x: &[T],
    n: usize,
    c: usize,
    hw: usize,
) -> (Vec<f64>, Vec<f64>) {
    use rayon::prelude::*;
    let m = (n * hw) as f64;
    (0..c)
        .into_par_iter()
        .map(|ch| {
            let (mut s, mut s2) = (0.0f64, 0.0f64);
            for i in 0..n {
                for &v in &x[(i * c + ch) * hw..(i * c + ch + 1) * hw] {
                    let v: f64 = v.into();
                    s += v;
                    s2 += v * v;
                }
            }
            let mean = s / m;
            (mean, (s2 / m - mean * mean).max(0.0))
        })
        .unzip()
}

/// Training-mode batch norm followed by ReLU, as one op with a closed-form backward:
/// candle's batch norm + ReLU took 160 + 44 ms (forward + backward) on a 32×16×64×64 batch,
/// in a chain of broadcast element-wise ops; this fused op takes a few passes over the data.
struct BnRelu {
    eps: f64,
    stats: BatchStats,
}

trait Float: Copy + Default + Send + Sync + Into<f64> + 'static {
    fn from_f64(v: f64) -> Self;
}
impl Float for f32 {
    fn from_f64(v: f64) -> Self {
        v as f32
    }
}
impl Float for f64 {
    fn from_f64(v: f64) -> Self {
        v
    }
}

fn bn_relu_fwd<T: Float>(
    x: &[T],
    g: &[T],
    b: &[T],
    n: usize,
    c: usize,
    hw: usize,
    eps: f64,
) -> (Vec<T>, Vec<f64>, Vec<f64>) {
    use rayon::prelude::*;
    let (mean, var) = channel_stats(x, n, c, hw);
    let mut y = vec![T::default(); x.len()];
    y.par_chunks_mut(hw).enumerate().for_each(|(nc, dst)| {
        let ch = nc % c;
        let scale = g[ch].into() / (var[ch] + eps).sqrt();
        let shift = b[ch].into() - mean[ch] * scale;
        for (d, &v) in dst.iter_mut().zip(&x[nc * hw..(nc + 1) * hw]) {
            *d = T::from_f64((v.into() * scale + shift).max(0.0));
        }
    });
    (y, mean, var)
}

impl candle_core::CustomOp3 for BnRelu {
    fn name(&self) -> &'static str {
        "bn_relu_train"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (n, c, h, w) = l1.shape().dims4()?;
        let (y, mean, var) = match (s1, s2, s3) {
            (CpuStorage::F32(x), CpuStorage::F32(g), CpuStorage::F32(b)) => {
                let (y, m, v) = bn_relu_fwd(
                    contiguous(x, l1)?,
                    contiguous(g, l2)?,
                    contiguous(b, l3)?,
                    n,
                    c,
                    h * w,
                    self.eps,
                );
                (CpuStorage::F32(y), m, v)
            }
            (CpuStorage::F64(x), CpuStorage::F64(g), CpuStorage::F64(b)) => {
                let (y, m, v) = bn_relu_fwd(
                    contiguous(x, l1)?,
                    contiguous(g, l2)?,
                    contiguous(b, l3)?,
                    n,
                    c,
                    h * w,
                    self.eps,
                );
                (CpuStorage::F64(y), m, v)
            }
            _ => candle_core::bail!("bn_relu_train: f32 or f64 only, all three alike"),
        };
        *self.stats.lock().expect("stats lock") = Some((mean, var));
        Ok((y, l1.shape().clone()))
    }
    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        _beta: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (n, c, h, w) = x.dims4()?;
        let gam: Vec<f64> = gamma.to_dtype(candle_core::DType::F64)?.to_vec1()?;
        let flat = x.contiguous()?.apply_op3_no_bwd(
            &res.contiguous()?,
            &grad.contiguous()?,
            &BnReluBwd {
                gamma: gam,
                eps: self.eps,
            },
        )?;
        let len = n * c * h * w;
        Ok((
            Some(flat.narrow(0, 0, len)?.reshape((n, c, h, w))?),
            Some(flat.narrow(0, len, c)?),
            Some(flat.narrow(0, len + c, c)?),
        ))
    }
}

/// Backward of [`BnRelu`]: inputs (x, y, dy); output `[dx (n·c·h·w), dgamma (c), dbeta (c)]`.
struct BnReluBwd {
    gamma: Vec<f64>,
    eps: f64,
}

fn bn_relu_bwd<T: Float>(
    (x, y, dy): (&[T], &[T], &[T]),
    gamma: &[f64],
    (n, c, hw): (usize, usize, usize),
    eps: f64,
) -> Vec<T> {
    use rayon::prelude::*;
    let (mean, var) = channel_stats(x, n, c, hw);
    let m = (n * hw) as f64;
    let inv: Vec<f64> = var.iter().map(|v| 1.0 / (v + eps).sqrt()).collect();
    // per channel: dbeta = Σ g, dgamma = Σ g·x̂, with g = dy·[y > 0]
    let (dbeta, dgamma): (Vec<f64>, Vec<f64>) = (0..c)
        .into_par_iter()
        .map(|ch| {
            let (mut sb, mut sg) = (0.0, 0.0);
            for i in 0..n {
                let r = (i * c + ch) * hw..(i * c + ch + 1) * hw;
                for ((&xv, &yv), &d) in x[r.clone()].iter().zip(&y[r.clone()]).zip(&dy[r]) {
                    if yv.into() > 0.0 {
                        let d: f64 = d.into();
                        sb += d;
                        sg += d * (xv.into() - mean[ch]) * inv[ch];
                    }
                }
            }
            (sb, sg)
        })
        .unzip();
    let mut out = vec![T::default(); x.len() + 2 * c];
    let (dx, rest) = out.split_at_mut(x.len());
    dx.par_chunks_mut(hw).enumerate().for_each(|(nc, dst)| {
        let ch = nc % c;
        let k = gamma[ch] * inv[ch] / m;
        let r = nc * hw..(nc + 1) * hw;
        for (((o, &xv), &yv), &d) in dst
            .iter_mut()
            .zip(&x[r.clone()])
            .zip(&y[r.clone()])
            .zip(&dy[r])
        {
            let g = if yv.into() > 0.0 { d.into() } else { 0.0 };
            let xhat = (xv.into() - mean[ch]) * inv[ch];
            *o = T::from_f64(k * (m * g - dbeta[ch] - xhat * dgamma[ch]));
        }
    });
    for ch in 0..c {
        rest[ch] = T::from_f64(dgamma[ch]);
        rest[c + ch] = T::from_f64(dbeta[ch]);
    }
    out
}

impl candle_core::CustomOp3 for BnReluBwd {
    fn name(&self) -> &'static str {
        "bn_relu_train_bwd"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (n, c, h, w) = l1.shape().dims4()?;
        let out = match (s1, s2, s3) {
            (CpuStorage::F32(x), CpuStorage::F32(y), CpuStorage::F32(d)) => {
                CpuStorage::F32(bn_relu_bwd(
                    (contiguous(x, l1)?, contiguous(y, l2)?, contiguous(d, l3)?),
                    &self.gamma,
                    (n, c, h * w),
                    self.eps,
                ))
            }
            (CpuStorage::F64(x), CpuStorage::F64(y), CpuStorage::F64(d)) => {
                CpuStorage::F64(bn_relu_bwd(
                    (contiguous(x, l1)?, contiguous(y, l2)?, contiguous(d, l3)?),
                    &self.gamma,
                    (n, c, h * w),
                    self.eps,
                ))
            }
            _ => candle_core::bail!("bn_relu_train_bwd: f32 or f64 only"),
        };
        Ok((out, Shape::from(n * c * h * w + 2 * c)))
    }
}

/// Training-mode batch norm (batch statistics, biased variance, as candle and PyTorch) + ReLU.
/// Returns the output and the batch statistics (mean, biased variance) for the running update.
pub fn bn_relu_train(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    eps: f64,
) -> Result<(Tensor, Vec<f64>, Vec<f64>)> {
    let stats: BatchStats = Arc::new(Mutex::new(None));
    let y = x.contiguous()?.apply_op3(
        gamma,
        beta,
        BnRelu {
            eps,
            stats: stats.clone(),
        },
    )?;
    let (mean, var) = stats
        .lock()
        .expect("stats lock")
        .take()
        .expect("forward ran");
    Ok((y, mean, var))
}
