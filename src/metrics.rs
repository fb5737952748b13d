//! Image metrics. PSNR everywhere in lightspeed is computed on clamped sRGB-encoded values
//! with peak 1.0 (the 8-bit-equivalent convention): `10·log10(1 / MSE)`.

/// The sRGB transfer function of a linear value clamped to [0, 1].
#[inline]
pub fn linear_to_srgb(v: f32) -> f32 {
    let v = if v.is_finite() {
        v.clamp(0.0, 1.0)
    } else {
        0.0
    };
    if v <= 0.003_130_8 {
        12.92 * v
    } else {
        1.055 * v.powf(1.0 / 2.4) - 0.055
    }
}

/// One linear CHW image (3 channels) as interleaved 8-bit sRGB (clamped, rounded).
pub fn srgb8_interleaved(a: &[f32], h: usize, w: usize) -> Vec<u8> {
    assert_eq!(a.len(), 3 * h * w, "srgb8 of a {h}x{w} image: wrong length");
    let hw = h * w;
    let mut out = vec![0u8; 3 * hw];
    for p in 0..hw {
        for c in 0..3 {
            out[3 * p + c] = (linear_to_srgb(a[c * hw + p]) * 255.0).round() as u8;
        }
    }
    out
}

/// Mean LDR ꟻLIP error (Andersson et al. 2020; 0 = identical, 1 = maximal) of `test` against
/// `reference`, both linear CHW RGB, compared as 8-bit sRGB after clamping (as PSNR) at
/// NVIDIA's default 67 pixels per degree (a 0.7 m view of a 0.7 m wide 4K monitor), with the
/// `nv-flip` crate. `tests/bench.rs` checks it against NVIDIA's Python `flip-evaluator`.
pub fn flip_srgb(test: &[f32], reference: &[f32], h: usize, w: usize) -> f64 {
    let img = |a: &[f32]| {
        nv_flip::FlipImageRgb8::with_data(w as u32, h as u32, &srgb8_interleaved(a, h, w))
    };
    let map = nv_flip::flip(
        img(reference),
        img(test),
        nv_flip::DEFAULT_PIXELS_PER_DEGREE,
    );
    let v = map.to_vec();
    v.iter().map(|&e| f64::from(e)).sum::<f64>() / v.len().max(1) as f64
}

/// PSNR (dB, peak 1) of two linear images after clamping to [0, 1] and sRGB encoding.
/// Returns +inf for identical images.
///
/// ```
/// use lightspeed::metrics::psnr_srgb;
/// // sRGB values 0.5 and 0.4 everywhere: MSE 0.01, PSNR 20 dB
/// let (a, b) = (vec![0.214_041_14_f32; 4], vec![0.132_868_3_f32; 4]);
/// assert!((psnr_srgb(&a, &b) - 20.0).abs() < 0.01);
/// // values above 1 are clamped first, so they cost nothing against 1
/// assert!(psnr_srgb(&[3.0], &[1.0]).is_infinite());
/// ```
pub fn psnr_srgb(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len(), "psnr of images of different sizes");
    let mse: f64 = a
        .iter()
        .zip(b)
        .map(|(&x, &y)| {
            let d = f64::from(linear_to_srgb(x) - linear_to_srgb(y));
            d * d
        })
        .sum::<f64>()
        / a.len().max(1) as f64;
    if mse == 0.0 {
        f64::INFINITY
    } else {
        10.0 * (1.0 / mse).log10()
    }
}

/// SSIM's constants C1 = (K1·L)², C2 = (K2·L)² for K1 = 0.01, K2 = 0.03, peak L = 1.
pub const SSIM_C1_C2: (f64, f64) = (0.01 * 0.01, 0.03 * 0.03);

/// The 11-tap Gaussian window (σ = 1.5) of SSIM, normalised to sum 1 (also the SSIM loss's,
/// `train::loss::dssim`).
pub fn gaussian_window() -> [f64; 11] {
    let mut g = [0.0; 11];
    for (i, v) in g.iter_mut().enumerate() {
        let x = i as f64 - 5.0;
        *v = (-x * x / (2.0 * 1.5 * 1.5)).exp();
    }
    let s: f64 = g.iter().sum();
    g.map(|v| v / s)
}

