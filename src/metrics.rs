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
}
