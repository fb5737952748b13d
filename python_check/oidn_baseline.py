"""Intel Open Image Denoise (PyPI pyoidn, OIDN 2.5) on a lightspeed dataset split: the outside
yardstick for `lightspeed eval` and `lightspeed bench` (`--with-oidn PATH`).

Usage: python oidn_baseline.py DATASET_DIR --split test --out oidn.json [--qualities fast,high]
       [--limit N] [--aux noisy|clean] [--save-frames DIR]

For each view of the split (manifest.csv) it reads the 1-spp render's Combined, Denoising
Albedo and Denoising Normal passes (Cycles' denoising data, what Blender itself feeds OIDN) and
the 512-spp reference's Combined pass (with `--aux clean`, the albedo and normal of the noisy
file's clean-aux view layer `CleanAux` instead: render_cycles.py --clean-aux N; OIDN then runs
with cleanAux on, as its documentation asks for noise-free aux), runs OIDN's RT filter (hdr=True, albedo + normal, CPU)
at each quality, and records PSNR, SSIM, R, FLIP (python_check/metrics.py: the same
definitions as lightspeed's; FLIP by NVIDIA's flip-evaluator) and the per-frame latency
(median over frames of the `denoise` call, after one warm-up call). Radiance is sanitised as lightspeed does (NaN/inf → 0, clamped to [0, 256]).
"""
import argparse
import csv
import json
import os
import sys
import time

import numpy as np
import OpenEXR
import pyoidn

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import metrics  # noqa: E402


def read_channels(path):
    chans = {}
    with OpenEXR.File(path, separate_channels=True) as f:
        for part in f.parts:
            for name, ch in part.channels.items():
                chans[name] = np.asarray(ch.pixels, dtype=np.float32)
    return chans


CLEAN_AUX_LAYER = "CleanAux"


def split_layers(chans):
    """(the 1-spp layer's channels, the clean-aux layer's): Blender names a channel
    'LAYER.PASS.C'; the clean-aux layer's Combined is never the colour."""
    clean = {k: v for k, v in chans.items() if k.startswith(CLEAN_AUX_LAYER + ".")}
    main = {k: v for k, v in chans.items() if not k.startswith(CLEAN_AUX_LAYER + ".")}
    return main, clean


def pass_rgb(chans, path, names, suffixes=("R", "G", "B")):
    for pass_name in names:
        found = []
        for s in suffixes:
            hits = [k for k in chans if k.endswith(f"{pass_name}.{s}") or k == f"{pass_name}.{s}"]
            if not hits:
                break
            found.append(chans[hits[0]])
        if len(found) == len(suffixes):
            return np.stack(found, axis=-1)  # H, W, 3
    raise SystemExit(f"{path}: no {' / '.join(names)} pass (channels {sorted(chans)[:8]}...)")


def sanitize_radiance(x):
    return np.clip(np.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0), 0.0, 256.0)


