//! 3×3 convolution, stride 1, zero padding 1: forward, input and weight gradients.

use candle_core::{CpuStorage, Layout, Result, Shape, Tensor};

use super::gemm::{gemm_into, SendPtr};
use super::{float_slices, Float, Geom};

/// Image rows per tile, so that a tile's block of shifted rows (`c·3 × (rows + 2)·w` values)
/// stays near `TILE_VALUES` and lives in L2 (2 MiB per core here) while gemm reads it.
const TILE_VALUES: usize = 64 * 1024;

fn tile_rows(c: usize, h: usize, w: usize) -> usize {
    (TILE_VALUES / (c * 3 * w)).saturating_sub(2).clamp(1, h)
}

/// Rows `first..first + d.len() / w` of one channel plane `src [h, w]`, shifted left by
/// `kx − 1` columns, into `d`; rows outside the image and the column shifted in from outside
/// are zero (padding 1). One contiguous copy for the whole band, then the wrapped column is
/// zeroed.
fn shifted_band<T: Float>(src: &[T], (h, w): (usize, usize), first: isize, kx: usize, d: &mut [T]) {
    let zero = T::default();
    let rows = (d.len() / w) as isize;
    let y0 = (-first).clamp(0, rows) as usize;
    let y1 = (h as isize - first).clamp(0, rows) as usize;
    d[..y0 * w].fill(zero);
    d[y1 * w..].fill(zero);
    if y1 <= y0 {
        return;
    }
    let d = &mut d[y0 * w..y1 * w];
    let len = d.len() as isize;
    let start = (first + y0 as isize) * w as isize + kx as isize - 1;
    let (lo, hi) = (start.max(0), (start + len).min((h * w) as isize));
    let off = (lo - start) as usize;
    d[off..off + (hi - lo) as usize].copy_from_slice(&src[lo as usize..hi as usize]);
    if off > 0 {
        d[0] = zero;
    }
    if hi - start < len {
        d[len as usize - 1] = zero;
    }
    match kx {
        0 => d.iter_mut().step_by(w).for_each(|v| *v = zero),
        2 => d.iter_mut().skip(w - 1).step_by(w).for_each(|v| *v = zero),
        _ => {}
    }
}

/// The tile buffer of a convolution: for image rows `r0..r0 + rows`, row `ci·3 + kx` holds
/// image rows `r0 − 1 .. r0 + rows + 1` of input channel `ci` shifted by `kx − 1` (stride
/// `stride` between buffer rows). The vertical taps need no copy of their own: tap `ky` is the
/// view starting `ky·w` further on, so this is 3 copies of the input where im2col makes 9.
/// The input comes in channel blocks (`(data [n, c_i, h, w], c_i)`, concatenated along
/// channels), so a convolution of a concatenation never materialises it.
#[allow(clippy::too_many_arguments)]
fn shifted_rows<T: Float>(
    parts: &[(&[T], usize)],
    n: usize,
    g: Geom,
    r0: usize,
    rows: usize,
    stride: usize,
    buf: &mut [T],
) {
    let hw = g.h * g.w;
    let len = (rows + 2) * g.w;
    let mut ci = 0;
    for &(x, c) in parts {
        for i in 0..c {
            let src = &x[(n * c + i) * hw..(n * c + i + 1) * hw];
            for kx in 0..3 {
                let row = (ci + i) * 3 + kx;
                let d = &mut buf[row * stride..row * stride + len];
                shifted_band(src, (g.h, g.w), r0 as isize - 1, kx, d);
            }
        }
        ci += c;
    }
}

/// `[co, c, 3, 3]` → `[3 (ky), co, c·3]` (column `ci·3 + kx`): one matrix per vertical tap.
fn weights_by_ky<T: Float>(w: &[T], co: usize, c: usize) -> Vec<T> {
    let mut out = vec![T::default(); w.len()];
    for o in 0..co {
        for i in 0..c {
            for ky in 0..3 {
                for kx in 0..3 {
                    out[(ky * co + o) * c * 3 + i * 3 + kx] = w[((o * c + i) * 3 + ky) * 3 + kx];
                }
            }
        }
    }
    out
}

