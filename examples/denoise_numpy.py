"""Denoise the committed sample in memory from Python and print the PSNR of each frame.

    MATURIN_PEP517_ARGS="--profile dev" python_check/.venv/bin/pip install ./python   # once
    python_check/.venv/bin/python examples/denoise_numpy.py

(`pip install ./python` without the variable builds the optimised extension: slower to build,
faster to run.) A renderer would pass its own float32 buffers instead of read_exr's.
"""
from pathlib import Path

import numpy as np

import lightspeed


def srgb(x):
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def psnr(a, b):
    """PSNR on clamped sRGB values, peak 1, as lightspeed reports it."""
    return 10 * np.log10(1.0 / np.mean((srgb(a) - srgb(b)) ** 2))


sample = Path(__file__).resolve().parents[1] / "samples" / "plaza48"
den = lightspeed.Denoiser()  # the built-in default model on tract
print(den)
for noisy in sorted(sample.glob("*.noisy.exr"))[:8]:
    p = lightspeed.read_exr(noisy)
    color = np.ascontiguousarray(p["Combined"][..., :3])
    y = den.denoise(
        color,
        albedo=p["Diffuse Color"] + p["Glossy Color"],
        roughness=p["Glossy Direct"] + p["Glossy Indirect"],
        normal=p["Normal"],
    )
    ref = lightspeed.read_exr(str(noisy).replace(".noisy.exr", ".ref.exr"))["Combined"][..., :3]
    print(f"{noisy.name}: noisy {psnr(color, ref):.2f} dB -> denoised {psnr(y, ref):.2f} dB")
