//! The HDR transforms of [`Transform`] applied to values and tensors, with the branch-free
//! `ln(1 + x)` / `exp(y) − 1` that keep the runtimes' input and output passes vectorised.

use candle_core::{Result, Tensor};

use super::{ModelConfig, Transform, DEMOD_EPS};

/// Forward transform of one radiance value (an input rgb channel or a target) whose pixel has
/// albedo `albedo` in the same colour channel (used by [`Transform::Demod`] only).
#[inline]
pub fn transform_in(t: Transform, v: f32, albedo: f32) -> f32 {
    match t {
        Transform::Log1p => fast_ln_1p(v.max(0.0)),
        Transform::None => v,
        Transform::Demod => fast_ln_1p(v.max(0.0) / (albedo.max(0.0) + DEMOD_EPS)),
    }
}

/// Inverse of [`transform_in`] for one network output value (clamped at 0).
#[inline]
pub fn transform_out_value(t: Transform, y: f32, albedo: f32) -> f32 {
    match t {
        Transform::Log1p => fast_exp_m1_relu(y),
        Transform::None => y.max(0.0),
        Transform::Demod => fast_exp_m1_relu(y) * (albedo.max(0.0) + DEMOD_EPS),
    }
}

/// `ln(1 + x)` for `x ≥ 0` (radiance), branch-free so that loops over frames vectorise:
/// libm's scalar `ln_1p` + `exp_m1` over one 64×64 frame's radiance take 0.14 ms, these
/// polynomials 0.04 ms (`cargo run --release --example ort_overhead`), against ONNX Runtime's
/// ~0.6 ms for the whole network. Cephes' `logf` polynomial on `1 + x`; absolute error ≤ 1e-6
/// against `f32::ln_1p` on [0, 1e4] (tested), far below what the network resolves.
#[inline]
pub fn fast_ln_1p(x: f32) -> f32 {
    let u = 1.0 + x.max(0.0);
    let bits = u.to_bits();
    let mut e = ((bits >> 23) & 0xff) as i32 - 127;
    let mut m = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000); // [1, 2)
    let big = m > std::f32::consts::SQRT_2;
    m = if big { m * 0.5 } else { m };
    e += big as i32;
    let f = m - 1.0;
    let z = f * f;
    let p = 7.037_683_6e-2;
    let p = p * f - 1.151_461e-1;
    let p = p * f + 1.167_699_9e-1;
    let p = p * f - 1.242_014_1e-1;
    let p = p * f + 1.424_932_3e-1;
    let p = p * f - 1.666_805_8e-1;
    let p = p * f + 2.000_071_5e-1;
    let p = p * f - 2.499_999_4e-1;
    let p = p * f + 0.333_333_33;
    let ef = e as f32;
    let y = f * z * p + ef * -2.121_944_4e-4 - 0.5 * z;
    f + y + ef * 0.693_359_4
}

/// `max(exp(y) − 1, 0)`, branch-free (see [`fast_ln_1p`]): Cephes' `expf` polynomial with a
/// round-to-nearest by the 1.5·2^23 trick. Absolute error ≤ 1e-6·max(1, e^y) against
/// `f32::exp_m1` on [−20, 10] (tested).
#[inline]
pub fn fast_exp_m1_relu(y: f32) -> f32 {
    (fast_exp(y) - 1.0).max(0.0)
}

/// `exp(y)`, branch-free, for `y` clamped to [−87, 88] (the polynomial of
/// [`fast_exp_m1_relu`]; relative error ≤ 2e-7, tested).
#[inline]
pub fn fast_exp(y: f32) -> f32 {
    let y = y.clamp(-87.0, 88.0);
    let t = y * std::f32::consts::LOG2_E;
    let s = t + 12_582_912.0;
    let n = s - 12_582_912.0;
    // n as an integer from the bits of s (1.5·2^23 + n): `n as i32` would saturate lane by
    // lane, which keeps loops over this from vectorising
    let k = s.to_bits() as i32 - 0x4B40_0000;
    let g = y - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let p = 1.987_569_1e-4;
    let p = p * g + 1.398_2e-3;
    let p = p * g + 8.333_452e-3;
    let p = p * g + 4.166_579_6e-2;
    let p = p * g + 1.666_666_5e-1;
    let p = p * g + 0.5;
    (p * g * g + g + 1.0) * f32::from_bits(((k + 127) << 23) as u32)
}

/// Inverse transform: network output (N×3×H×W) → linear radiance; `x` is the network's input
/// batch (its albedo channels untouched by the transform), read by [`Transform::Demod`].
pub fn transform_out(cfg: &ModelConfig, y: &Tensor, x: &Tensor) -> Result<Tensor> {
    match cfg.transform {
        Transform::Log1p => y.exp()?.affine(1.0, -1.0)?.relu(),
        Transform::None => y.relu(),
        Transform::Demod => {
            let a = cfg
                .albedo_channel()
                .ok_or_else(|| candle_core::Error::Msg(cfg.check_transform().unwrap_err()))?;
            let albedo = x
                .narrow(1, a, 3)?
                .relu()?
                .affine(1.0, f64::from(DEMOD_EPS))?;
            y.exp()?.affine(1.0, -1.0)?.relu()?.mul(&albedo)
        }
    }
}

/// Apply the model's input transform to the radiance channels of an N×C×H×W batch in place
/// (frames in parallel: at ~0.7 ms per frame in ONNX Runtime, a serial log1p pass would cost
/// a tenth of the time).
pub fn transform_input(config: &ModelConfig, x: &mut [f32], n: usize, hw: usize) {
    use rayon::prelude::*;
    let c = config.in_channels();
    if config.transform == Transform::None || n == 0 {
        return;
    }
    x[..n * c * hw]
        .par_chunks_mut(c * hw)
        .for_each(|frame| transform_input_frame(config, frame, hw));
}