/// Separable 'valid' Gaussian filtering of one h×w plane: (h−10)×(w−10) values.
fn blur_valid(x: &[f64], h: usize, w: usize, g: &[f64; 11]) -> Vec<f64> {
    let (oh, ow) = (h - 10, w - 10);
    let mut tmp = vec![0.0; h * ow];
    for y in 0..h {
        for xx in 0..ow {
            tmp[y * ow + xx] = (0..11).map(|k| g[k] * x[y * w + xx + k]).sum();
        }
    }
    let mut out = vec![0.0; oh * ow];
    for y in 0..oh {
        for xx in 0..ow {
            out[y * ow + xx] = (0..11).map(|k| g[k] * tmp[(y + k) * ow + xx]).sum();
        }
    }
    out
}

/// SSIM (Wang et al. 2004) of two linear C×H×W images, on the same clamped sRGB values as
/// [`psnr_srgb`] (peak 1): an 11×11 Gaussian window with σ = 1.5, K1 = 0.01, K2 = 0.03, over
/// the 'valid' region (no padding), averaged over pixels and channels.
/// python_check/metrics.py implements the same definition for the OIDN baseline.
///
/// ```
/// use lightspeed::metrics::ssim_srgb;
/// let a: Vec<f32> = (0..3 * 16 * 16).map(|i| (i % 7) as f32 / 7.0).collect();
/// assert!((ssim_srgb(&a, &a, 3, 16, 16) - 1.0).abs() < 1e-9);
/// ```
pub fn ssim_srgb(a: &[f32], b: &[f32], c: usize, h: usize, w: usize) -> f64 {
    assert_eq!(a.len(), c * h * w, "ssim: image a is not {c}x{h}x{w}");
    assert_eq!(b.len(), c * h * w, "ssim: image b is not {c}x{h}x{w}");
    assert!(h >= 11 && w >= 11, "ssim needs at least 11x11 pixels");
    let g = gaussian_window();
    let (c1, c2) = SSIM_C1_C2;
    let mut total = 0.0;
    let mut count = 0usize;
    for ch in 0..c {
        let plane = |img: &[f32]| -> Vec<f64> {
            img[ch * h * w..(ch + 1) * h * w]
                .iter()
                .map(|&v| f64::from(linear_to_srgb(v)))
                .collect()
        };
        let (x, y) = (plane(a), plane(b));
        let xx: Vec<f64> = x.iter().map(|v| v * v).collect();
        let yy: Vec<f64> = y.iter().map(|v| v * v).collect();
        let xy: Vec<f64> = x.iter().zip(&y).map(|(p, q)| p * q).collect();
        let (mx, my) = (blur_valid(&x, h, w, &g), blur_valid(&y, h, w, &g));
        let (sxx, syy, sxy) = (
            blur_valid(&xx, h, w, &g),
            blur_valid(&yy, h, w, &g),
            blur_valid(&xy, h, w, &g),
        );
        for i in 0..mx.len() {
            let (vx, vy, cov) = (
                sxx[i] - mx[i] * mx[i],
                syy[i] - my[i] * my[i],
                sxy[i] - mx[i] * my[i],
            );
            total += ((2.0 * mx[i] * my[i] + c1) * (2.0 * cov + c2))
                / ((mx[i] * mx[i] + my[i] * my[i] + c1) * (vx + vy + c2));
            count += 1;
        }
    }
    total / count as f64
}

/// The highest PSNR a view counts with in a mean: identical images (+inf) would swamp it.
pub const PSNR_CAP_DB: f64 = 100.0;

/// One view's PSNR as every mean over views counts it: [`psnr_srgb`] capped at
/// [`PSNR_CAP_DB`].
pub fn view_psnr(a: &[f32], b: &[f32]) -> f64 {
    psnr_srgb(a, b).min(PSNR_CAP_DB)
}

/// Mean [`view_psnr`] of `outputs` against `refs` (pairs in order; 0 views: 0).
pub fn mean_psnr<A: AsRef<[f32]>, B: AsRef<[f32]>>(outputs: &[A], refs: &[B]) -> f64 {
    outputs
        .iter()
        .zip(refs)
        .map(|(p, r)| view_psnr(p.as_ref(), r.as_ref()))
        .sum::<f64>()
        / outputs.len().max(1) as f64
}

