//! The pooled pyramid's kernel head at inference, from the logits as a runtime's network
//! makes them (each scale's already at its resolution): what the OpenVINO runtime runs after
//! OpenVINO, whose kernels for the head's Slice, Resize and reorder nodes take 45–50 % of the
//! model's time there (docs/runtimes.md, "The pooled head outside OpenVINO"). The same steps
//! as `kernel_head::forward` and `detail::forward`, on one frame, checked against the
//! training forms in `tests/gradcheck.rs`.

use super::kernel_head::{filter_level, log_space, pool2, softmax_planes, taps, up2};
use super::{detail, fast_exp, fast_ln_1p, ModelConfig};

/// One frame's logits as the runtime's network makes them.
pub struct FrameLogits<'a> {
    /// Scale `s`'s k² logits, already at its `h/2^s × w/2^s` pixels (a 1×1 convolution
    /// commutes with the average pooling `kernel_head::forward` applies to full-resolution
    /// logits, so these are the same numbers).
    pub scales: Vec<&'a [f32]>,
    /// The S blend logits.
    pub blend: &'a [f32],
    /// The albedo detail's logit (`model::detail`, one plane) for a detail model.
    pub detail: Option<&'a [f32]>,
}

/// The pooled pyramid's head for one frame at inference, from its `logits`; `x` is the
/// frame's network input (`[c, h, w]`, transformed). Writes the output (`[3, h, w]`,
/// transformed) to `out`. The same steps as `kernel_head::forward` and `detail::forward` in one pass
/// over one frame, which keeps its planes in cache: where OpenVINO runs this part of the
/// graph itself, its Slice, Resize and reorder kernels take 45–50 % of the model's time
/// (docs/runtimes.md, "The pooled head outside OpenVINO").
///
/// Compiled three times and picked at run time (AVX-512, AVX2 + FMA, the x86-64 baseline):
/// one 64×64 frame on one thread of the Zen 5 (`cargo run --release --example
/// head_frame_time MODEL`, the variant forced by a throwaway switch, 2026-12-25) takes 0.14 /
/// 0.26 / 0.39 ms for `rs-d3w16-k3s4-pooled-detail` and 0.24 / 0.41 / 0.66 ms for the 5×5
/// high tier. The taps are summed in registers, 32 pixels at a time, over an edge-padded
/// copy of each plane; a first version (one pass per tap over rows with clamped edges, the
/// exp's integer part by a saturating cast, which does not vectorise) took 0.45 ms for the
/// default in the baseline build.
pub fn pooled_frame(
    cfg: &ModelConfig,
    x: &[f32],
    logits: &FrameLogits,
    h: usize,
    w: usize,
    out: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F, checked on the line above
            return unsafe { pooled_frame_avx512(cfg, x, logits, h, w, out) };
        }
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has AVX2 and FMA, checked on the line above
            return unsafe { pooled_frame_avx2(cfg, x, logits, h, w, out) };
        }
    }
    pooled_frame_any(cfg, x, logits, h, w, out)
}

/// Whether a runtime may run `cfg`'s head here, from the logits of a graph that ends there
/// (`onnx::Layout::SplitHeadLogits`): a pooled kernel pyramid's, per frame.
pub fn runs_here(cfg: &ModelConfig) -> bool {
    cfg.head == super::Head::Kernel
        && cfg.kernel_pyramid == super::Pyramid::Pooled
        && !cfg.recurrent
}

/// How one logits output of a graph that ends at the logits lays out its values.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlaneOrder {
    /// `[c, h, w]`, what the head reads.
    Nchw,
    /// `[h, w, c]` ([`nhwc_to_nchw`] puts it back): a plane of at least [`NHWC_MIN_CHANNELS`]
    /// channels.
    Nhwc,
    /// A stem model's full-resolution plane of `c` channels as `4c` at half the resolution,
    /// NHWC, channel `c·4 + ky·2 + kx` holding pixel `(2y + ky, 2x + kx)` of plane `c`
    /// ([`depth_to_space2`] puts it back).
    SubPixel,
}

