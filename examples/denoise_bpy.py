"""Render a frame with Blender (bpy) and denoise it in the same process.

    python3 -m pip install -r dataset/requirements.txt   # bpy 5.0.1 (Python 3.11, numpy 1.x)
    python3 -m pip install ./python                      # lightspeed, into the same Python
    python3 examples/denoise_bpy.py [--scene-id 3] [--spp-ref 64]

Builds one scene of the structured family (dataset/structured_scenes.py), renders it at 1 spp
with the passes the default model reads, denoises the frame in memory, renders a reference and
prints the PSNR of both against it. The render settings are the dataset's
(dataset/render_cycles.py). bpy hands a render's passes to Python only through a file (the
Render Result image holds no pixels in background mode), so each render goes through one
multilayer EXR in a temporary folder, read back with lightspeed.read_exr; the denoising itself
never touches the disk. A simulator that keeps its own G-buffer passes its arrays directly.
"""
import argparse
import math
import os
import sys
import tempfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "dataset"))

try:
    import bpy  # noqa: F401
except ImportError:
    sys.exit("this example needs Blender's Python module: python3 -m pip install bpy==5.0.1 (Python 3.11)")
try:
    import lightspeed
except ImportError:
    sys.exit("this example needs the lightspeed package in Blender's Python: python3 -m pip install ./python")

import random_scenes  # noqa: E402  (beside render_cycles.py)
import render_cycles  # noqa: E402
import structured_scenes  # noqa: E402


def srgb(x):
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def psnr(a, b):
    """PSNR on clamped sRGB values, peak 1, as lightspeed reports it."""
    return 10 * np.log10(1.0 / np.mean((srgb(a) - srgb(b)) ** 2))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene-id", type=int, default=3, help="structured scene id (default 3)")
    ap.add_argument("--seed", type=int, default=0, help="family seed (default 0)")
    ap.add_argument("--spp-ref", type=int, default=64, help="samples per pixel of the reference (default 64)")
    ap.add_argument("--resolution", type=int, default=64, help="square frame size (default 64)")
    ap.add_argument("--runtime", default="tract", help="lightspeed runtime (default tract)")
    a = ap.parse_args()

    args = render_cycles.parse_args(["--out", "unused", "--family", "structured",
                                     "--resolution", str(a.resolution)])
    args.builtin = True  # the scene is built here, so the Roughness AOV is added
    scene = bpy.context.scene
    random_scenes.clear_scene(scene)
    layers = render_cycles.setup_render(scene, args)
    cam = render_cycles.camera(scene, args)
    points, info = structured_scenes.StructuredScene(a.seed, a.scene_id).build(scene, 1, 1, 1.2, 1.2)
    if not points:
        sys.exit(f"structured scene {a.scene_id}: no free camera position; try another --scene-id")
    x, y, z, hs = points[0]
    render_cycles.place(cam, dict(pos=(x, y, z + hs[0]), yaw_deg=30.0, pitch_deg=-5.0))
    den = lightspeed.Denoiser(runtime=a.runtime)
    print(f"scene {a.scene_id}: {info['layout']}, {info['lighting']}; {den}")

    with tempfile.TemporaryDirectory() as tmp:
        view = dict(pos=(x, y, z + hs[0]), yaw_deg=30.0, pitch_deg=-5.0)
        # the dataset's exposure rule: a quick probe sets Cycles' film exposure
        render_cycles.auto_exposure(SimpleNamespace(scene=scene, layers=layers, cam=cam, meta_dir=tmp), [view], 0.25)
        render_cycles.place(cam, view)
        noisy_p, ref_p = os.path.join(tmp, "noisy.exr"), os.path.join(tmp, "ref.exr")
        render_cycles.set_passes(layers, True)
        render_cycles.render_to(scene, noisy_p, 1, 1)
        render_cycles.set_passes(layers, False)
        render_cycles.render_to(scene, ref_p, a.spp_ref, 2)
        p = lightspeed.read_exr(noisy_p)
        ref = lightspeed.read_exr(ref_p)["Combined"][..., :3]

    color = np.ascontiguousarray(p["Combined"][..., :3])
    out = den.denoise(
        color,
        albedo=p["Diffuse Color"] + p["Glossy Color"],
        normal=p["Normal"],
        roughness=p["Glossy Direct"] + p["Glossy Indirect"],
    )
    assert out.shape == color.shape and np.isfinite(out).all()
    print(f"noisy {psnr(color, ref):.2f} dB -> denoised {psnr(out, ref):.2f} dB "
          f"(against {a.spp_ref} spp; exposure {scene.cycles.film_exposure:.3g})")
    if not math.isfinite(psnr(out, ref)):
        sys.exit(1)


if __name__ == "__main__":
    main()
