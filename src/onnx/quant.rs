//! int8 export: QDQ graphs (QuantizeLinear → DequantizeLinear around every convolution's input,
//! DequantizeLinear on its int8 weights), the form ONNX Runtime and OpenVINO fuse into int8
//! convolutions.
//!
//! - Weights: per output channel, symmetric int8 (zero point 0, scale = max |w| / 63 by
//!   default, 7 bits; / 127 with `--weight-bits 8`), for the 3×3 convolutions and the 1×1 head.
//!   Why 7 bits by default: on an x86 CPU without VNNI (AVX2 only, AMD's Zen 3 for one) ONNX
//!   Runtime's and OpenVINO's int8 convolutions multiply with VPMADDUBSW, which adds two
//!   u8 × s8 products into a saturating int16: 2 × 255 × 127 = 64,770 overflows it, and
//!   2 × 255 × 63 = 32,130 does not (ONNX Runtime's quantizer calls this `reduce_range`).
//!   Measured on such a CPU (`cargo test --test runtimes every_runtime_matches_python_onnxruntime`,
//!   the default model's int8 file on random features): with 8-bit weights both runtimes were
//!   19 % of the output range off the fp32 model where tract (which runs QDQ in float) was
//!   5.6 %; with 7-bit weights all three 5.4–5.5 %. The PSNR cost of the lost bit is in the
//!   README (Export); CPUs with VNNI or AMX sum in int32 and can take 8 bits. The 2×2
//!   transposed convolutions' weights are per output channel too (axis 1 of their
//!   [ci, co, 2, 2]): their inputs are already quantized ReLU outputs, so OpenVINO runs them
//!   in int8 (float weights kept them f32, 16.5 % of the default's int8 graph; the default's
//!   int8 graph 1.22× faster with them int8, `python_check/openvino_layers.py`); ONNX
//!   Runtime's CPU provider has no int8 ConvTranspose and runs them in float either way.
//! - Activations: per tensor, asymmetric uint8 over a calibrated range [lo, hi] (lo ≤ 0 ≤ hi),
//!   measured in Rust by running the fp32 folded model on the calibration frames
//!   ([`calibrate`]). The range is the 0.01st–99.99th percentile of the tensor's values, not
//!   its min–max: the inputs and early activations carry firefly outliers (radiance clamped at
//!   256 is 5.5 after log1p against a median near 0.3), and a min–max range would spend most
//!   of the 256 levels on values that a few pixels in a thousand frames reach; the percentile
//!   clips those few to the range's end. Which tensors: the graph's input, every 3×3
//!   convolution's ReLU output (quantized where it is made, so that each convolution is the
//!   DQ → Conv → Relu → Q unit that ONNX Runtime fuses into one QLinearConv), and the inputs of
//!   convolutions that are not such an output (after a MaxPool, the decoder's concatenation).
//!   Quantizing the ReLU outputs too is what makes ONNX Runtime's int8 faster than its fp32
//!   (measured in docs/runtimes.md, "Export").
//!
//! The calibration (method, frames, source and each range) is recorded in the file's
//! `metadata_props` (`lightspeed.calibration`), which is also how a file's scales are rebuilt
//! when it is read back and checked.

use std::collections::BTreeMap;

use anyhow::Result;
use candle_core::Tensor;

use crate::model::folded::FoldedUNet;

/// The percentile at each end of an activation's range.
pub const PERCENTILE: f64 = 99.99;

/// Calibrated activation ranges of one model.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Calibration {
    /// How the ranges were chosen.
    pub method: String,
    /// Frames the fp32 model ran on, and where they came from.
    pub frames: usize,
    pub source: String,
    /// Layer name → [lo, hi] of that convolution's input.
    pub ranges: BTreeMap<String, (f32, f32)>,
    /// Bits of the symmetric weights: 7 (levels ±63, safe from int16 saturation on CPUs
    /// without VNNI) or 8 (±127). Files written before this field had 8.
    #[serde(default = "eight_bits")]
    pub weight_bits: u8,
}

fn eight_bits() -> u8 {
    8
}

/// The weight bits an export uses unless told otherwise (see the module comment).
pub const DEFAULT_WEIGHT_BITS: u8 = 7;

/// Frames an int8 export calibrates on unless told otherwise (`export-onnx --calib-frames`,
/// a study's int8 rows), spread evenly over the data's training split.
pub const DEFAULT_CALIB_FRAMES: usize = 64;

