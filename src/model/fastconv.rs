//! Fast CPU kernels for the UNet's training and inference, as candle custom ops.
//!
//! candle 0.11's CPU `conv2d` runs at 1–3 % of this CPU's peak, and its input gradient goes
//! through a naive `conv_transpose2d` loop. Every op here is a few calls of the `gemm` crate
//! (candle's own matrix multiply) on cache-sized tiles, one tile per rayon task, plus a cheap
//! linear rearrangement, with an explicit backward:
//!
//! - 3×3 conv, padding 1 ([`conv3x3`]): per (image, band of rows), im2col of the band (a block
//!   that stays in L2) × weights, written straight into the NCHW output; the input gradient is
//!   the same kernel with the weights turned 180°, the weight gradient `dy × im2colᵀ` summed
//!   per task;
//! - 1×1 conv and 2×2 stride-2 transposed conv ([`conv1x1`], [`conv_transpose2x2`]): one
//!   matmul per image (plus depth-to-space for the transposed conv);
//! - 2×2 max-pool ([`max_pool2x2`]) and training-mode batch norm + ReLU ([`bn_relu_train`]):
//!   single passes with closed-form backwards, loops the compiler vectorises.
//!
//! Each op is checked against candle's reference op (forward and gradients) and by finite
//! differences in `tests/gradcheck.rs`; the measured times that chose each kernel are in its
//! doc comment and the README ("Training speed").

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use std::mem::MaybeUninit;

/// Shape of a `[n, c, h, w]` image batch.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Geom {
    pub n: usize,
    pub c: usize,
    pub h: usize,
    pub w: usize,
}

/// Element types the kernels run on: f32 for training and inference, f64 for the
/// finite-difference gradient checks.
pub(crate) trait Float:
    Copy
    + Default
    + Send
    + Sync
    + Into<f64>
    + PartialOrd
    + std::ops::AddAssign
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + 'static
{
    fn from_f64(v: f64) -> Self;
    /// The storage's values when they are of this type.
    fn slice(s: &CpuStorage) -> Option<&[Self]>;
}
impl Float for f32 {
    fn from_f64(v: f64) -> Self {
        v as f32
    }
    fn slice(s: &CpuStorage) -> Option<&[Self]> {
        match s {
            CpuStorage::F32(v) => Some(v),
            _ => None,
        }
    }
}
impl Float for f64 {
    fn from_f64(v: f64) -> Self {
        v
    }
    fn slice(s: &CpuStorage) -> Option<&[Self]> {
        match s {
            CpuStorage::F64(v) => Some(v),
            _ => None,
        }
    }
}

/// A raw pointer that may cross to rayon's workers: every task writes a disjoint region.
#[derive(Clone, Copy)]
struct SendPtr<T>(*mut T);
unsafe impl<T> Send for SendPtr<T> {}
unsafe impl<T> Sync for SendPtr<T> {}

/// `dst[m×n] (+)= lhs[m×k] × rhs[k×n]`, every matrix given by (pointer, row stride, column
/// stride), on the calling thread: the callers run one
/// tile per rayon task, so gemm's own threading would only contend with them.
///
/// # Safety
/// The pointers must cover the strided extents and `dst` must not alias the operands.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_into<T: Float>(
    (m, n, k): (usize, usize, usize),
    (dst, dst_rs, dst_cs): (*mut T, usize, usize),
    accumulate: bool,
    (lhs, lhs_rs, lhs_cs): (*const T, usize, usize),
    (rhs, rhs_rs, rhs_cs): (*const T, usize, usize),
) {
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            dst_cs as isize,
            dst_rs as isize,
            accumulate,
            lhs,
            lhs_cs as isize,
            lhs_rs as isize,
            rhs,
            rhs_cs as isize,
            rhs_rs as isize,
            T::from_f64(1.0),
            T::from_f64(1.0),
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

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
    use rayon::prelude::*;
    let hw = g.h * g.w;
    let k = g.c * 3;
    let (tr, tiles, stride) = tiling(g);
    let wk = weights_by_ky(wm, co, g.c);
    let mut out = Vec::with_capacity(g.n * co * hw);
    let dst = SendPtr(out.spare_capacity_mut().as_mut_ptr() as *mut T);
    (0..g.n * tiles).into_par_iter().for_each_init(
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
/// [`conv3x3_fwd`], each rayon task accumulating its own sums; the partial sums are added at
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
    use rayon::prelude::*;
    let hw = g.h * g.w;
    let k = g.c * 3;
    let (tr, tiles, stride) = tiling(g);
    // One partial sum per image, added in image order: the result must not depend on how
    // rayon splits the work (a fold's pieces follow work stealing, and a float sum its order).
    let partials: Vec<Vec<T>> = (0..g.n)
        .into_par_iter()
        .map_init(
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
        )
        .collect();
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

fn contiguous<'a, T>(v: &'a [T], l: &Layout) -> Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("fastconv: input must be contiguous"),
    }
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

