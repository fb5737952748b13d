"""lightspeed's image metrics in numpy, the same definitions as src/metrics.rs:

- PSNR on linear images clamped to [0, 1] and sRGB-encoded, peak 1: 10·log10(1 / MSE).
- SSIM (Wang et al. 2004) on the same sRGB values: 11×11 Gaussian window, σ = 1.5,
  K1 = 0.01, K2 = 0.03, 'valid' region, mean over pixels and channels.
- R: Pearson correlation of the sRGB pixel values.

Images are float arrays shaped (3, H, W) (planar, as lightspeed stores them).
- FLIP: NVIDIA's LDR FLIP (flip-evaluator) on the same values quantised to 8 bits.

Run as a script, `python metrics.py A.f32 B.f32 C,H,W` prints "psnr ssim flip" of two raw
little-endian float32 images (A the test image, B the reference) (tests/eval.rs checks it against the Rust implementation).
"""
import sys

import numpy as np


def linear_to_srgb(v):
    v = np.where(np.isfinite(v), v, 0.0)
    v = np.clip(v.astype(np.float64), 0.0, 1.0)
    return np.where(v <= 0.0031308, 12.92 * v, 1.055 * np.power(v, 1.0 / 2.4) - 0.055)


def psnr_srgb(a, b):
    d = linear_to_srgb(a) - linear_to_srgb(b)
    mse = float(np.mean(d * d))
    return float("inf") if mse == 0 else 10.0 * np.log10(1.0 / mse)


def _window():
    x = np.arange(11, dtype=np.float64) - 5.0
    g = np.exp(-x * x / (2 * 1.5 * 1.5))
    return g / g.sum()


def _blur_valid(x, g):
    # separable 'valid' filtering: rows then columns
    h, w = x.shape
    tmp = sum(g[k] * x[:, k:w - 10 + k] for k in range(11))
    return sum(g[k] * tmp[k:h - 10 + k, :] for k in range(11))


def ssim_srgb(a, b):
    g = _window()
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    vals = []
    for ch in range(a.shape[0]):
        x, y = linear_to_srgb(a[ch]), linear_to_srgb(b[ch])
        mx, my = _blur_valid(x, g), _blur_valid(y, g)
        vx = _blur_valid(x * x, g) - mx * mx
        vy = _blur_valid(y * y, g) - my * my
        cov = _blur_valid(x * y, g) - mx * my
        s = ((2 * mx * my + c1) * (2 * cov + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
        vals.append(s)
    return float(np.mean(np.stack(vals)))


def pearson_r(a, b):
    return float(np.corrcoef(np.ravel(a), np.ravel(b))[0, 1])


def flip_srgb(test, reference):
    """Mean LDR FLIP (NVIDIA's flip-evaluator) of two linear CxHxW images, compared as 8-bit
    sRGB after clamping, at the default 67 pixels per degree: lightspeed's `flip_srgb`."""
    import flip_evaluator

    def srgb8(x):
        v = np.round(linear_to_srgb(np.asarray(x, dtype=np.float32)) * 255.0) / 255.0
        return np.ascontiguousarray(np.transpose(v, (1, 2, 0)).astype(np.float32))

    _, mean, _ = flip_evaluator.evaluate(srgb8(reference), srgb8(test), "LDR",
                                         applyMagma=False)
    return float(mean)


if __name__ == "__main__":
    if len(sys.argv) != 4:
        print(__doc__.strip(), file=sys.stderr)
        sys.exit(2)
    shape = [int(v) for v in sys.argv[3].split(",")]
    a = np.fromfile(sys.argv[1], dtype="<f4").reshape(shape)
    b = np.fromfile(sys.argv[2], dtype="<f4").reshape(shape)
    print(f"{psnr_srgb(a, b):.9f} {ssim_srgb(a, b):.9f} {flip_srgb(a, b):.9f}")
