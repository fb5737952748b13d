//! 1×1 convolution and 2×2 stride-2 transposed convolution: one matmul per image.

use std::mem::MaybeUninit;

use candle_core::{CpuStorage, Layout, Result, Shape, Tensor};

use super::gemm::{gemm_into, written};
use super::{float_slices, Float};

/// A per-pixel matrix multiply `A [rows, c] × x_n [c, h·w]` per image plus a bias: the 1×1
/// convolution (`A` = weight `[co, c]`, rows = co), or with `up` the 2×2 stride-2 transposed
/// convolution (`A` = weightᵀ of `[c, co·4]`, rows = co·4, row `o·4 + ky·2 + kx`, followed by
/// depth-to-space). One gemm per image; the backward is two more (`dx = Aᵀ × dy`, `dA = dy ×
/// xᵀ`) and a row sum. Forward and backward of a 32×32×32×32 → 32×16×64×64 transposed
/// convolution (`cargo run --release --example op_time`): candle's broadcast matmul, permute
/// and broadcast add 47 ms, this op 18 ms.
#[derive(Clone, Copy)]
pub(crate) struct Pointwise {
    pub up: bool,
}

/// Backward of [`Pointwise`]: inputs `(x, weight, dy)`, output `[dx, dweight, dbias]` flat.
struct PointwiseBwd(Pointwise);

/// Sizes of a [`Pointwise`] op: (n, c, h, w, rows, co, A's row stride, A's column stride).
pub(crate) struct PwDims {
    // (fields private: only `Pointwise::dims` makes one, from checked layouts)
    n: usize,
    c: usize,
    hw: usize,
    w: usize,
    rows: usize,
    pub co: usize,
    a_rs: usize,
    a_cs: usize,
}

impl PwDims {
    /// The length contract of the raw kernels (O(1), before any pointer reaches gemm): `x`
    /// is `[n, c, hw]`, `a` is `rows × c`.
    fn check<T>(&self, x: &[T], a: &[T]) {
        assert_eq!(x.len(), self.n * self.c * self.hw, "pointwise: input");
        assert_eq!(a.len(), self.rows * self.c, "pointwise: weights");
    }
}

impl Pointwise {
    pub(crate) fn dims(&self, lx: &Layout, lw: &Layout) -> Result<PwDims> {
        let (n, c, h, w) = lx.shape().dims4()?;
        let (w0, w1, kh, kw) = lw.shape().dims4()?;
        let (cin, co, k) = if self.up { (w0, w1, 2) } else { (w1, w0, 1) };
        if cin != c || kh != k || kw != k {
            candle_core::bail!(
                "pointwise conv: input {:?}, weight {:?}",
                lx.shape(),
                lw.shape()
            );
        }
        let rows = co * k * k;
        let (a_rs, a_cs) = if self.up { (1, rows) } else { (c, 1) };
        Ok(PwDims {
            n,
            c,
            hw: h * w,
            w,
            rows,
            co,
            a_rs,
            a_cs,
        })
    }
    /// Output pixels per image.
    fn out_hw(&self, d: &PwDims) -> usize {
        if self.up {
            4 * d.hw
        } else {
            d.hw
        }
    }
}

pub(crate) fn pointwise_fwd<T: Float>(
    op: Pointwise,
    x: &[T],
    a: &[T],
    bias: &[T],
    d: &PwDims,
) -> Vec<T> {
    d.check(x, a);
    assert_eq!(bias.len(), d.co, "pointwise: bias for {} channels", d.co);
    let ohw = op.out_hw(d);
    let fill = |out: &mut [MaybeUninit<T>]| {
        let mut images: Vec<_> = out.chunks_mut(d.co * ohw).collect();
        super::team::map_mut_init(
            &mut images,
            || vec![T::default(); if op.up { d.rows * d.hw } else { 0 }],
            |tmp, i, o| {
                let (o, xn) = (&mut **o, &x[i * d.c * d.hw..(i + 1) * d.c * d.hw]);
                let dst = if op.up {
                    tmp.as_mut_ptr()
                } else {
                    o.as_mut_ptr() as *mut T
                };
                // SAFETY: dst is [rows, hw] (tmp, or this image's output when rows = co); A is
                // [rows, c] with the given strides; x_n is [c, hw].
                unsafe {
                    gemm_into(
                        (d.rows, d.hw, d.c),
                        (dst, d.hw, 1),
                        false,
                        (a.as_ptr(), d.a_rs, d.a_cs),
                        (xn.as_ptr(), d.hw, 1),
                    )
                };
                if !op.up {
                    for (plane, &b) in o.chunks_exact_mut(d.hw).zip(bias) {
                        // SAFETY: the gemm above wrote this image's [co, hw] output
                        plane
                            .iter_mut()
                            .for_each(|v| unsafe { *v.assume_init_mut() += b });
                    }
                    return;
                }
                // depth-to-space: row o·4 + ky·2 + kx, pixel (y, x) → (2y + ky, 2x + kx)
                let (w, ow) = (d.w, 2 * d.w);
                for (r, src) in tmp.chunks_exact(d.hw).enumerate() {
                    let (oc, ky, kx) = (r / 4, (r / 2) % 2, r % 2);
                    let plane = &mut o[oc * ohw..(oc + 1) * ohw];
                    for (y, srow) in src.chunks_exact(w).enumerate() {
                        let drow = &mut plane[(2 * y + ky) * ow..(2 * y + ky + 1) * ow];
                        for (xx, &v) in srow.iter().enumerate() {
                            drow[2 * xx + kx].write(v + bias[oc]);
                        }
                    }
                }
            },
        );
    };
    // SAFETY: per image, the gemm writes all [co, hw] outputs (1×1), or the depth-to-space
    // writes each output pixel from one of the co·4 rows (transposed conv).
    unsafe { written(d.n * d.co * ohw, fill) }
}