/// The largest weight level of `bits`-bit symmetric weights (63 for 7, 127 for 8).
pub fn weight_levels(bits: u8) -> f32 {
    ((1u32 << (bits.clamp(2, 8) - 1)) - 1) as f32
}

/// uint8 scale and zero point of the range [lo, hi] (widened to hold 0).
pub fn act_qparams(lo: f32, hi: f32) -> (f32, u8) {
    let (lo, hi) = (lo.min(0.0), hi.max(0.0));
    let scale = if hi > lo { (hi - lo) / 255.0 } else { 1.0 };
    let zp = (-lo / scale).round().clamp(0.0, 255.0) as u8;
    (scale, zp)
}

/// Symmetric per-channel `bits`-bit weights (stored as int8) along axis 0: (values, one scale
/// per channel).
pub fn quantize_weights(w: &[f32], channels: usize, bits: u8) -> (Vec<i8>, Vec<f32>) {
    let per = w.len() / channels.max(1);
    let top = weight_levels(bits);
    let mut q = Vec::with_capacity(w.len());
    let mut scales = Vec::with_capacity(channels);
    for c in w.chunks(per.max(1)) {
        let m = c.iter().fold(0f32, |m, v| m.max(v.abs()));
        let s = if m > 0.0 { m / top } else { 1.0 };
        scales.push(s);
        q.extend(c.iter().map(|v| (v / s).round().clamp(-top, top) as i8));
    }
    (q, scales)
}

/// `v` as a [d0, d1, rest] array with its first two axes swapped: [d1, d0, rest] (a
/// ConvTranspose's [ci, co, kh, kw] weights to [co, ci, kh, kw] and back).
pub fn swap_axes01<T: Copy>(v: &[T], d0: usize, d1: usize) -> Vec<T> {
    let rest = v.len() / (d0 * d1).max(1);
    let mut out = Vec::with_capacity(v.len());
    for j in 0..d1 {
        for i in 0..d0 {
            let at = (i * d1 + j) * rest;
            out.extend_from_slice(&v[at..at + rest]);
        }
    }
    out
}

/// Symmetric per-channel weights along `axis` (0: a Conv's [co, ci, kh, kw]; 1: a
/// ConvTranspose's [ci, co, kh, kw]) of a weight of shape `dims`: (values in `dims`' order, one
/// scale per output channel).
pub fn quantize_weights_on(
    w: &[f32],
    dims: &[usize],
    axis: usize,
    bits: u8,
) -> (Vec<i8>, Vec<f32>) {
    match axis {
        0 => quantize_weights(w, dims[0], bits),
        _ => {
            let (d0, d1) = (dims[0], dims[1]);
            let (q, s) = quantize_weights(&swap_axes01(w, d0, d1), d1, bits);
            (swap_axes01(&q, d1, d0), s)
        }
    }
}

/// The inverse of [`quantize_weights_on`].
pub fn dequantize_weights_on(q: &[i8], scales: &[f32], dims: &[usize], axis: usize) -> Vec<f32> {
    match axis {
        0 => dequantize_weights(q, scales),
        _ => {
            let (d0, d1) = (dims[0], dims[1]);
            let v = dequantize_weights(&swap_axes01(q, d0, d1), scales);
            swap_axes01(&v, d1, d0)
        }
    }
}

/// Dequantized per-channel int8 weights (the inverse of [`quantize_weights`]).
pub fn dequantize_weights(q: &[i8], scales: &[f32]) -> Vec<f32> {
    let per = q.len() / scales.len().max(1);
    q.chunks(per.max(1))
        .zip(scales)
        .flat_map(|(c, &s)| c.iter().map(move |&v| v as f32 * s))
        .collect()
}

/// How this exporter quantizes, as a file's calibration records it.
pub fn method(weight_bits: u8) -> String {
    format!(
        "per-tensor uint8 over the {:.2}th-{PERCENTILE}th percentile of each convolution \
         input; per-channel symmetric {weight_bits}-bit weights (levels ±{}) stored as int8, \
         ConvTranspose's per output channel too",
        100.0 - PERCENTILE,
        weight_levels(weight_bits)
    )
}