def write_frame(path, rgb):
    """One denoised frame (H, W, 3 float) as an EXR with the pass lightspeed reads as colour
    ('ViewLayer.Combined.R/G/B'), written to a temporary name and renamed."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    rgb = np.ascontiguousarray(rgb, dtype=np.float32)
    channels = {f"ViewLayer.Combined.{c}": np.ascontiguousarray(rgb[..., k]) for k, c in enumerate("RGB")}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    tmp = path + ".tmp.exr"
    with OpenEXR.File(header, channels) as f:
        f.write(tmp)
    os.replace(tmp, path)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--split", default="test", help="train, val, test or all (default test)")
    ap.add_argument("--out", required=True, help="JSON file to write")
    ap.add_argument("--qualities", default="fast,high", help="OIDN qualities (fast,balanced,high)")
    ap.add_argument("--limit", type=int, default=0, help="use at most N views (0 = all)")
    ap.add_argument("--aux", choices=("noisy", "clean"), default="noisy",
                    help="albedo and normal from the 1-spp render (noisy, default) or from the "
                         f"file's clean-aux view layer '{CLEAN_AUX_LAYER}' (clean)")
    ap.add_argument("--save-frames", metavar="DIR",
                    help="also write each quality's denoised frames, DIR/oidn_<quality>/<noisy file name> "
                         "(EXR, pass Combined, float), and record DIR in the JSON: `lightspeed eval` "
                         "reads them for the temporal metrics of camera paths")
    ap.add_argument("--no-clean-aux-flag", action="store_true",
                    help="with --aux clean, still run OIDN with cleanAux off (as for noisy aux)")
    a = ap.parse_args()

    manifest = os.path.join(a.dataset, "manifest.csv")
    if not os.path.isfile(manifest):
        print(f"{manifest}: no such file", file=sys.stderr)
        return 2
    with open(manifest, newline="") as f:
        rows = [r for r in csv.DictReader(f) if a.split == "all" or r["split"] == a.split]
    if a.limit > 0:
        rows = [rows[i * len(rows) // a.limit] for i in range(min(a.limit, len(rows)))]
    if not rows:
        print(f"{manifest}: no views in split '{a.split}'", file=sys.stderr)
        return 2

    frames = []
    for r in rows:
        n = os.path.join(a.dataset, r["noisy_file"])
        ref = os.path.join(a.dataset, r["ref_file"])
        cn, clean = split_layers(read_channels(n))
        cr, _ = split_layers(read_channels(ref))
        aux, aux_name = cn, n
        if a.aux == "clean":
            if not clean:
                print(f"{n}: no clean aux passes (view layer '{CLEAN_AUX_LAYER}'; render them with "
                      "render_cycles.py --clean-aux N)", file=sys.stderr)
                return 2
            aux, aux_name = clean, f"{n} (view layer {CLEAN_AUX_LAYER})"
        color = sanitize_radiance(pass_rgb(cn, n, ["Combined"]))
        albedo = np.clip(np.nan_to_num(pass_rgb(aux, aux_name, ["Denoising Albedo", "DenoisingAlbedo"])), 0, 1)
        normal = np.clip(np.nan_to_num(pass_rgb(aux, aux_name, ["Denoising Normal", "DenoisingNormal"],
                                                ("X", "Y", "Z"))), -1, 1)
        reference = sanitize_radiance(pass_rgb(cr, ref, ["Combined"]))
        frames.append((r["noisy_file"], color, albedo, normal, reference))

    def planar(img):
        return np.transpose(img, (2, 0, 1))

    # OIDN's cleanAux: the aux are noise-free (a G-buffer, or prefiltered), so its filter
    # trusts them; with 1-spp aux it is left off and OIDN's own model copes with their noise
    clean = a.aux == "clean" and not a.no_clean_aux_flag
    out_rows = []
    noisy_psnr = [metrics.psnr_srgb(planar(c), planar(t)) for _, c, _, _, t in frames]
    for q in [s.strip() for s in a.qualities.split(",") if s.strip()]:
        name, c, al, nm, _ = frames[0]
        pyoidn.denoise(c, al, nm, hdr=True, clean_aux=clean, quality=q)  # warm-up (builds the filter)
        psnr, ssim, flip, ms, xs, ys = [], [], [], [], [], []
        for name, c, al, nm, t in frames:
            t0 = time.perf_counter()
            y = pyoidn.denoise(c, al, nm, hdr=True, clean_aux=clean, quality=q)
            ms.append((time.perf_counter() - t0) * 1000.0)
            if a.save_frames:
                write_frame(os.path.join(a.save_frames, f"oidn_{q}", name), y)
            y, t = planar(y), planar(t)
            psnr.append(metrics.psnr_srgb(y, t))
            ssim.append(metrics.ssim_srgb(y, t))
            flip.append(metrics.flip_srgb(y, t))
            xs.append(metrics.linear_to_srgb(y).ravel())
            ys.append(metrics.linear_to_srgb(t).ravel())
        med = float(np.median(ms))
        out_rows.append({
            "method": f"oidn {q}",
            "runtime": "oidn",
            "precision": "fp32",
            "frames": len(frames),
            "psnr_db": float(np.mean(psnr)),
            "ssim": float(np.mean(ssim)),
            "flip": float(np.mean(flip)),
            "r": metrics.pearson_r(np.concatenate(xs), np.concatenate(ys)),
            "ms_per_frame": med,
            "frames_per_s": 1000.0 / med,
            "per_frame_psnr": psnr,
        })
        print(f"oidn {q}: PSNR {out_rows[-1]['psnr_db']:.3f} dB, SSIM {out_rows[-1]['ssim']:.4f}, "
              f"{med:.2f} ms/frame over {len(frames)} frames", file=sys.stderr)
    doc = {
        "schema": "lightspeed-eval-1",
        "dataset": os.path.abspath(a.dataset),
        "split": a.split,
        "aux": a.aux,
        "frames": len(frames),
        "files": [f[0] for f in frames],
        "noisy_psnr_db": float(np.mean(noisy_psnr)),
        "oidn_version": getattr(pyoidn.version, "__version__", "2.5"),
        "threads": os.cpu_count(),
        "rows": out_rows,
    }
    if a.save_frames:
        doc["frames_dir"] = os.path.relpath(os.path.abspath(a.save_frames),
                                            os.path.dirname(os.path.abspath(a.out)))
    tmp = a.out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(doc, f, indent=1)
    os.replace(tmp, a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