/// Tiles of a convolution over `g`: (rows per tile, tiles per image, buffer row stride).
fn tiling(g: Geom) -> (usize, usize, usize) {
    let tr = tile_rows(g.c, g.h, g.w);
    (tr, g.h.div_ceil(tr), (tr + 2) * g.w)
}

/// The length contract of the raw 3×3 kernels, checked in O(1) before any pointer reaches
/// gemm: the parts' channels add up to `g.c` and each holds `n × c_part × h × w` values.
fn check_parts<T>(parts: &[(&[T], usize)], g: Geom) {
    let hw = g.h * g.w;
    assert!(
        g.h > 0 && g.w > 0 && g.n > 0,
        "conv3x3: empty geometry {g:?}"
    );
    assert_eq!(
        parts.iter().map(|p| p.1).sum::<usize>(),
        g.c,
        "conv3x3: part channels"
    );
    for (v, c) in parts {
        assert_eq!(v.len(), g.n * c * hw, "conv3x3: a part of {c} channels");
    }
}

/// 3×3 convolution, padding 1, of `x [n, c, h, w]` (given in channel blocks) with `wm [co, c,
/// 3, 3]` into `[n, co, h, w]`.
///
/// Per (image, band of rows): the band's [`shifted_rows`] buffer, then three gemms (one per
/// vertical tap, `k = 3c`) accumulating straight into the NCHW output (row stride `h·w`):
/// no batch-sized buffer and no transpose afterwards. Forward, and forward + backward, on a
/// 32×16×64×64 batch, 16 → 16 channels (`cargo run --release --example op_time`): the
/// whole-batch im2col, candle matmul and transpose this replaced, 35 and 156 ms (col2im for
/// the input gradient); per-band im2col (9 shifted copies, one gemm with `k = 9c`), 6–8 and
/// 37–43 ms; this kernel, 5.6 and 27 ms.
pub(crate) fn conv3x3_fwd<T: Float>(
    parts: &[(&[T], usize)],
    wm: &[T],
    g: Geom,
    co: usize,
) -> Vec<T> {
    check_parts(parts, g);
    assert_eq!(
        wm.len(),
        co * g.c * 9,
        "conv3x3: weights for {co}×{}×3×3",
        g.c
    );
    let hw = g.h * g.w;
    let k = g.c * 3;
    let (tr, tiles, stride) = tiling(g);
    let wk = weights_by_ky(wm, co, g.c);
    let mut out = Vec::with_capacity(g.n * co * hw);
    let dst = SendPtr(out.spare_capacity_mut().as_mut_ptr() as *mut T);
    super::team::map_init(
        g.n * tiles,
        || vec![T::default(); k * stride],
        |buf, job| {
            let (n, t) = (job / tiles, job % tiles);
            let r0 = t * tr;
            let rows = tr.min(g.h - r0);
            let px = rows * g.w;
            shifted_rows(parts, n, g, r0, rows, stride, buf);
            let d = dst;
            for ky in 0..3 {
                // SAFETY: job (n, t) writes rows r0..r0+rows of image n, in every output
                // channel: disjoint from every other job. Tap ky reads buffer columns
                // ky·w .. ky·w + px < (rows + 2)·w ≤ stride of every buffer row.
                unsafe {
                    gemm_into(
                        (co, px, k),
                        (d.0.add(n * co * hw + r0 * g.w), hw, 1),
                        ky > 0,
                        (wk[ky * co * k..].as_ptr(), k, 1),
                        (buf[ky * g.w..].as_ptr(), stride, 1),
                    );
                }
            }
        },
    );
    // SAFETY: the jobs cover every (image, row) of every output channel, and the first tap's
    // gemm writes its block without reading it. (Not zeroing the output first: 16→16 at
    // 64×64, fastest of 9 in `op_time`, 3.7 → 3.0–3.2 ms; 16→32 at 32×32 1.8 → 1.4–1.5.)
    unsafe { out.set_len(g.n * co * hw) };
    out
}