/// Logits planes of at least this many channels leave the graph in NHWC, the layout
/// OpenVINO's convolutions make, and are put back to NCHW here: OpenVINO reorders a 25- or
/// 36-channel f32 plane to NCHW with its generic `reorder_f32` kernel (0.42 ms a frame for
/// the 5×5 high tier's scale 0, 39 % of its int8 graph), a 9-channel one with
/// `reorder_brgemm_f32` (0.013 ms). Measured with `python_check/openvino_layers.py`'s variant
/// "NCHW outputs in NHWC" on `ov_graph`'s logits graphs (2026-12-25, AMD EPYC Zen 5, batch 32,
/// 10 interleaved rounds): the high tier's int8 graph 2.07× faster with every plane of ≥ 2
/// channels in NHWC, 2.03× with those of ≥ 16 (its bf16 graph 1.04×); the default's (9
/// channels) 1.00× in int8 and 1.02× in bf16, so its planes stay NCHW and skip the copy here.
pub const NHWC_MIN_CHANNELS: usize = 16;

/// Whether a (not sub-pixel) logits plane of `channels` leaves the graph in NHWC: the one
/// rule the export and [`logit_planes`] share.
pub fn leaves_nhwc(channels: usize) -> bool {
    channels >= NHWC_MIN_CHANNELS
}

/// The (channels, pixels, order) of each logits output of a pooled head's graph that ends at
/// its logits (`onnx::Layout::SplitHeadLogits`), in output order: each scale's k² at its own
/// resolution, the S blend logits, and a detail model's one. A stem model's full-resolution
/// ones (scale 0's, the blend's, the detail's) come as 4× the channels at half the resolution
/// ([`PlaneOrder::SubPixel`]); other planes of at least [`NHWC_MIN_CHANNELS`] channels in NHWC.
pub fn logit_planes(cfg: &ModelConfig, h: usize, w: usize) -> Vec<(usize, usize, PlaneOrder)> {
    let (k2, ns) = (cfg.kernel_size * cfg.kernel_size, cfg.kernel_scales);
    let order = |c: usize| match leaves_nhwc(c) {
        true => PlaneOrder::Nhwc,
        false => PlaneOrder::Nchw,
    };
    let full = |c: usize| {
        if cfg.stem {
            (4 * c, h * w / 4, PlaneOrder::SubPixel)
        } else {
            (c, h * w, order(c))
        }
    };
    let mut planes: Vec<_> = (0..ns)
        .map(|s| match s {
            0 => full(k2),
            _ => (k2, (h >> s) * (w >> s), order(k2)),
        })
        .collect();
    planes.push(full(ns));
    if cfg.albedo_detail {
        planes.push(full(1));
    }
    planes
}

/// `[hw, c]` (NHWC) to `[c, hw]`.
pub fn nhwc_to_nchw(src: &[f32], c: usize, hw: usize) -> Vec<f32> {
    assert_eq!(src.len(), c * hw, "nhwc_to_nchw: input");
    let mut out = vec![0.0f32; c * hw];
    // 64 pixels at a time, so the c output rows being written stay in cache
    for p0 in (0..hw).step_by(64) {
        let p1 = (p0 + 64).min(hw);
        for ch in 0..c {
            let row = &mut out[ch * hw + p0..ch * hw + p1];
            for (k, o) in row.iter_mut().enumerate() {
                *o = src[(p0 + k) * c + ch];
            }
        }
    }
    out
}

