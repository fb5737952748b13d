//! Losses: L1, HFEN (high-frequency error norm) and L2.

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

/// Phase 1 loss: α·L1 + (1−α)·HFEN (HFEN is skipped when α = 1).
pub fn phase1(out: &Tensor, target: &Tensor, alpha: f64) -> Result<Tensor> {
    let a = l1(out, target)?.affine(alpha, 0.0)?;
    if alpha >= 1.0 {
        return Ok(a);
    }
    a + hfen(out, target)?.affine(1.0 - alpha, 0.0)?
}

/// A scalar tensor as f64.
pub fn scalar(t: &Tensor) -> Result<f64> {
    t.to_dtype(DType::F64)?.to_scalar::<f64>()
}