/// The weights of the adjoint convolution: `[co, c, 3, 3]` → `[c, co, 3, 3]` with the kernel
/// turned by 180°, so that the input gradient of a 3×3 padding-1 convolution is
/// `conv3x3_fwd(dy, flip(w))`.
pub(crate) fn flip_weights<T: Float>(w: &[T], co: usize, c: usize) -> Vec<T> {
    assert_eq!(w.len(), co * c * 9, "conv3x3: weights for {co}×{c}×3×3");
    let mut out = vec![T::default(); w.len()];
    for o in 0..co {
        for i in 0..c {
            for tap in 0..9 {
                out[(i * co + o) * 9 + 8 - tap] = w[(o * c + i) * 9 + tap];
            }
        }
    }
    out
}

/// Weight gradient of the 3×3 convolution: per vertical tap `ky`, `dW_ky [co, c·3] +=
/// dy_tile [co, px] × (tap ky's view of the tile buffer)ᵀ`, tile by tile as in
/// [`conv3x3_fwd`], each image accumulating its own sums; the partial sums are added at
/// the end and put back in `[co, c, 3, 3]` order.
///
/// gemm wants the operand along `m` contiguous along `m`: given `dy`'s tile as it lies in
/// the NCHW gradient (channels `h·w` apart) or the tile buffer (`3c` rows of pixels), it
/// gathers that operand into a packed copy, once per tap. So each task transposes `dy`'s
/// tile once into pixel-major `[px, co]` and keeps `dW_ky` column-major (`[3c, co]`): gemm
/// runs with `m = co` and reads both operands in place. Weight gradient alone, batch 32,
/// median of 9 (`op_time -- 16|32|64`, ms, gathered → this): 12→16 at 64×64 5.2 → 3.4,
/// 16→16 6.5 → 4.7, 32→16 13.2 → 8.6, 32→32 at 32×32 3.9 → 3.0; 32→32 at 64×64 16.1 → 13.1,
/// 64→32 32.1 → 26.5, 64→64 at 32×32 13.9 → 10.3; 64→64 at 64×64 55 → 38.5, 128→64 102 → 85;
/// the only loss, 16→32 at 32×32, 2.0 → 2.4.
pub(crate) fn conv3x3_dw<T: Float>(
    parts: &[(&[T], usize)],
    dy: &[T],
    g: Geom,
    co: usize,
) -> Vec<T> {
    check_parts(parts, g);
    assert_eq!(
        dy.len(),
        g.n * co * g.h * g.w,
        "conv3x3: dy for {co} channels"
    );
    let hw = g.h * g.w;
    let k = g.c * 3;
    let (tr, tiles, stride) = tiling(g);
    // One partial sum per image, added in image order: the result must not depend on how
    // the region is split (which thread runs which piece varies, and a float sum's order counts).
    let partials: Vec<Vec<T>> = super::team::map_init(
        g.n,
        || {
            let buf = vec![T::default(); k * stride];
            (buf, vec![T::default(); tr * g.w * co])
        },
        |(buf, dyt), n| {
            let mut dw = vec![T::default(); 3 * k * co];
            for t in 0..tiles {
                let r0 = t * tr;
                let rows = tr.min(g.h - r0);
                let px = rows * g.w;
                shifted_rows(parts, n, g, r0, rows, stride, buf);
                let tile = &dy[n * co * hw + r0 * g.w..];
                for p0 in (0..px).step_by(16) {
                    let p1 = (p0 + 16).min(px);
                    for o in 0..co {
                        let src = &tile[o * hw + p0..o * hw + p1];
                        for (i, &v) in src.iter().enumerate() {
                            dyt[(p0 + i) * co + o] = v;
                        }
                    }
                }
                for ky in 0..3 {
                    // SAFETY: dw is this image's own [3, k, co] (dW_ky column-major); dyt
                    // is [px, co]; the buffer view is [k, px] (row stride `stride`), read
                    // transposed.
                    unsafe {
                        gemm_into(
                            (co, k, px),
                            (dw[ky * k * co..].as_mut_ptr(), 1, co),
                            true,
                            (dyt.as_ptr(), 1, co),
                            (buf[ky * g.w..].as_ptr(), 1, stride),
                        );
                    }
                }
            }
            dw
        },
    );
    let mut dwk = vec![T::default(); 3 * k * co];
    for p in &partials {
        dwk.iter_mut().zip(p).for_each(|(x, y)| *x += *y);
    }
    let mut out = vec![T::default(); co * g.c * 9];
    for o in 0..co {
        for i in 0..g.c {
            for ky in 0..3 {
                for kx in 0..3 {
                    out[((o * g.c + i) * 3 + ky) * 3 + kx] = dwk[(ky * k + i * 3 + kx) * co + o];
                }
            }
        }
    }
    out
}

