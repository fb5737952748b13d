//! The albedo's detail put back after the kernel head: a per-frame model's last step when
//! [`ModelConfig::albedo_detail`] is set.
//!
//! A kernel head outputs a convex combination of the frame's noisy samples, so texture that
//! only the albedo shows clearly (brick mortar, floor tiles, wood grain) is averaged with its
//! neighbours wherever the kernel is wide. The head's own kernels also filter the albedo
//! `a` (the input's `albedo` feature, linear), giving `t`: what the filter made of the
//! texture. With `s` the head's output in linear radiance and one more logit per pixel,
//!
//! `o = s · (1 + g · (r − 1))`,  `r = (a + ε) / (t + ε)`,  `g = σ(logit)`,  ε = [`DETAIL_EPS`],
//!
//! with `a` clamped at 0 before it is filtered (as the data reader does), so `t ≥ 0` and the
//! ratio stays finite on any input.
//! returned in the transformed space as the head's (`ln(1 + o)` for `log1p`). Where the
//! irradiance is smooth over the kernel, `s ≈ E · t` and `s · r ≈ E · a`: the texture is
//! back at full resolution. `g` lets the network choose per pixel between the filtered
//! output (`g = 0`) and the remodulated one (`g = 1`), so it can refuse the ratio where the
//! 1-spp albedo is speckled or the irradiance is not smooth. Demodulation (`--transform
//! demod`) divides before filtering instead, which loses 1.0–1.5 dB on 1-spp aux
//! (docs/experiments.md, "Both families' front"); this divides after, with a learned weight.
//!
//! Two implementations with the same numbers, as for the kernel head: [`apply_tensor`] on
//! candle's ops (autograd: the `Kernels::Candle` training path and inference) and
//! [`forward`] / [`backward`] on f32 buffers for the hand-written training step, checked
//! against it in `tests/gradcheck.rs`. The ONNX form (the head's filter run on rgb and
//! albedo concatenated, then Slice, Add, Div, Sigmoid, Mul, Log) is in `onnx::export`.

use candle_core::{Result, Tensor};

use super::recurrent::sigmoid;
use super::{kernel_head, ModelConfig};

/// ε of the ratio `(a + ε) / (t + ε)`: keeps it finite where the albedo is black (sky,
/// emitters) and near 1 where both are dark.
pub const DETAIL_EPS: f32 = 0.02;

/// The albedo of the network input `x` (N×C×HW), clamped at 0: N×3×HW.
pub fn albedo_of(cfg: &ModelConfig, x: &[f32], n: usize, hw: usize) -> Vec<f32> {
    let (c, a0) = (cfg.in_channels(), albedo_channel(cfg));
    (0..n)
        .flat_map(|i| x[(i * c + a0) * hw..(i * c + a0 + 3) * hw].iter())
        .map(|v| v.max(0.0))
        .collect()
}

/// First input channel of the albedo the detail reads.
pub fn albedo_channel(cfg: &ModelConfig) -> usize {
    cfg.albedo_channel()
        .expect("an albedo-detail model has the albedo feature (validated)")
}

/// The ratio `r = (a + ε) / (t + ε)` of the albedo `a` (clamped at 0) to its filtered `t`.
#[inline]
pub fn ratio(a: f32, t: f32) -> f32 {
    (a.max(0.0) + DETAIL_EPS) / (t + DETAIL_EPS)
}

/// The output in linear space, `o = s · (1 + g · (r − 1))`, from the head's `s`, the
/// [`ratio`] `r` and `g = σ(logit)`.
#[inline]
pub fn remodulated(s: f32, r: f32, g: f32) -> f32 {
    s * (1.0 + g * (r - 1.0))
}

/// What [`backward`] needs of [`forward`].
#[derive(Debug, Clone)]
pub struct Fwd {
    /// The head's output in linear space, the filtered albedo, the ratio `r`, N×3×HW each.
    s: Vec<f32>,
    t: Vec<f32>,
    r: Vec<f32>,
    /// σ(logit), N×HW.
    sig: Vec<f32>,
    /// The output in linear space, N×3×HW.
    o: Vec<f32>,
}

