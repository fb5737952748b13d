//! The recurrent model's last step: a learned per-pixel blend of this frame's filtered output
//! with the previous frame's output warped into this one.
//!
//! A recurrent model ([`ModelConfig::recurrent`]) takes four input channels after its
//! features: the previous output warped into the current frame (`prev`, 3 channels, linear
//! radiance in, transformed as the `rgb` feature is) and the warp's validity mask (1 where the
//! previous frame saw the same surface, `crate::temporal`). The first frame of a path, a frame
//! after a cut and a still get the current noisy rgb and a zero mask. Its last 1×1
//! convolution emits one logit more than the head needs; with `s` the head's output and `p`
//! the warped previous output, both in linear (for `demod`: demodulated) radiance, the output
//! is
//!
//! `o = s + a · (p − s)`,  `a = mask · σ(logit)`,
//!
//! returned in the transformed space as the head's (`ln(1 + o)` for `log1p` / `demod`). The
//! blend is the recurrent denoisers' (Chaitanya et al. 2017's recurrent autoencoder feeds the
//! warped state back; Bálint et al. 2023 and real-time temporal filters blend the reprojected
//! history with a per-pixel weight); here the weight is learned and the trunk sees the warped
//! history and its mask, so it can also shape the kernels by it. `a` is 0 wherever the mask
//! is, so invalid history never reaches the output, and the output stays a convex
//! combination of the frame's own samples and the history.
//!
//! Two implementations with the same numbers, as for the kernel head: [`apply_tensor`] on
//! candle's ops (differentiable by autograd: the `Kernels::Candle` training path and
//! inference), and [`forward`] / [`backward`] on plain f32 buffers for the hand-written
//! training step, checked against it in `tests/gradcheck.rs`. The ONNX form (Slice, Exp,
//! Sigmoid, Mul, Add, Log) is in `onnx::export`.

use candle_core::{Result, Tensor};

use super::{kernel_head, ModelConfig};

/// Input channels a recurrent model adds after its features: the warped previous output
/// (3) and the validity mask (1).
pub const EXTRA_CHANNELS: usize = 4;

/// First input channel of the warped previous output (the mask follows its three).
pub fn prev_channel(cfg: &ModelConfig) -> usize {
    cfg.features.channels()
}

/// What [`backward`] needs of [`forward`].
#[derive(Debug, Clone)]
pub struct Fwd {
    /// The head's output and the history in linear space, N×3×HW each.
    s: Vec<f32>,
    p: Vec<f32>,
    /// σ(logit) and the mask, N×HW each.
    sig: Vec<f32>,
    mask: Vec<f32>,
    /// The blended output in linear space, N×3×HW.
    o: Vec<f32>,
}

/// Split the last convolution's N×(L+1)×HW output into the head's N×L×HW logits and the
/// blend's N×HW logit (the last channel).
pub fn split_logits(all: &[f32], n: usize, l: usize, hw: usize) -> (Vec<f32>, Vec<f32>) {
    let mut head = Vec::with_capacity(n * l * hw);
    let mut blend = Vec::with_capacity(n * hw);
    for f in all.chunks(hw * (l + 1)) {
        head.extend_from_slice(&f[..l * hw]);
        blend.extend_from_slice(&f[l * hw..]);
    }
    (head, blend)
}

/// The inverse of [`split_logits`] (for gradients).
pub fn join_logits(head: &[f32], blend: &[f32], n: usize, l: usize, hw: usize) -> Vec<f32> {
    let mut all = Vec::with_capacity(n * (l + 1) * hw);
    for i in 0..n {
        all.extend_from_slice(&head[i * l * hw..(i + 1) * l * hw]);
        all.extend_from_slice(&blend[i * hw..(i + 1) * hw]);
    }
    all
}

/// The logistic function (the blend's weight; the albedo detail's too).
pub(super) fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// The blend on f32 buffers: `y` the head's output (N×3×HW, transformed), `logit` N×HW, `x`
/// the network's input (N×C×HW, transformed). Returns the output (N×3×HW, transformed).
pub fn forward(
    cfg: &ModelConfig,
    y: &[f32],
    logit: &[f32],
    x: &[f32],
    n: usize,
    hw: usize,
) -> (Vec<f32>, Fwd) {
    let log = kernel_head::log_space(cfg.transform);
    let c = cfg.in_channels();
    let p0 = prev_channel(cfg);
    let to_lin = |v: f32| if log { v.exp() - 1.0 } else { v };
    let s: Vec<f32> = y.iter().map(|&v| to_lin(v)).collect();
    let mut p = Vec::with_capacity(n * 3 * hw);
    let mut mask = Vec::with_capacity(n * hw);
    for i in 0..n {
        let f = &x[i * c * hw..(i + 1) * c * hw];
        p.extend(f[p0 * hw..(p0 + 3) * hw].iter().map(|&v| to_lin(v)));
        mask.extend_from_slice(&f[(p0 + 3) * hw..(p0 + 4) * hw]);
    }
    let sig: Vec<f32> = logit.iter().map(|&v| sigmoid(v)).collect();
    let mut o = vec![0.0; n * 3 * hw];
    for i in 0..n {
        for ch in 0..3 {
            for j in 0..hw {
                let k = (i * 3 + ch) * hw + j;
                let a = mask[i * hw + j] * sig[i * hw + j];
                o[k] = s[k] + a * (p[k] - s[k]);
            }
        }
    }
    let out = o
        .iter()
        .map(|&v| if log { v.max(0.0).ln_1p() } else { v })
        .collect();
    (out, Fwd { s, p, sig, mask, o })
}