/// 3×3 convolution, stride 1, zero padding 1, as a candle op: `(x, w)` (CustomOp2) or, for a
/// convolution of a channel concatenation, `(a, b, w)` (CustomOp3) without building `cat(a, b)`
/// (candle's `cat` + its backward took 113 ms on two 32×32×64×64 inputs, `op_time -- 32`).
struct Conv3x3;

/// Input gradient of [`Conv3x3`] for input channels `lo..hi`: `(dy, w)` → `dx`.
struct Conv3x3Dx {
    lo: usize,
    hi: usize,
}

/// Weight gradient of [`Conv3x3`]: `(x, dy)` or `(a, b, dy)` → `dw [co, c, 3, 3]`.
struct Conv3x3Dw;

fn conv_geom(parts: &[&Layout]) -> Result<Geom> {
    let (n, _, h, w) = parts[0].shape().dims4()?;
    let mut c = 0;
    for l in parts {
        let (ni, ci, hi, wi) = l.shape().dims4()?;
        if (ni, hi, wi) != (n, h, w) {
            candle_core::bail!(
                "conv3x3: inputs {:?} and {:?} differ",
                parts[0].shape(),
                l.shape()
            );
        }
        c += ci;
    }
    Ok(Geom { n, c, h, w })
}

fn conv_fwd_op(
    ins: &[(&CpuStorage, &Layout)],
    lw: &Layout,
    sw: &CpuStorage,
) -> Result<(CpuStorage, Shape)> {
    let g = conv_geom(&ins.iter().map(|p| p.1).collect::<Vec<_>>())?;
    let (co, c, kh, kw) = lw.shape().dims4()?;
    if c != g.c || kh != 3 || kw != 3 {
        candle_core::bail!(
            "conv3x3: input has {} channels, weights are {:?}",
            g.c,
            lw.shape()
        );
    }
    let shape = Shape::from((g.n, co, g.h, g.w));
    let out = match ins {
        [(s1, l1)] => dispatch!("conv3x3", [(*s1, *l1), (sw, lw)], |parts, w| conv3x3_fwd(
            &parts, w, g, co
        )),
        [(s1, l1), (s2, l2)] => {
            dispatch!("conv3x3", [(*s1, *l1), (*s2, *l2), (sw, lw)], |parts, w| {
                conv3x3_fwd(&parts, w, g, co)
            })
        }
        _ => candle_core::bail!("conv3x3: one or two inputs"),
    };
    Ok((out, shape))
}

fn conv_dw_op(
    ins: &[(&CpuStorage, &Layout)],
    ldy: &Layout,
    sdy: &CpuStorage,
) -> Result<(CpuStorage, Shape)> {
    let g = conv_geom(&ins.iter().map(|p| p.1).collect::<Vec<_>>())?;
    let co = ldy.shape().dims4()?.1;
    let shape = Shape::from((co, g.c, 3, 3));
    let out = match ins {
        [(s1, l1)] => dispatch!("conv3x3_dw", [(*s1, *l1), (sdy, ldy)], |parts, dy| {
            conv3x3_dw(&parts, dy, g, co)
        }),
        [(s1, l1), (s2, l2)] => dispatch!(
            "conv3x3_dw",
            [(*s1, *l1), (*s2, *l2), (sdy, ldy)],
            |parts, dy| conv3x3_dw(&parts, dy, g, co)
        ),
        _ => candle_core::bail!("conv3x3_dw: one or two inputs"),
    };
    Ok((out, shape))
}