impl Calibration {
    /// These ranges for a fresh export: the frames, source, ranges and weight bits kept, the
    /// method this exporter's (a file written before an exporter change re-exported without
    /// its calibration frames).
    pub fn reused(&self) -> Calibration {
        Calibration {
            method: method(self.weight_bits),
            ..self.clone()
        }
    }
}

/// The value at percentile `p` (0–100) of `v` (sorted in place).
fn percentile(v: &mut [f32], p: f64) -> f32 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_unstable_by(f32::total_cmp);
    let i = ((p / 100.0) * (v.len() - 1) as f64).round() as usize;
    v[i.min(v.len() - 1)]
}

/// Ranges of every convolution's input over `x` (N×C×H×W features after the model's input
/// transform), run through `model` in batches of 8 frames; the weights are to be quantized to
/// `weight_bits` (7 or 8) bits.
pub fn calibrate(
    model: &FoldedUNet,
    x: &Tensor,
    source: &str,
    weight_bits: u8,
) -> Result<Calibration> {
    let n = x.dim(0)?;
    anyhow::ensure!(n > 0, "no calibration frames");
    anyhow::ensure!(
        (7..=8).contains(&weight_bits),
        "weight bits must be 7 or 8, got {weight_bits}"
    );
    let mut values: BTreeMap<String, Vec<f32>> = BTreeMap::new();
    for start in (0..n).step_by(8) {
        let b = 8.min(n - start);
        let xb = x.narrow(0, start, b)?;
        model.observe_conv_inputs(&xb, &mut |name, xs| {
            let v = values.entry(name.to_string()).or_default();
            for t in xs {
                v.extend(t.flatten_all()?.to_vec1::<f32>()?);
            }
            Ok(())
        })?;
    }
    let ranges = values
        .into_iter()
        .map(|(k, mut v)| {
            let lo = percentile(&mut v, 100.0 - PERCENTILE);
            let hi = percentile(&mut v, PERCENTILE);
            (k, (lo, hi))
        })
        .collect();
    Ok(Calibration {
        method: method(weight_bits),
        frames: n,
        source: source.into(),
        ranges,
        weight_bits,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_round_trip_within_half_a_step() {
        let w: Vec<f32> = (0..36)
            .map(|i| ((i * 37 % 17) as f32 - 8.0) * 0.013)
            .collect();
        for (bits, top) in [(8, 127), (7, 63)] {
            let (q, s) = quantize_weights(&w, 4, bits);
            assert_eq!(s.len(), 4);
            let back = dequantize_weights(&q, &s);
            for (k, (a, b)) in w.iter().zip(&back).enumerate() {
                assert!((a - b).abs() <= 0.5 * s[k / 9] + 1e-7, "{a} {b}");
            }
            // the largest magnitude of each channel maps to ±top, nothing beyond it
            assert!(q.chunks(9).all(|c| c.iter().any(|v| v.abs() == top)));
            assert!(q.iter().all(|v| v.abs() <= top));
        }
    }

    #[test]
    fn transposed_weights_quantize_per_output_channel() {
        // [ci 3, co 2, 2, 2]: output channel 1 is 10x channel 0, so one scale each
        let dims = [3, 2, 2, 2];
        let w: Vec<f32> = (0..24)
            .map(|i| {
                let co = (i / 4) % 2;
                ((i % 7) as f32 - 3.0) * if co == 1 { 0.1 } else { 0.01 }
            })
            .collect();
        let (q, s) = quantize_weights_on(&w, &dims, 1, 7);
        assert_eq!(s.len(), 2);
        assert!((s[1] / s[0] - 10.0).abs() < 1e-3, "{s:?}");
        let back = dequantize_weights_on(&q, &s, &dims, 1);
        for (k, (a, b)) in w.iter().zip(&back).enumerate() {
            assert!((a - b).abs() <= 0.5 * s[(k / 4) % 2] + 1e-7, "{k}: {a} {b}");
        }
        assert_eq!(swap_axes01(&swap_axes01(&w, 3, 2), 2, 3), w);
    }

    #[test]
    fn activation_range_holds_zero_exactly() {
        let (s, zp) = act_qparams(-1.0, 3.0);
        assert!((s - 4.0 / 255.0).abs() < 1e-7);
        assert_eq!(zp, 64);
        // a non-negative range (after ReLU) starts at 0
        assert_eq!(act_qparams(0.2, 2.0).1, 0);
        assert!(act_qparams(0.0, 0.0).0 > 0.0);
    }
}