/// Gradients of [`forward`]'s inputs from the output's: (d head output N×3×HW, d logit N×HW).
/// The history is an input, not a parameter: no gradient flows into the previous frame.
pub fn backward(
    cfg: &ModelConfig,
    dout: &[f32],
    f: &Fwd,
    n: usize,
    hw: usize,
) -> (Vec<f32>, Vec<f32>) {
    let log = kernel_head::log_space(cfg.transform);
    let mut dy = vec![0.0; n * 3 * hw];
    let mut dl = vec![0.0; n * hw];
    for i in 0..n {
        for ch in 0..3 {
            for j in 0..hw {
                let k = (i * 3 + ch) * hw + j;
                let m = i * hw + j;
                // d out / d o (log: out = ln(1 + o)), d s / d y (log: s = e^y − 1)
                let g = if log {
                    dout[k] / (1.0 + f.o[k].max(0.0))
                } else {
                    dout[k]
                };
                let a = f.mask[m] * f.sig[m];
                let ds_dy = if log { 1.0 + f.s[k] } else { 1.0 };
                dy[k] = g * (1.0 - a) * ds_dy;
                dl[m] += g * (f.p[k] - f.s[k]) * f.mask[m] * f.sig[m] * (1.0 - f.sig[m]);
            }
        }
    }
    (dy, dl)
}

/// The blend on candle tensors (any dtype, differentiable): `y` N×3×H×W (the head's output),
/// `logit` N×1×H×W, `x` the network's input N×C×H×W.
pub fn apply_tensor(cfg: &ModelConfig, y: &Tensor, logit: &Tensor, x: &Tensor) -> Result<Tensor> {
    let log = kernel_head::log_space(cfg.transform);
    let p0 = prev_channel(cfg);
    let prev = x.narrow(1, p0, 3)?;
    let mask = x.narrow(1, p0 + 3, 1)?;
    let s = kernel_head::linear_tensor(y, log)?;
    let p = kernel_head::linear_tensor(&prev, log)?;
    let a = (candle_nn::ops::sigmoid(logit)? * mask)?;
    let o = (&s + (p - &s)?.broadcast_mul(&a)?)?;
    kernel_head::transformed_tensor(o, log)
}

/// The network's full output from its last convolution's N×(L+1)×H×W output: the head
/// (`head`, run on the first L channels) then, for a recurrent model, the blend; a
/// non-recurrent model's output is `head(all)`.
pub fn head_then_blend(
    cfg: &ModelConfig,
    all: &Tensor,
    x: &Tensor,
    head: impl FnOnce(&Tensor) -> Result<Tensor>,
) -> Result<Tensor> {
    if !cfg.recurrent {
        return head(all);
    }
    let l = all.dim(1)? - 1;
    let y = head(&all.narrow(1, 0, l)?.contiguous()?)?;
    let logit = all.narrow(1, l, 1)?.contiguous()?;
    apply_tensor(cfg, &y, &logit, x)
}

/// Fill the recurrent channels of one linear (untransformed) C×HW input frame: the history
/// `prev` (3×HW linear radiance, already warped into this frame) and its mask, or, with
/// `None`, the frame's own noisy rgb and a zero mask (a first frame, a cut, a still).
pub fn fill_frame(
    cfg: &ModelConfig,
    frame: &mut [f32],
    hw: usize,
    prev: Option<(&[f32], &[bool])>,
) {
    let p0 = prev_channel(cfg);
    let rgb0 = cfg.radiance_channels()[0];
    match prev {
        Some((p, valid)) => {
            frame[p0 * hw..(p0 + 3) * hw].copy_from_slice(&p[..3 * hw]);
            for (m, &v) in frame[(p0 + 3) * hw..(p0 + 4) * hw].iter_mut().zip(valid) {
                *m = if v { 1.0 } else { 0.0 };
            }
        }
        None => {
            frame.copy_within(rgb0 * hw..(rgb0 + 3) * hw, p0 * hw);
            frame[(p0 + 3) * hw..(p0 + 4) * hw].fill(0.0);
        }
    }
}

/// A C_features×HW frame widened to the recurrent model's C×HW (the recurrent channels as a
/// first frame's: the noisy rgb and a zero mask); a non-recurrent model's frame is returned
/// as it is.
pub fn widen(cfg: &ModelConfig, features: Vec<f32>, hw: usize) -> Vec<f32> {
    if !cfg.recurrent {
        return features;
    }
    let mut f = features;
    f.resize(cfg.in_channels() * hw, 0.0);
    fill_frame(cfg, &mut f, hw, None);
    f
}