/// `[h/2, w/2, 4c]` (NHWC, channel `c·4 + ky·2 + kx`) to `[c, h, w]`: the rearrangement a
/// stem model's transposed head ends with, done here on one frame's full-resolution logits
/// instead of in the runtime's graph.
pub fn depth_to_space2(src: &[f32], c: usize, h: usize, w: usize) -> Vec<f32> {
    let ow = w / 2;
    assert_eq!(src.len(), c * h * w, "depth_to_space2: input");
    let mut out = vec![0.0f32; c * h * w];
    for (p, px) in src.chunks_exact(4 * c).enumerate() {
        let (y, xx) = (p / ow, p % ow);
        for (k, &v) in px.iter().enumerate() {
            let (ch, ky, kx) = (k / 4, (k / 2) % 2, k % 2);
            out[ch * h * w + (2 * y + ky) * w + 2 * xx + kx] = v;
        }
    }
    out
}

/// [`pooled_frame`] for `b` frames: `outputs` are the graph's logits outputs for the batch
/// (in [`logit_planes`]' order), `x` its `b` input frames (transformed), `dst` the `[b, 3, h,
/// w]` output. The frames run in parallel on the caller's rayon pool (on the calling thread
/// alone, beside OpenVINO's threads, the default ran 1.28× instead of 1.45× the whole graph's
/// speed through lightspeed: `examples/ov_overhead.rs MODEL 32 fp32 32 whole`). `runtime`
/// names the runtime in the error a wrongly sized output gives.
#[allow(clippy::too_many_arguments)]
pub fn pooled_batch(
    cfg: &ModelConfig,
    runtime: &str,
    outputs: &[&[f32]],
    x: &[f32],
    b: usize,
    h: usize,
    w: usize,
    dst: &mut [f32],
) -> anyhow::Result<()> {
    let planes = logit_planes(cfg, h, w);
    anyhow::ensure!(
        outputs.len() == planes.len(),
        "{runtime}: the graph has {} outputs, a pooled head's logits are {}",
        outputs.len(),
        planes.len()
    );
    for (d, &(c, lhw, _)) in outputs.iter().zip(&planes) {
        anyhow::ensure!(
            d.len() == b * c * lhw,
            "{runtime}: logits have {} values, expected {b}x{c}x{lhw}",
            d.len()
        );
    }
    let (hw, ns) = (h * w, cfg.kernel_scales);
    let fin = cfg.in_channels() * hw;
    let job = |(i, o): (usize, &mut [f32])| {
        // frame i's planes, put back to NCHW where they left in another order
        let frame: Vec<&[f32]> = (0..planes.len())
            .map(|j| {
                let (c, lhw, _) = planes[j];
                &outputs[j][i * c * lhw..(i + 1) * c * lhw]
            })
            .collect();
        let moved: Vec<Option<Vec<f32>>> = planes
            .iter()
            .zip(&frame)
            .map(|(&(c, lhw, order), &f)| match order {
                PlaneOrder::Nchw => None,
                PlaneOrder::Nhwc => Some(nhwc_to_nchw(f, c, lhw)),
                PlaneOrder::SubPixel => Some(depth_to_space2(f, c / 4, h, w)),
            })
            .collect();
        let plane = |j: usize| moved[j].as_deref().unwrap_or(frame[j]);
        let logits = FrameLogits {
            scales: (0..ns).map(plane).collect(),
            blend: plane(ns),
            detail: cfg.albedo_detail.then(|| plane(ns + 1)),
        };
        pooled_frame(cfg, &x[i * fin..(i + 1) * fin], &logits, h, w, o);
    };
    if b == 1 {
        // one frame (tract's chunk): on this thread, without a hand-off to a pool
        job((0, &mut dst[..3 * hw]));
        return Ok(());
    }
    use rayon::prelude::*;
    dst[..b * 3 * hw]
        .par_chunks_mut(3 * hw)
        .enumerate()
        .for_each(job);
    Ok(())
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn pooled_frame_avx512(
    cfg: &ModelConfig,
    x: &[f32],
    logits: &FrameLogits,
    h: usize,
    w: usize,
    out: &mut [f32],
) {
    pooled_frame_any(cfg, x, logits, h, w, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn pooled_frame_avx2(
    cfg: &ModelConfig,
    x: &[f32],
    logits: &FrameLogits,
    h: usize,
    w: usize,
    out: &mut [f32],
) {
    pooled_frame_any(cfg, x, logits, h, w, out)
}

#[inline(always)]
fn pooled_frame_any(
    cfg: &ModelConfig,
    x: &[f32],
    logits: &FrameLogits,
    h: usize,
    w: usize,
    out: &mut [f32],
) {
    let (hw, k2, ns) = (h * w, cfg.kernel_size * cfg.kernel_size, cfg.kernel_scales);
    let (scales, blend, detail) = (&logits.scales, logits.blend, logits.detail);
    let log = log_space(cfg.transform);
    let rgb0 = cfg.radiance_channels()[0];
    // the sources: linear rgb, then for a detail model the albedo clamped at 0
    let ch = if detail.is_some() { 6 } else { 3 };
    let mut src = Vec::with_capacity(ch * hw);
    let rgb = &x[rgb0 * hw..(rgb0 + 3) * hw];
    if log {
        src.extend(rgb.iter().map(|&r| fast_exp(r) - 1.0));
    } else {
        src.extend_from_slice(rgb);
    }
    if detail.is_some() {
        let a0 = detail::albedo_channel(cfg);
        src.extend(x[a0 * hw..(a0 + 3) * hw].iter().map(|v| v.max(0.0)));
    }
    let taps = taps(cfg.kernel_size, cfg.kernel_dilation);
    let mut beta = vec![0.0f32; ns * hw];
    softmax_planes(blend, &mut beta, ns, hw);
    let mut sum = vec![0.0f32; ch * hw];
    let mut level = src;
    for (sc, logits) in scales.iter().enumerate().take(ns) {
        let (lh, lw) = (h >> sc, w >> sc);
        let lhw = lh * lw;
        if sc > 0 {
            let (ph, pw) = (lh * 2, lw * 2);
            let mut next = Vec::with_capacity(ch * lhw);
            for c in 0..ch {
                next.extend_from_slice(&pool2(&level[c * ph * pw..(c + 1) * ph * pw], ph, pw));
            }
            level = next;
        }
        let mut wt = vec![0.0f32; k2 * lhw];
        softmax_planes(logits, &mut wt, k2, lhw);
        let f = filter_level(&wt, &level, ch, lh, lw, &taps);
        let b = &beta[sc * hw..(sc + 1) * hw];
        for c in 0..ch {
            let mut p = f[c * lhw..(c + 1) * lhw].to_vec();
            for t in (1..=sc).rev() {
                p = up2(&p, h >> t, w >> t);
            }
            for ((o, &bv), &uv) in sum[c * hw..(c + 1) * hw].iter_mut().zip(b).zip(&p) {
                *o += bv * uv;
            }
        }
    }
    let out = &mut out[..3 * hw];
    match detail {
        Some(logit) => {
            let a0 = detail::albedo_channel(cfg);
            let a = &x[a0 * hw..(a0 + 3) * hw];
            let g: Vec<f32> = logit[..hw]
                .iter()
                .map(|&v| 1.0 / (1.0 + fast_exp(-v)))
                .collect();
            let (s, t) = sum.split_at(3 * hw);
            for c in 0..3 {
                let planes = out[c * hw..(c + 1) * hw]
                    .iter_mut()
                    .zip(&a[c * hw..(c + 1) * hw])
                    .zip(&s[c * hw..(c + 1) * hw])
                    .zip(&t[c * hw..(c + 1) * hw])
                    .zip(&g);
                for ((((o, &av), &sv), &tv), &gv) in planes {
                    let v = detail::remodulated(sv, detail::ratio(av, tv), gv);
                    *o = if log { fast_ln_1p(v.max(0.0)) } else { v };
                }
            }
        }
        None => {
            for (o, &v) in out.iter_mut().zip(&sum) {
                *o = if log { fast_ln_1p(v) } else { v };
            }
        }
    }
}