/// The detail on f32 buffers: `y` the head's output (N×3×HW, transformed), `t` the head's
/// filter applied to the albedo (N×3×HW, linear), `logit` N×HW, `x` the network's input
/// (N×C×HW). Returns the output (N×3×HW, transformed).
pub fn forward(
    cfg: &ModelConfig,
    y: &[f32],
    t: &[f32],
    logit: &[f32],
    x: &[f32],
    n: usize,
    hw: usize,
) -> (Vec<f32>, Fwd) {
    let log = kernel_head::log_space(cfg.transform);
    let c = cfg.in_channels();
    let a0 = albedo_channel(cfg);
    let s: Vec<f32> = y
        .iter()
        .map(|&v| if log { v.exp() - 1.0 } else { v })
        .collect();
    let sig: Vec<f32> = logit.iter().map(|&v| sigmoid(v)).collect();
    let mut r = vec![0.0; n * 3 * hw];
    let mut o = vec![0.0; n * 3 * hw];
    for i in 0..n {
        let a = &x[(i * c + a0) * hw..(i * c + a0 + 3) * hw];
        for (k, &av) in a.iter().enumerate() {
            let (q, j) = (i * 3 * hw + k, i * hw + k % hw);
            r[q] = ratio(av, t[q]);
            o[q] = remodulated(s[q], r[q], sig[j]);
        }
    }
    let out = o
        .iter()
        .map(|&v| if log { v.max(0.0).ln_1p() } else { v })
        .collect();
    (
        out,
        Fwd {
            s,
            t: t.to_vec(),
            r,
            sig,
            o,
        },
    )
}

/// Gradients of [`forward`]'s inputs from the output's: (d head output N×3×HW, d filtered
/// albedo N×3×HW, d logit N×HW). The albedo is data: no gradient flows into it.
pub fn backward(
    cfg: &ModelConfig,
    dout: &[f32],
    f: &Fwd,
    n: usize,
    hw: usize,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let log = kernel_head::log_space(cfg.transform);
    let mut dy = vec![0.0; n * 3 * hw];
    let mut dt = vec![0.0; n * 3 * hw];
    let mut dl = vec![0.0; n * hw];
    for i in 0..n {
        for k in 0..3 * hw {
            let (q, j) = (i * 3 * hw + k, i * hw + k % hw);
            // d out / d o (log: out = ln(1 + o)), d s / d y (log: s = e^y − 1)
            let g = if log {
                dout[q] / (1.0 + f.o[q].max(0.0))
            } else {
                dout[q]
            };
            let m = 1.0 + f.sig[j] * (f.r[q] - 1.0);
            let ds_dy = if log { 1.0 + f.s[q] } else { 1.0 };
            dy[q] = g * m * ds_dy;
            // d r / d t = −r / (t + ε)
            dt[q] = -g * f.s[q] * f.sig[j] * f.r[q] / (f.t[q] + DETAIL_EPS);
            dl[j] += g * f.s[q] * (f.r[q] - 1.0) * f.sig[j] * (1.0 - f.sig[j]);
        }
    }
    (dy, dt, dl)
}

/// The detail on candle tensors (any dtype, differentiable): `y` N×3×H×W (the head's
/// output), `t` N×3×H×W (the filtered albedo), `logit` N×1×H×W, `x` the network's input.
pub fn apply_tensor(
    cfg: &ModelConfig,
    y: &Tensor,
    t: &Tensor,
    logit: &Tensor,
    x: &Tensor,
) -> Result<Tensor> {
    let log = kernel_head::log_space(cfg.transform);
    let eps = f64::from(DETAIL_EPS);
    let a = x.narrow(1, albedo_channel(cfg), 3)?.relu()?;
    let s = kernel_head::linear_tensor(y, log)?;
    let r = (a.affine(1.0, eps)? / t.affine(1.0, eps)?)?;
    let g = candle_nn::ops::sigmoid(logit)?;
    let m = r.affine(1.0, -1.0)?.broadcast_mul(&g)?.affine(1.0, 1.0)?;
    kernel_head::transformed_tensor((s * m)?, log)
}

/// The network's output from its last convolution's N×(L+1)×H×W output for an albedo-detail
/// model: the head's filter on the first L channels, applied to the frame (`head`) and to
/// the albedo (the fast f32 form, or candle's ops when `reference`), then the detail.
pub fn head_then_detail(
    cfg: &ModelConfig,
    all: &Tensor,
    x: &Tensor,
    reference: bool,
    head: impl FnOnce(&Tensor) -> Result<Tensor>,
) -> Result<Tensor> {
    let l = all.dim(1)? - 1;
    let logits = all.narrow(1, 0, l)?.contiguous()?;
    let logit = all.narrow(1, l, 1)?.contiguous()?;
    let y = head(&logits)?;
    let a = x.narrow(1, albedo_channel(cfg), 3)?.relu()?.contiguous()?;
    let t = if reference {
        kernel_head::reference_linear(cfg, &logits, &a)?
    } else {
        kernel_head::apply_linear(cfg, &logits, &a)?
    };
    apply_tensor(cfg, &y, &t, &logit, x)
}