/// The quality of a set of views (clamped sRGB, peak 1): what `eval`, `study` and the
/// trainer's report print.
#[derive(Debug, Clone, PartialEq)]
pub struct SetScore {
    /// [`view_psnr`] of each view, in order.
    pub per_view_psnr: Vec<f64>,
    /// Their mean.
    pub psnr_db: f64,
    /// Mean [`ssim_srgb`].
    pub ssim: f64,
    /// Mean [`flip_srgb`].
    pub flip: f64,
}

/// PSNR, SSIM and ꟻLIP of each 3×`h`×`w` output against its reference, and their means: the
/// one scoring function of the project. The views are scored in parallel and summed in order,
/// so the means do not depend on the thread count.
pub fn score_views<A, B>(outputs: &[A], refs: &[B], h: usize, w: usize) -> SetScore
where
    A: AsRef<[f32]> + Sync,
    B: AsRef<[f32]> + Sync,
{
    use rayon::prelude::*;
    let n = outputs.len().min(refs.len());
    let per: Vec<(f64, f64, f64)> = (0..n)
        .into_par_iter()
        .map(|i| {
            let (p, r) = (outputs[i].as_ref(), refs[i].as_ref());
            (
                view_psnr(p, r),
                ssim_srgb(p, r, 3, h, w),
                flip_srgb(p, r, h, w),
            )
        })
        .collect();
    let mean = |f: fn(&(f64, f64, f64)) -> f64| per.iter().map(f).sum::<f64>() / n.max(1) as f64;
    SetScore {
        psnr_db: mean(|v| v.0),
        ssim: mean(|v| v.1),
        flip: mean(|v| v.2),
        per_view_psnr: per.iter().map(|v| v.0).collect(),
    }
}

/// Pearson correlation coefficient R of two equally long series (e.g. the clamped sRGB pixel
/// values of denoised and reference images). NaN when either is constant.
pub fn pearson_r(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma) * (x - ma);
        sbb += (y - mb) * (y - mb);
    }
    sab / (saa * sbb).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn srgb_and_psnr() {
        assert_eq!(linear_to_srgb(0.0), 0.0);
        assert!((linear_to_srgb(1.0) - 1.0).abs() < 1e-6);
        assert!((linear_to_srgb(0.18) - 0.4614).abs() < 1e-3);
        assert!((linear_to_srgb(5.0) - 1.0).abs() < 1e-6);
        // sRGB 0.5 vs 0.4 everywhere: MSE 0.01 -> 20 dB
        let a = vec![0.214_041_14_f32; 10];
        let b = vec![0.132_868_3_f32; 10];
        assert!(
            (psnr_srgb(&a, &b) - 20.0).abs() < 0.01,
            "{}",
            psnr_srgb(&a, &b)
        );
        assert!(psnr_srgb(&a, &a).is_infinite());
    }

    #[test]
    fn ssim_falls_with_noise_and_r_is_a_correlation() {
        let (c, h, w) = (3, 24, 24);
        let clean: Vec<f32> = (0..c * h * w)
            .map(|i| 0.2 + 0.3 * (((i % w) as f32) / w as f32))
            .collect();
        let noisy = |amp: f32| -> Vec<f32> {
            clean
                .iter()
                .enumerate()
                .map(|(i, v)| v + amp * (((i * 7919) % 13) as f32 / 13.0 - 0.5))
                .collect()
        };
        let (s1, s2) = (
            ssim_srgb(&noisy(0.05), &clean, c, h, w),
            ssim_srgb(&noisy(0.2), &clean, c, h, w),
        );
        assert!(s1 < 1.0 && s2 < s1 && s2 > 0.0, "{s1} {s2}");
        // SSIM is symmetric
        let s1b = ssim_srgb(&clean, &noisy(0.05), c, h, w);
        assert!((s1 - s1b).abs() < 1e-12);
        let a = [1.0, 2.0, 3.0, 4.0];
        assert!((pearson_r(&a, &[2.0, 4.0, 6.0, 8.0]) - 1.0).abs() < 1e-12);
        assert!((pearson_r(&a, &[4.0, 3.0, 2.0, 1.0]) + 1.0).abs() < 1e-12);
    }
}
