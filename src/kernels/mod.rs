//! Fast CPU kernels for the UNet's training and inference, as candle custom ops.
//!
//! candle 0.11's CPU `conv2d` runs at 1–3 % of this CPU's peak, and its input gradient goes
//! through a naive `conv_transpose2d` loop. Every op here is a few calls of the `gemm` crate
//! (candle's own matrix multiply) on cache-sized tiles, one tile per piece of a parallel
//! region ([`team`]), plus a cheap linear rearrangement, with an explicit backward:
//!
//! - 3×3 conv, padding 1 ([`conv3x3`]): per (image, band of rows), im2col of the band (a block
//!   that stays in L2) × weights, written straight into the NCHW output; the input gradient is
//!   the same kernel with the weights turned 180°, the weight gradient `dy × im2colᵀ` summed
//!   per task;
//! - 1×1 conv and 2×2 stride-2 transposed conv ([`conv1x1`], [`conv_transpose2x2`]): one
//!   matmul per image (plus depth-to-space for the transposed conv); the 2×2 stride-2 conv of
//!   a stem ([`conv2x2_stride2`]) is space-to-depth and the 1×1 one;
//! - 2×2 max-pool ([`max_pool2x2`]) and training-mode batch norm + ReLU ([`bn_relu_train`]):
//!   single passes with closed-form backwards, loops the compiler vectorises.
//!
//! Each op is checked against candle's reference op (forward and gradients) and by finite
//! differences in `tests/gradcheck.rs`; the measured times that chose each kernel are in its
//! doc comment and the README ("Training speed").
//!
//! One kernel family per file, its candle op wrappers and its length checks beside it:
//! [`gemm`] (the matrix multiply and every raw-pointer and uninitialised-memory primitive),
//! [`conv3x3`], [`pointwise`] (1×1 and 2×2 transposed), [`batchnorm`] (training-mode batch
//! norm + ReLU), [`pool`] (2×2 max-pool). Their references (candle's ops) and tests are in
//! `tests/gradcheck.rs`, which checks each against candle and by finite differences.

use candle_core::{CpuStorage, Layout, Result};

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

fn contiguous<'a, T>(v: &'a [T], l: &Layout) -> Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("fastconv: input must be contiguous"),
    }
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

/// The most work items one piece of a parallel region of `items` holds ([`team`]): about
/// eight pieces per thread, so that when the OS deschedules a thread (a render or a build
/// beside the training) the others take all but the one piece it is running. (rayon's
/// adaptive splitting left each of 2 threads a quarter of the region in one piece, and the
/// region's join waited for the descheduled one: docs/training.md, "Training on a busy
/// machine".) Every region writes disjoint outputs or collects per-item results in item
/// order, so the piece size changes no number.
pub(crate) fn grain(items: usize) -> usize {
    REGIONS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    items.div_ceil(8 * rayon::current_num_threads()).max(1)
}

/// Parallel regions the kernels have opened so far in this process (each ends in a join that
/// waits for its slowest piece): `examples/step_time` prints them per training step.
pub fn parallel_regions() -> usize {
    REGIONS.load(std::sync::atomic::Ordering::Relaxed)
}

static REGIONS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

pub mod batchnorm;
pub mod conv3x3;
pub mod gemm;
pub mod pointwise;
pub mod pool;
pub(crate) mod team;

pub(crate) use batchnorm::{bn_relu_bwd, bn_relu_fwd, BnReluBwd};
pub use batchnorm::{bn_relu_train, BatchStats};
pub use conv3x3::{conv3x3, conv3x3_cat, conv3x3_weight_grad};
pub(crate) use conv3x3::{conv3x3_dw, conv3x3_fwd, flip_weights};
pub(crate) use pointwise::space_to_depth2_slice;
pub use pointwise::{conv1x1, conv2x2_stride2, conv_transpose2x2, space_to_depth2};
pub(crate) use pointwise::{pointwise_bwd, pointwise_fwd, Pointwise, PwDims};
pub use pool::max_pool2x2;
pub(crate) use pool::{pool_bwd, pool_fwd};
