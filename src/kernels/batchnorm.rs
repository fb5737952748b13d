//! Training-mode batch norm + ReLU, forward and backward, with the batch statistics.

use std::mem::MaybeUninit;

use candle_core::{CpuStorage, Layout, Result, Shape, Tensor};
use std::sync::{Arc, Mutex};

use super::gemm::written;
use super::{contiguous, float_slices, team, Float};

/// Batch statistics of the last training-mode [`bn_relu_train`] call: per-channel mean and
/// biased variance, for the running-statistics update.
pub type BatchStats = Arc<Mutex<Option<(Vec<f64>, Vec<f64>)>>>;

/// Per-channel mean and biased variance of a contiguous `[n, c, hw]` buffer in one pass:
/// sums of `v − K` and `(v − K)²` with `K` the channel's first value (so the variance does not
/// cancel catastrophically when the mean is large against the spread), in `T` within an `hw`
/// plane — loops the compiler vectorises — and in f64 across planes.
/// `(Σ f(x, y).0, Σ f(x, y).1)` over two equally long slices, summed in `T` in 16 independent
/// lanes and in f64 across lanes. One running sum is a chain of dependent adds (4 cycles
/// each) that the compiler may not reorder into vector lanes; 16 lanes are one AVX-512
/// register of f32. Batch norm + ReLU backward on 32×16×64×64, old and new interleaved in
/// one process (temporary harness, fastest of 25): 1.9–2.1 → 1.3–1.4 ms; the forward's
/// statistics pass, level (0.65–0.70 ms either way).
#[inline(always)]
fn lane_sums<T: Float>(x: &[T], y: &[T], f: impl Fn(T, T) -> (T, T)) -> (f64, f64) {
    const L: usize = 16;
    let (mut a, mut b) = ([T::default(); L], [T::default(); L]);
    let (xc, yc) = (x.chunks_exact(L), y.chunks_exact(L));
    let (xr, yr) = (xc.remainder(), yc.remainder());
    for (xs, ys) in xc.zip(yc) {
        for l in 0..L {
            let (p, q) = f(xs[l], ys[l]);
            a[l] += p;
            b[l] += q;
        }
    }
    let (mut sa, mut sb) = (0.0f64, 0.0f64);
    for l in 0..L {
        sa += a[l].into();
        sb += b[l].into();
    }
    for (&xv, &yv) in xr.iter().zip(yr) {
        let (p, q) = f(xv, yv);
        sa += p.into();
        sb += q.into();
    }
    (sa, sb)
}

fn channel_stats<T: Float>(x: &[T], n: usize, c: usize, hw: usize) -> (Vec<f64>, Vec<f64>) {
    let m = (n * hw) as f64;
    let plane = |i: usize, ch: usize| &x[(i * c + ch) * hw..(i * c + ch + 1) * hw];
    team::map_init(
        c,
        || (),
        |_, ch| {
            let k = plane(0, ch)[0];
            let (mut s, mut s2) = (0.0f64, 0.0f64);
            for i in 0..n {
                let p = plane(i, ch);
                let (a, b) = lane_sums(p, p, |v, _| {
                    let d = v - k;
                    (d, d * d)
                });
                s += a;
                s2 += b;
            }
            let (ms, ms2) = (s / m, s2 / m);
            (k.into() + ms, (ms2 - ms * ms).max(0.0))
        },
    )
    .into_iter()
    .unzip()
}

/// Batch norm of one channel as `x·scale + shift`, in `T`: the forward's ReLU input, which the
/// backward recomputes bit for bit to know where the ReLU passed the gradient.
fn bn_affine<T: Float>(gamma: f64, beta: f64, mean: f64, var: f64, eps: f64) -> (T, T) {
    let scale = gamma / (var + eps).sqrt();
    (T::from_f64(scale), T::from_f64(beta - mean * scale))
}

/// Training-mode batch norm followed by ReLU, as one op with a closed-form backward:
/// candle's batch norm + ReLU took 160 + 44 ms (forward + backward) on a 32×16×64×64 batch,
/// in a chain of broadcast element-wise ops; this fused op takes a few passes over the data.
struct BnRelu {
    eps: f64,
    stats: BatchStats,
}

pub(crate) fn bn_relu_fwd<T: Float>(
    x: &[T],
    g: &[T],
    b: &[T],
    n: usize,
    c: usize,
    hw: usize,
    eps: f64,
) -> (Vec<T>, Vec<f64>, Vec<f64>) {
    assert_eq!(x.len(), n * c * hw, "bn_relu: input");
    assert!(
        g.len() == c && b.len() == c,
        "bn_relu: scale and shift for {c} channels"
    );
    let (mean, var) = channel_stats(x, n, c, hw);
    let fill = |y: &mut [MaybeUninit<T>]| {
        let mut planes: Vec<_> = y.chunks_mut(hw).collect();
        team::for_each_mut(&mut planes, |nc, dst| {
            let ch = nc % c;
            let (scale, shift) = bn_affine(g[ch].into(), b[ch].into(), mean[ch], var[ch], eps);
            let zero = T::default();
            for (d, &v) in dst.iter_mut().zip(&x[nc * hw..(nc + 1) * hw]) {
                let t = v * scale + shift;
                d.write(if t > zero { t } else { zero });
            }
        })
    };
    // SAFETY: the planes of hw values cover y, and every value of a plane is written.
    let y = unsafe { written(x.len(), fill) };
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
        beta: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (n, c, h, w) = x.dims4()?;
        let (mean, var) = self
            .stats
            .lock()
            .expect("stats lock")
            .clone()
            .expect("forward ran");
        let flat = x.contiguous()?.apply_op2_no_bwd(
            &grad.contiguous()?,
            &BnReluBwd::new(gamma, beta, mean, var, self.eps)?,
        )?;
        let len = n * c * h * w;
        Ok((
            Some(flat.narrow(0, 0, len)?.reshape((n, c, h, w))?),
            Some(flat.narrow(0, len, c)?),
            Some(flat.narrow(0, len + c, c)?),
        ))
    }
}