pub(crate) fn pointwise_bwd<T: Float>(
    op: Pointwise,
    x: &[T],
    a: &[T],
    dy: &[T],
    d: &PwDims,
) -> Vec<T> {
    d.check(x, a);
    assert_eq!(dy.len(), d.n * d.co * op.out_hw(d), "pointwise: dy");
    let ohw = op.out_hw(d);
    let xlen = d.n * d.c * d.hw;
    let fill = |out: &mut [MaybeUninit<T>]| {
        let (dx, rest) = out.split_at_mut(xlen);
        // one (dA, db) per image, added in image order: independent of how the region is split
        let mut images: Vec<_> = dx.chunks_mut(d.c * d.hw).collect();
        let per_image: Vec<(Vec<T>, Vec<T>)> = super::team::map_mut_init(
            &mut images,
            || vec![T::default(); if op.up { d.rows * d.hw } else { 0 }],
            |g, i, dxn| {
                let xn = &x[i * d.c * d.hw..(i + 1) * d.c * d.hw];
                let dyn_ = &dy[i * d.co * ohw..(i + 1) * d.co * ohw];
                let (mut da, mut db) = (vec![T::default(); a.len()], vec![T::default(); d.co]);
                if op.up {
                    // space-to-depth of dy: the inverse of the forward's scatter
                    let (w, ow) = (d.w, 2 * d.w);
                    for (r, dst) in g.chunks_exact_mut(d.hw).enumerate() {
                        let (oc, ky, kx) = (r / 4, (r / 2) % 2, r % 2);
                        let plane = &dyn_[oc * ohw..(oc + 1) * ohw];
                        for (y, drow) in dst.chunks_exact_mut(w).enumerate() {
                            let srow = &plane[(2 * y + ky) * ow..(2 * y + ky + 1) * ow];
                            for (xx, v) in drow.iter_mut().enumerate() {
                                *v = srow[2 * xx + kx];
                            }
                        }
                    }
                }
                let gn: &[T] = if op.up { g } else { dyn_ };
                for (r, row) in gn.chunks_exact(d.hw).enumerate() {
                    let oc = if op.up { r / 4 } else { r };
                    db[oc] += row.iter().fold(T::default(), |s, &v| s + v);
                }
                // SAFETY: dx_n is [c, hw]; Aᵀ is A read with swapped strides; g_n is
                // [rows, hw]; dA has A's layout and belongs to this image.
                unsafe {
                    gemm_into(
                        (d.c, d.hw, d.rows),
                        (dxn.as_mut_ptr() as *mut T, d.hw, 1),
                        false,
                        (a.as_ptr(), d.a_cs, d.a_rs),
                        (gn.as_ptr(), d.hw, 1),
                    );
                    gemm_into(
                        (d.rows, d.c, d.hw),
                        (da.as_mut_ptr(), d.a_rs, d.a_cs),
                        false,
                        (gn.as_ptr(), d.hw, 1),
                        (xn.as_ptr(), 1, d.hw),
                    );
                }
                (da, db)
            },
        );
        let (mut da, mut db) = (vec![T::default(); a.len()], vec![T::default(); d.co]);
        for (pa, pb) in &per_image {
            da.iter_mut().zip(pa).for_each(|(p, q)| *p += *q);
            db.iter_mut().zip(pb).for_each(|(p, q)| *p += *q);
        }
        for (o, &v) in rest.iter_mut().zip(da.iter().chain(&db)) {
            o.write(v);
        }
    };
    // SAFETY: each image's gemm writes its dx block without reading it (images cover dx);
    // dA and db fill the rest.
    unsafe { written(xlen + a.len() + d.co, fill) }
}