impl candle_core::CustomOp2 for Conv3x3 {
    fn name(&self) -> &'static str {
        "conv3x3"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        conv_fwd_op(&[(s1, l1)], l2, s2)
    }
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let c = x.dim(1)?;
        let dx = grad.apply_op2_no_bwd(w, &Conv3x3Dx { lo: 0, hi: c })?;
        let dw = conv3x3_weight_grad(x, &grad)?;
        Ok((Some(dx), Some(dw)))
    }
}

impl candle_core::CustomOp3 for Conv3x3 {
    fn name(&self) -> &'static str {
        "conv3x3_cat"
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
        conv_fwd_op(&[(s1, l1), (s2, l2)], l3, s3)
    }
    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let (ca, cb) = (a.dim(1)?, b.dim(1)?);
        let da = grad.apply_op2_no_bwd(w, &Conv3x3Dx { lo: 0, hi: ca })?;
        let db = grad.apply_op2_no_bwd(
            w,
            &Conv3x3Dx {
                lo: ca,
                hi: ca + cb,
            },
        )?;
        let dw = a.apply_op3_no_bwd(b, &grad, &Conv3x3Dw)?;
        Ok((Some(da), Some(db), Some(dw)))
    }
}

impl candle_core::CustomOp2 for Conv3x3Dx {
    fn name(&self) -> &'static str {
        "conv3x3_dx"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (n, co, h, w) = l1.shape().dims4()?;
        let (co2, c, _, _) = l2.shape().dims4()?;
        if co2 != co || self.hi > c || self.lo >= self.hi {
            candle_core::bail!("conv3x3_dx: dy {:?}, weights {:?}", l1.shape(), l2.shape());
        }
        let g = Geom { n, c: co, h, w };
        let rows = self.lo * co * 9..self.hi * co * 9;
        let out_c = self.hi - self.lo;
        let out = dispatch!("conv3x3_dx", [(s1, l1), (s2, l2)], |parts, wt| {
            conv3x3_fwd(&parts, &flip_weights(wt, co, c)[rows], g, out_c)
        });
        Ok((out, Shape::from((n, out_c, h, w))))
    }
}

impl candle_core::CustomOp2 for Conv3x3Dw {
    fn name(&self) -> &'static str {
        "conv3x3_dw"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        conv_dw_op(&[(s1, l1)], l2, s2)
    }
}

impl candle_core::CustomOp3 for Conv3x3Dw {
    fn name(&self) -> &'static str {
        "conv3x3_dw_cat"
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
        conv_dw_op(&[(s1, l1), (s2, l2)], l3, s3)
    }
}

/// 3×3 convolution, stride 1, zero padding 1, no bias: `x [n, c, h, w]`, `w [co, c, 3, 3]`.
pub fn conv3x3(x: &Tensor, weight: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op2(&weight.contiguous()?, Conv3x3)
}

/// The weight gradient `[co, c, 3, 3]` of [`conv3x3`] at input `x [n, c, h, w]`, from the
/// output's gradient `dy [n, co, h, w]` (what its backward computes).
pub fn conv3x3_weight_grad(x: &Tensor, dy: &Tensor) -> Result<Tensor> {
    x.apply_op2_no_bwd(&dy.contiguous()?, &Conv3x3Dw)
}

/// `conv3x3(cat([a, b], 1), weight)` without building the concatenation.
pub fn conv3x3_cat(a: &Tensor, b: &Tensor, weight: &Tensor) -> Result<Tensor> {
    a.contiguous()?
        .apply_op3(&b.contiguous()?, &weight.contiguous()?, Conv3x3)
}
