//! The matrix multiply every kernel runs (the `gemm` crate, candle's own, one tile per parallel
//! task) and the unsafe primitives the kernels share: a pointer that crosses to the other
//! threads, and a vector filled without zeroing it first. Every `unsafe` of the kernels is in
//! this file or states its `# Safety` beside it.

use std::mem::MaybeUninit;

use super::Float;

/// A raw pointer that may cross threads: every piece of a region writes a disjoint part.
#[derive(Clone, Copy)]
pub(crate) struct SendPtr<T: Float>(pub(crate) *mut T);
// SAFETY: only kernel element types (f32, f64: plain values) cross threads this way, and each
// task writes a region no other task touches.
unsafe impl<T: Float> Send for SendPtr<T> {}
unsafe impl<T: Float> Sync for SendPtr<T> {}

/// `dst[m×n] (+)= lhs[m×k] × rhs[k×n]`, every matrix given by (pointer, row stride, column
/// stride), on the calling thread: the callers run one
/// tile per piece of a parallel region, so gemm's own threading would only contend with them.
///
/// # Safety
/// The pointers must cover the strided extents and `dst` must not alias the operands.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn gemm_into<T: Float>(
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

/// A `len`-element vector that `fill` writes in full, without zeroing it first as `vec![0;
/// len]` does: that is one more pass over every activation. Batch norm + ReLU on
/// 32×16×64×64 (interleaved A/B, fastest of 25): forward 1.34–1.39 → 1.01–1.07 ms, backward
/// 1.3–1.4 → 0.95 ms.
///
/// # Safety
/// `fill` must initialise every element of the slice it is given.
pub(crate) unsafe fn written<T>(len: usize, fill: impl FnOnce(&mut [MaybeUninit<T>])) -> Vec<T> {
    let mut v = Vec::with_capacity(len);
    fill(&mut v.spare_capacity_mut()[..len]);
    // SAFETY: the caller's promise: `fill` initialised all `len` elements.
    unsafe { v.set_len(len) };
    v
}