impl candle_core::CustomOp3 for Pointwise {
    fn name(&self) -> &'static str {
        if self.up {
            "conv_transpose2x2"
        } else {
            "conv1x1"
        }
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
        let d = self.dims(l1, l2)?;
        let k = if self.up { 2 } else { 1 };
        let shape = Shape::from((d.n, d.co, d.hw / d.w * k, d.w * k));
        let out = float_op!(self.name(), [(s1, l1), (s2, l2), (s3, l3)], |v| {
            pointwise_fwd(*self, v[0], v[1], v[2], &d)
        });
        Ok((out, shape))
    }
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let flat = x.apply_op3_no_bwd(w, &grad.contiguous()?, &PointwiseBwd(*self))?;
        let (xl, wl) = (x.elem_count(), w.elem_count());
        Ok((
            Some(flat.narrow(0, 0, xl)?.reshape(x.shape())?),
            Some(flat.narrow(0, xl, wl)?.reshape(w.shape())?),
            Some(flat.narrow(0, xl + wl, b.elem_count())?),
        ))
    }
}

impl candle_core::CustomOp3 for PointwiseBwd {
    fn name(&self) -> &'static str {
        "pointwise_bwd"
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
        let d = self.0.dims(l1, l2)?;
        let len = l1.shape().elem_count() + l2.shape().elem_count() + d.co;
        let out = float_op!("pointwise_bwd", [(s1, l1), (s2, l2), (s3, l3)], |v| {
            pointwise_bwd(self.0, v[0], v[1], v[2], &d)
        });
        Ok((out, Shape::from(len)))
    }
}

fn pointwise(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>, up: bool) -> Result<Tensor> {
    let co = weight.dim(if up { 1 } else { 0 })?;
    let bias = match bias {
        Some(b) => b.clone(),
        None => Tensor::zeros(co, x.dtype(), x.device())?,
    };
    x.contiguous()?
        .apply_op3(&weight.contiguous()?, &bias.contiguous()?, Pointwise { up })
}

/// 1×1 convolution with optional bias: `weight [co, c, 1, 1]`.
pub fn conv1x1(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    pointwise(x, weight, bias, false)
}

/// 2×2 transposed convolution, stride 2: `weight [c, co, 2, 2]` (candle / ONNX layout).
pub fn conv_transpose2x2(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    pointwise(x, weight, bias, true)
}

/// Space-to-depth by 2 of `[n, c, h, w]`: `[n, 4c, h/2, w/2]`, output channel `c·4 + ky·2 +
/// kx` holding pixel `(2y + ky, 2x + kx)` (ONNX `SpaceToDepth` orders blocks first; this order
/// is the one that makes a 2×2 stride-2 convolution's weight `[co, c, 2, 2]` a 1×1 one's
/// `[co, 4c]` as it is stored).
pub fn space_to_depth2(x: &Tensor) -> Result<Tensor> {
    let (n, c, h, w) = x.dims4()?;
    x.reshape((n, c, h / 2, 2, w / 2, 2))?
        .permute((0, 1, 3, 5, 2, 4))?
        .contiguous()?
        .reshape((n, c * 4, h / 2, w / 2))
}

/// [`space_to_depth2`] of a plain `[n, c, h, w]` buffer (the training tape's).
pub(crate) fn space_to_depth2_slice<T: Copy>(
    x: &[T],
    (n, c, h, w): (usize, usize, usize, usize),
) -> Vec<T> {
    assert_eq!(x.len(), n * c * h * w, "space_to_depth2: input");
    let (oh, ow) = (h / 2, w / 2);
    let mut out = Vec::with_capacity(x.len());
    for plane in x.chunks_exact(h * w) {
        for ky in 0..2 {
            for kx in 0..2 {
                for y in 0..oh {
                    let row = &plane[(2 * y + ky) * w..(2 * y + ky + 1) * w];
                    out.extend((0..ow).map(|xx| row[2 * xx + kx]));
                }
            }
        }
    }
    out
}

/// 2×2 convolution, stride 2, with optional bias: `weight [co, c, 2, 2]` (candle / ONNX
/// layout), run as [`space_to_depth2`] and [`conv1x1`] (the rearrangement is a copy of the
/// input, which a stem reads once).
pub fn conv2x2_stride2(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let (co, c, _, _) = weight.dims4()?;
    conv1x1(
        &space_to_depth2(x)?,
        &weight.reshape((co, c * 4, 1, 1))?,
        bias,
    )
}
