"""Contact sheet of noisy against clean aux buffers, and of what each gives a denoiser.

Usage: python aux_sheet.py DATASET_DIR --views view_00012,view_00090 --out sheet.png
       [--outputs DIR_A,DIR_B] [--labels A,B] [--scale 2]

One row per view, each tile 64×64 (times --scale): the 1-spp colour, the albedo (Diffuse + Glossy
Color, as the `albedo` feature) and the normal of the 1-spp layer, the same two of the
``CleanAux`` layer, then the denoised frames found in each --outputs folder (`lightspeed denoise
--format exr` output, NAME.noisy.exr), then the reference. Colour is shown as clamped sRGB, the
normal as 0.5 + 0.5·n. The legend goes to stdout (no font here: the PNG has no text).
"""
import argparse
import os
import struct
import sys
import zlib

import numpy as np
import OpenEXR

CLEAN = "CleanAux"


def channels(path):
    with OpenEXR.File(path, separate_channels=True) as f:
        out = {}
        for part in f.parts:
            for name, ch in part.channels.items():
                out[name] = np.asarray(ch.pixels, dtype=np.float32)
        return out


def rgb(ch, prefix, letters="RGB"):
    return np.stack([ch[f"{prefix}.{c}"] for c in letters], axis=-1)


def srgb(x):
    x = np.clip(np.nan_to_num(x), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def write_png(path, img):
    h, w, _ = img.shape
    raw = b"".join(b"\x00" + img[y].tobytes() for y in range(h))

    def chunk(kind, data):
        c = kind + data
        return struct.pack(">I", len(data)) + c + struct.pack(">I", zlib.crc32(c) & 0xFFFFFFFF)

    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b"")
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        f.write(png)
    os.replace(tmp, path)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--views", required=True, help="comma-separated view names (view_00012,...)")
    ap.add_argument("--outputs", default="", help="comma-separated folders of denoised EXRs")
    ap.add_argument("--labels", default="", help="their names, for the legend")
    ap.add_argument("--scale", type=int, default=2)
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    outs = [d for d in a.outputs.split(",") if d]
    labels = [s for s in a.labels.split(",") if s] or outs
    rows = []
    for v in [s for s in a.views.split(",") if s]:
        noisy = os.path.join(a.dataset, f"{v}.noisy.exr")
        if not os.path.isfile(noisy):
            print(f"{noisy}: no such file", file=sys.stderr)
            return 2
        ch = channels(noisy)
        if f"{CLEAN}.Normal.X" not in ch:
            print(f"{noisy}: no clean aux passes (view layer '{CLEAN}')", file=sys.stderr)
            return 2
        tiles = [srgb(rgb(ch, "ViewLayer.Combined"))]
        for layer in ("ViewLayer", CLEAN):
            alb = rgb(ch, f"{layer}.Diffuse Color") + rgb(ch, f"{layer}.Glossy Color")
            tiles += [srgb(alb), np.clip(0.5 + 0.5 * rgb(ch, f"{layer}.Normal", "XYZ"), 0, 1)]
        for d in outs:
            o = channels(os.path.join(d, f"{v}.noisy.exr"))
            tiles.append(srgb(np.stack([o[c] for c in "RGB"], axis=-1)))
        tiles.append(srgb(rgb(channels(os.path.join(a.dataset, f"{v}.ref.exr")), "ViewLayer.Combined")))
        gap = np.ones((tiles[0].shape[0], 2, 3), np.float32)
        rows.append(np.concatenate(sum([[t, gap] for t in tiles], [])[:-1], axis=1))
        rows.append(np.ones((2, rows[-1].shape[1], 3), np.float32))
    img = np.concatenate(rows[:-1], axis=0)
    img = np.repeat(np.repeat(img, a.scale, axis=0), a.scale, axis=1)
    write_png(a.out, (img * 255 + 0.5).astype(np.uint8))
    cols = ["noisy 1 spp", "albedo 1 spp", "normal 1 spp", "albedo clean", "normal clean"]
    print(" | ".join(cols + labels + ["reference"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