/// Backward of [`BnRelu`]: inputs (x, dy); output `[dx (n·c·h·w), dgamma (c), dbeta (c)]`.
/// Where the ReLU passed the gradient is recomputed from `x` ([`bn_affine`]) rather than read
/// from the forward's output: two input streams per pass instead of three, so the backward
/// needs only what the forward was given (the time is level: 1.99 vs 1.98 ms, interleaved).
pub(crate) struct BnReluBwd {
    pub gamma: Vec<f64>,
    pub beta: Vec<f64>,
    /// The forward's batch statistics (not recomputed: one pass fewer over `x`).
    pub mean: Vec<f64>,
    pub var: Vec<f64>,
    pub eps: f64,
}

impl BnReluBwd {
    /// From the layer's scale and shift and the forward's batch statistics.
    pub(crate) fn new(
        gamma: &Tensor,
        beta: &Tensor,
        mean: Vec<f64>,
        var: Vec<f64>,
        eps: f64,
    ) -> Result<Self> {
        let f64s = |t: &Tensor| t.to_dtype(candle_core::DType::F64)?.to_vec1::<f64>();
        Ok(Self {
            gamma: f64s(gamma)?,
            beta: f64s(beta)?,
            mean,
            var,
            eps,
        })
    }
}

pub(crate) fn bn_relu_bwd<T: Float>(
    (x, dy): (&[T], &[T]),
    op: &BnReluBwd,
    (n, c, hw): (usize, usize, usize),
) -> Vec<T> {
    assert!(
        x.len() == n * c * hw && dy.len() == x.len(),
        "bn_relu backward: x {} and dy {} values for [{n}, {c}, {hw}]",
        x.len(),
        dy.len()
    );
    assert!(
        op.gamma.len() == c && op.mean.len() == c && op.var.len() == c,
        "bn_relu backward: statistics for {c} channels"
    );
    let (gamma, mean, var, eps) = (&op.gamma, &op.mean, &op.var, op.eps);
    let m = (n * hw) as f64;
    let inv: Vec<f64> = var.iter().map(|v| 1.0 / (v + eps).sqrt()).collect();
    let affine = |ch: usize| bn_affine::<T>(gamma[ch], op.beta[ch], mean[ch], var[ch], eps);
    // per channel: dbeta = Σ g, dgamma = Σ g·x̂, with g = dy·[ReLU passed]; sums in T within
    // a plane (vectorised), in f64 across planes
    let zero = T::default();
    let (dbeta, dgamma): (Vec<f64>, Vec<f64>) = team::map_init(
        c,
        || (),
        |_, ch| {
            let mt = T::from_f64(mean[ch]);
            let (scale, shift) = affine(ch);
            let (mut sb, mut sg) = (0.0f64, 0.0f64);
            for i in 0..n {
                let r = (i * c + ch) * hw..(i * c + ch + 1) * hw;
                let (pb, pg) = lane_sums(&x[r.clone()], &dy[r], |xv, d| {
                    let d = if xv * scale + shift > zero { d } else { zero };
                    (d, d * (xv - mt))
                });
                sb += pb;
                sg += pg;
            }
            (sb, sg * inv[ch])
        },
    )
    .into_iter()
    .unzip();
    let fill = |out: &mut [MaybeUninit<T>]| {
        let (dx, rest) = out.split_at_mut(x.len());
        let mut planes: Vec<_> = dx.chunks_mut(hw).collect();
        team::for_each_mut(&mut planes, |nc, dst| {
            let ch = nc % c;
            let (scale, shift) = affine(ch);
            // dx = k·(m·g − dbeta − x̂·dgamma) = a·g + b·x + c0, with x̂ = (x − mean)·inv
            let k = gamma[ch] * inv[ch] / m;
            let a = T::from_f64(k * m);
            let b = T::from_f64(-k * inv[ch] * dgamma[ch]);
            let c0 = T::from_f64(k * (inv[ch] * dgamma[ch] * mean[ch] - dbeta[ch]));
            let r = nc * hw..(nc + 1) * hw;
            for ((o, &xv), &d) in dst.iter_mut().zip(&x[r.clone()]).zip(&dy[r]) {
                let g = if xv * scale + shift > zero { d } else { zero };
                o.write(a * g + b * xv + c0);
            }
        });
        for ch in 0..c {
            rest[ch].write(T::from_f64(dgamma[ch]));
            rest[c + ch].write(T::from_f64(dbeta[ch]));
        }
    };
    // SAFETY: the planes of hw values cover dx, every value of a plane is written, and the
    // 2c values after it are dgamma and dbeta.
    unsafe { written(x.len() + 2 * c, fill) }
}

impl candle_core::CustomOp2 for BnReluBwd {
    fn name(&self) -> &'static str {
        "bn_relu_train_bwd"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (n, c, h, w) = l1.shape().dims4()?;
        let out = float_op!("bn_relu_train_bwd", [(s1, l1), (s2, l2)], |v| {
            bn_relu_bwd((v[0], v[1]), self, (n, c, h * w))
        });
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
        .clone()
        .expect("forward ran");
    Ok((y, mean, var))
}
