//! 2×2 max-pool, stride 2, forward and backward.

use std::mem::MaybeUninit;

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};

use super::gemm::written;
use super::{float_slices, Float};

/// 2×2 max-pool, stride 2, with PyTorch's gradient convention: the whole output gradient goes
/// to the first maximum of each window. (candle 0.11's `max_pool2d` backward returns 1/4 of
/// it; the reshape + max formulation used before spreads it over tied maxima and took 50 ms
/// forward + backward on a 32×16×64×64 batch, this op 6–10 ms (`op_time`). Ties here are zeros
/// from the ReLU before the pool, whose gradient the ReLU masks anyway, so the parameter
/// gradients are the same either way.)
struct MaxPool2x2;

/// Backward of [`MaxPool2x2`]: inputs `(x, dy)`, output `dx` shaped like `x`.
struct MaxPool2x2Bwd;

fn pool_windows<T: Float + PartialOrd>(
    x: &[T],
    (h, w): (usize, usize),
    mut visit: impl FnMut(usize, usize, T),
) {
    // visit(output index, input index of the first maximum, maximum)
    let (oh, ow) = (h / 2, w / 2);
    for plane in 0..x.len() / (h * w) {
        let xp = &x[plane * h * w..(plane + 1) * h * w];
        for i in 0..oh {
            let (r0, r1) = (
                &xp[2 * i * w..(2 * i + 1) * w],
                &xp[(2 * i + 1) * w..(2 * i + 2) * w],
            );
            for j in 0..ow {
                let cand = [
                    (r0[2 * j], 0),
                    (r0[2 * j + 1], 1),
                    (r1[2 * j], w),
                    (r1[2 * j + 1], w + 1),
                ];
                let mut best = cand[0];
                for &c in &cand[1..] {
                    if c.0 > best.0 {
                        best = c;
                    }
                }
                visit(
                    (plane * oh + i) * ow + j,
                    plane * h * w + 2 * i * w + 2 * j + best.1,
                    best.0,
                );
            }
        }
    }
}

pub(crate) fn pool_fwd<T: Float + PartialOrd>(x: &[T], h: usize, w: usize) -> Vec<T> {
    assert!(
        h.is_multiple_of(2) && w.is_multiple_of(2),
        "max_pool2x2: {h}×{w} is not even"
    );
    assert!(
        h * w > 0 && x.len().is_multiple_of(h * w),
        "max_pool2x2: {} values are not whole {h}×{w} planes",
        x.len()
    );
    let fill = |out: &mut [MaybeUninit<T>]| {
        let mut planes: Vec<_> = out.chunks_mut(h * w / 4).collect();
        super::team::for_each_mut(&mut planes, |i, o| {
            pool_windows(&x[i * h * w..(i + 1) * h * w], (h, w), |oi, _, v| {
                o[oi].write(v);
            })
        })
    };
    // SAFETY: every output pixel of every plane is one pooling window's maximum.
    unsafe { written(x.len() / 4, fill) }
}

pub(crate) fn pool_bwd<T: Float + PartialOrd>(x: &[T], dy: &[T], h: usize, w: usize) -> Vec<T> {
    assert!(
        h.is_multiple_of(2) && w.is_multiple_of(2) && h * w > 0,
        "max_pool2x2: {h}×{w}"
    );
    assert!(
        x.len().is_multiple_of(h * w) && dy.len() * 4 == x.len(),
        "max_pool2x2: x {} and dy {} values for {h}×{w} planes",
        x.len(),
        dy.len()
    );
    let mut dx = vec![T::default(); x.len()];
    let q = h * w / 4;
    let mut planes: Vec<_> = dx.chunks_mut(h * w).collect();
    super::team::for_each_mut(&mut planes, |i, d| {
        let g = &dy[i * q..(i + 1) * q];
        pool_windows(&x[i * h * w..(i + 1) * h * w], (h, w), |oi, xi, _| {
            d[xi] = g[oi]
        })
    });
    dx
}

fn pool_dims(l: &Layout) -> Result<(usize, usize, usize, usize)> {
    let (n, c, h, w) = l.shape().dims4()?;
    if h % 2 != 0 || w % 2 != 0 {
        candle_core::bail!("max_pool2x2: height and width must be even, got {h}×{w}");
    }
    Ok((n, c, h, w))
}

impl CustomOp1 for MaxPool2x2 {
    fn name(&self) -> &'static str {
        "max_pool2x2"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, c, h, w) = pool_dims(l)?;
        let shape = Shape::from((n, c, h / 2, w / 2));
        let out = float_op!("max_pool2x2", [(s, l)], |v| pool_fwd(v[0], h, w));
        Ok((out, shape))
    }
    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(
            x.apply_op2_no_bwd(&grad.contiguous()?, &MaxPool2x2Bwd)?,
        ))
    }
}

impl candle_core::CustomOp2 for MaxPool2x2Bwd {
    fn name(&self) -> &'static str {
        "max_pool2x2_bwd"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (_, _, h, w) = pool_dims(l1)?;
        let shape = l1.shape().clone();
        let out = float_op!("max_pool2x2_bwd", [(s1, l1), (s2, l2)], |v| {
            pool_bwd(v[0], v[1], h, w)
        });
        Ok((out, shape))
    }
}

/// 2×2 max-pool, stride 2, of `[n, c, h, w]` (f32 or f64; even `h`, `w`).
pub fn max_pool2x2(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(MaxPool2x2)
}