/// [`transform_input`] on one C×H×W frame, in place, on the calling thread. Compiled twice
/// and picked at run time, so that with AVX-512 the polynomial of `fast_ln_1p` runs 16 lanes
/// wide (measured in docs/runtimes.md, "The input and output transforms").
pub fn transform_input_frame(config: &ModelConfig, frame: &mut [f32], hw: usize) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has AVX-512F, checked on the line above
        return unsafe { transform_input_frame_avx512(config, frame, hw) };
    }
    transform_input_frame_any(config, frame, hw)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn transform_input_frame_avx512(config: &ModelConfig, frame: &mut [f32], hw: usize) {
    transform_input_frame_any(config, frame, hw)
}

#[inline(always)]
fn transform_input_frame_any(config: &ModelConfig, frame: &mut [f32], hw: usize) {
    let t = config.transform;
    // demodulation reads the albedo channel of the same colour (rgb channel k ↔ albedo k)
    let alb = config.albedo_channel();
    for (ch, k) in config.transformed_channels() {
        match (t, alb) {
            (Transform::None, _) => {}
            (Transform::Demod, Some(a)) => {
                let (lo, hi) = frame.split_at_mut(ch.max(a + k) * hw);
                let (v, al) = if ch < a + k {
                    (&mut lo[ch * hw..(ch + 1) * hw], &hi[..hw])
                } else {
                    (&mut hi[..hw], &lo[(a + k) * hw..(a + k + 1) * hw])
                };
                for (v, &al) in v.iter_mut().zip(al) {
                    *v = transform_in(Transform::Demod, *v, al);
                }
            }
            (t, _) => {
                for v in &mut frame[ch * hw..(ch + 1) * hw] {
                    *v = transform_in(t, *v, 0.0);
                }
            }
        }
    }
}

/// Network output (transformed radiance, N×3×H×W) → linear radiance, in place (clamped at 0).
/// `input` is the batch the network was given (N×C×H×W, before or after [`transform_input`]:
/// the albedo channels are the same), read by the demodulating transform.
pub fn transform_output(config: &ModelConfig, y: &mut [f32], input: &[f32], hw: usize) {
    use rayon::prelude::*;
    if config.transform == Transform::Demod {
        let c = config.in_channels();
        y.par_chunks_mut(3 * hw)
            .zip(input.par_chunks(c * hw))
            .for_each(|(out, inp)| transform_output_frame(config, out, inp, hw));
        return;
    }
    // 64 Ki values (~5 frames) per task: one frame is done inline, without waking the pool
    y.par_chunks_mut(1 << 16)
        .for_each(|chunk| transform_output_frame(config, chunk, &[], hw));
}

/// [`transform_output`] on the calling thread: `out` is one 3×H×W frame and `input` its
/// C×H×W network input (read for the albedo under `demod`; any other transform reads
/// nothing, and `out` may then be any run of values). Compiled for AVX-512 too, as
/// [`transform_input_frame`].
pub fn transform_output_frame(config: &ModelConfig, out: &mut [f32], input: &[f32], hw: usize) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has AVX-512F, checked on the line above
        return unsafe { transform_output_frame_avx512(config, out, input, hw) };
    }
    transform_output_frame_any(config, out, input, hw)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn transform_output_frame_avx512(
    config: &ModelConfig,
    out: &mut [f32],
    input: &[f32],
    hw: usize,
) {
    transform_output_frame_any(config, out, input, hw)
}

#[inline(always)]
fn transform_output_frame_any(config: &ModelConfig, out: &mut [f32], input: &[f32], hw: usize) {
    match (config.transform, config.albedo_channel()) {
        (Transform::Demod, Some(a)) => {
            for (k, ch) in out.chunks_mut(hw).enumerate() {
                let al = &input[(a + k) * hw..(a + k + 1) * hw];
                for (v, &al) in ch.iter_mut().zip(al) {
                    *v = transform_out_value(Transform::Demod, *v, al);
                }
            }
        }
        (Transform::Log1p, _) => {
            for v in out {
                *v = transform_out_value(Transform::Log1p, *v, 0.0);
            }
        }
        (t, _) => {
            for v in out {
                *v = transform_out_value(t, *v, 0.0);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_transforms_match_libm() {
        // ln(1 + x) on [0, 1e4], dense near 0 and log-spaced above
        let mut worst: f32 = 0.0;
        for i in 0..200_000 {
            let x = if i < 100_000 {
                i as f32 * 1e-5
            } else {
                10f32.powf((i - 100_000) as f32 / 100_000.0 * 4.0)
            };
            worst = worst.max((fast_ln_1p(x) - x.ln_1p()).abs());
        }
        assert!(worst <= 1e-6, "ln_1p: max abs error {worst}");
        assert_eq!(fast_ln_1p(0.0), 0.0);
        // max(exp(y) − 1, 0) on [−20, 10]
        let mut worst: f32 = 0.0;
        for i in 0..300_001 {
            let y = -20.0 + i as f32 * 1e-4;
            let want = y.exp_m1().max(0.0);
            worst = worst.max((fast_exp_m1_relu(y) - want).abs() / want.max(1.0));
        }
        assert!(worst <= 1e-6, "exp_m1: max error {worst}");
        // round trip over the radiance range
        for &v in &[0.0f32, 1e-4, 0.5, 1.0, 7.3, 255.9] {
            let r = fast_exp_m1_relu(fast_ln_1p(v));
            assert!((r - v).abs() <= 1e-5 * v.max(1.0), "{v} -> {r}");
        }
    }
}