/// The contiguous slices of storages that all hold `T`.
fn float_slices<'a, T: Float>(
    name: &str,
    all: &[(&'a CpuStorage, &'a Layout)],
) -> Result<Vec<&'a [T]>> {
    all.iter()
        .map(|(s, l)| match T::slice(s) {
            Some(v) => contiguous(v, l),
            None => candle_core::bail!("{name}: inputs must all have one float type"),
        })
        .collect()
}

/// Run `$body` on the slices `$v` of every storage (all f32 or all f64) and wrap its `Vec`
/// in a storage of the same type: the one place the ops below dispatch on the element type.
macro_rules! float_op {
    ($name:expr, [$(($s:expr, $l:expr)),+], |$v:ident| $body:expr) => {{
        let all: Vec<(&CpuStorage, &Layout)> = vec![$(($s, $l)),+];
        match all[0].0 {
            CpuStorage::F32(_) => {
                let $v = float_slices::<f32>($name, &all)?;
                CpuStorage::F32($body)
            }
            CpuStorage::F64(_) => {
                let $v = float_slices::<f64>($name, &all)?;
                CpuStorage::F64($body)
            }
            _ => candle_core::bail!("{}: f32 or f64 only", $name),
        }
    }};
}

/// [`float_op`] for the convolutions: `$parts` are the input slices with their channel counts
/// (all storages but the last), `$last` the last storage's slice.
macro_rules! dispatch {
    ($name:expr, [$(($s:expr, $l:expr)),+], |$parts:ident, $last:ident| $body:expr) => {{
        let layouts: Vec<&Layout> = vec![$($l),+];
        float_op!($name, [$(($s, $l)),+], |v| {
            let (inputs, last) = v.split_at(v.len() - 1);
            let $last = last[0];
            let mut $parts = vec![];
            for (x, l) in inputs.iter().zip(&layouts) {
                $parts.push((*x, l.shape().dims4()?.1));
            }
            $body
        })
    }};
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
    n: usize,
    c: usize,
    hw: usize,
    w: usize,
    rows: usize,
    pub co: usize,
    a_rs: usize,
    a_cs: usize,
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
    use rayon::prelude::*;
    let ohw = op.out_hw(d);
    let fill = |out: &mut [MaybeUninit<T>]| {
        out.par_chunks_mut(d.co * ohw)
            .zip(x.par_chunks(d.c * d.hw))
            .for_each_init(
                || vec![T::default(); if op.up { d.rows * d.hw } else { 0 }],
                |tmp, (o, xn)| {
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
    use rayon::prelude::*;
    let ohw = op.out_hw(d);
    let xlen = d.n * d.c * d.hw;
    let fill = |out: &mut [MaybeUninit<T>]| {
        let (dx, rest) = out.split_at_mut(xlen);
        // one (dA, db) per image, added in image order: independent of rayon's splits
        let per_image: Vec<(Vec<T>, Vec<T>)> = dx
            .par_chunks_mut(d.c * d.hw)
            .zip(x.par_chunks(d.c * d.hw))
            .zip(dy.par_chunks(d.co * ohw))
            .map_init(
                || vec![T::default(); if op.up { d.rows * d.hw } else { 0 }],
                |g, ((dxn, xn), dyn_)| {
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
            )
            .collect();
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

/// Batch statistics of the last training-mode [`bn_relu_train`] call: per-channel mean and
/// biased variance, for the running-statistics update.
pub type BatchStats = Arc<Mutex<Option<(Vec<f64>, Vec<f64>)>>>;

use std::sync::{Arc, Mutex};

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
    use rayon::prelude::*;
    let m = (n * hw) as f64;
    let plane = |i: usize, ch: usize| &x[(i * c + ch) * hw..(i * c + ch + 1) * hw];
    (0..c)
        .into_par_iter()
        .map(|ch| {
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
        })
        .unzip()
}

/// A `len`-element vector that `fill` writes in full, without zeroing it first as `vec![0;
/// len]` does: that is one more pass over every activation. Batch norm + ReLU on
/// 32×16×64×64 (interleaved A/B, fastest of 25): forward 1.34–1.39 → 1.01–1.07 ms, backward
/// 1.3–1.4 → 0.95 ms.
///
/// # Safety
/// `fill` must initialise every element of the slice it is given.
unsafe fn written<T>(len: usize, fill: impl FnOnce(&mut [MaybeUninit<T>])) -> Vec<T> {
    let mut v = Vec::with_capacity(len);
    fill(&mut v.spare_capacity_mut()[..len]);
    // SAFETY: the caller's promise: `fill` initialised all `len` elements.
    unsafe { v.set_len(len) };
    v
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
    use rayon::prelude::*;
    let (mean, var) = channel_stats(x, n, c, hw);
    let fill = |y: &mut [MaybeUninit<T>]| {
        y.par_chunks_mut(hw).enumerate().for_each(|(nc, dst)| {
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
    use rayon::prelude::*;
    let (gamma, mean, var, eps) = (&op.gamma, &op.mean, &op.var, op.eps);
    let m = (n * hw) as f64;
    let inv: Vec<f64> = var.iter().map(|v| 1.0 / (v + eps).sqrt()).collect();
    let affine = |ch: usize| bn_affine::<T>(gamma[ch], op.beta[ch], mean[ch], var[ch], eps);
    // per channel: dbeta = Σ g, dgamma = Σ g·x̂, with g = dy·[ReLU passed]; sums in T within
    // a plane (vectorised), in f64 across planes
    let zero = T::default();
    let (dbeta, dgamma): (Vec<f64>, Vec<f64>) = (0..c)
        .into_par_iter()
        .map(|ch| {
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
        })
        .unzip();
    let fill = |out: &mut [MaybeUninit<T>]| {
        let (dx, rest) = out.split_at_mut(x.len());
        dx.par_chunks_mut(hw).enumerate().for_each(|(nc, dst)| {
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
    use rayon::prelude::*;
    assert!(
        h.is_multiple_of(2) && w.is_multiple_of(2),
        "max_pool2x2: {h}×{w} is not even"
    );
    let fill = |out: &mut [MaybeUninit<T>]| {
        out.par_chunks_mut(h * w / 4)
            .zip(x.par_chunks(h * w))
            .for_each(|(o, xp)| {
                pool_windows(xp, (h, w), |oi, _, v| {
                    o[oi].write(v);
                })
            })
    };
    // SAFETY: every output pixel of every plane is one pooling window's maximum.
    unsafe { written(x.len() / 4, fill) }
}

pub(crate) fn pool_bwd<T: Float + PartialOrd>(x: &[T], dy: &[T], h: usize, w: usize) -> Vec<T> {
    use rayon::prelude::*;
    let mut dx = vec![T::default(); x.len()];
    dx.par_chunks_mut(h * w)
        .zip(x.par_chunks(h * w))
        .zip(dy.par_chunks(h * w / 4))
        .for_each(|((d, xp), g)| pool_windows(xp, (h, w), |oi, xi, _| d[xi] = g[oi]));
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
