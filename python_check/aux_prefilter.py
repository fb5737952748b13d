"""Prefilter a dataset's 1-spp aux passes with OIDN, as OIDN does for users without clean aux.

Usage: python aux_prefilter.py DATASET_DIR --out NEW_DIR [--quality high]

For each view of DATASET_DIR's manifest, OIDN's RT filter denoises the 1-spp albedo (Diffuse
Color + Glossy Color, lightspeed's `albedo` feature; and Denoising Albedo, OIDN's own) and the
normals (Normal; Denoising Normal) on their own, the way OIDN's documentation prefilters noisy
aux ("albedo" or "normal" bound as the only input). NEW_DIR gets each noisy file with a
``CleanAux`` view layer holding the prefiltered passes (Glossy Color 0, the albedo sum in
Diffuse Color; the other passes copied from the 1-spp layer), so `lightspeed eval NEW_DIR --aux
clean` and `oidn_baseline.py NEW_DIR --aux clean` score what prefiltering gives. Where the
source file has a real clean layer, the RMSE of the prefiltered albedo and normal against it is
printed. An existing clean layer is replaced. NEW_DIR must not exist; it is written under a
temporary name and renamed.
"""
import argparse
import csv
import os
import shutil
import sys

import numpy as np
import OpenEXR
import pyoidn

CLEAN = "CleanAux"


def fail(msg):
    print(f"aux_prefilter: {msg}", file=sys.stderr)
    sys.exit(2)


def prefilter(img, kind, quality, device):
    """OIDN's RT filter on one aux image (kind 'albedo' or 'normal'), H×W×3 float32."""
    img = np.ascontiguousarray(img, dtype=np.float32)
    out = np.empty_like(img)
    with pyoidn.Filter(device, pyoidn.OIDN_FILTER_TYPE_RT) as f:
        f.set_image(kind, img, pyoidn.OIDN_FORMAT_FLOAT3)
        f.set_image(pyoidn.OIDN_IMAGE_OUTPUT, out, pyoidn.OIDN_FORMAT_FLOAT3)
        f.set_quality(quality)
        f.commit()
        f.execute()
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--out", required=True)
    ap.add_argument("--quality", default="high", choices=("fast", "balanced", "high"))
    a = ap.parse_args()
    q = {"fast": pyoidn.OIDN_QUALITY_FAST, "balanced": pyoidn.OIDN_QUALITY_BALANCED,
         "high": pyoidn.OIDN_QUALITY_HIGH}[a.quality]
    if os.path.exists(a.out):
        fail(f"{a.out}: exists (a new folder is written; nothing is overwritten)")
    man = os.path.join(a.dataset, "manifest.csv")
    if not os.path.isfile(man):
        fail(f"{man}: no such file")
    with open(man, newline="") as f:
        reader = csv.DictReader(f)
        cols, rows = reader.fieldnames, list(reader)
    if "spp_aux" not in cols:
        cols.insert(cols.index("spp_ref") + 1, "spp_aux")
    device = pyoidn.Device(pyoidn.OIDN_DEVICE_TYPE_CPU)
    device.commit()
    tmp = a.out.rstrip("/") + ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    err = {"albedo": [], "normal": []}
    for i, r in enumerate(rows):
        src = os.path.join(a.dataset, r["noisy_file"])
        parts = list(OpenEXR.File(src, separate_channels=True).parts)
        main_parts = [p for p in parts if not p.name().startswith(CLEAN + ".")]
        real = {p.name()[len(CLEAN) + 1:]: p for p in parts if p.name().startswith(CLEAN + ".")}
        by = {p.name().split(".", 1)[1]: p for p in main_parts}

        def rgb(part, letters="RGB"):
            return np.stack([np.asarray(part.channels[f"{part.name()}.{c}"].pixels, np.float32)
                             for c in letters], axis=-1)

        alb = rgb(by["Diffuse Color"]) + rgb(by["Glossy Color"])
        nrm = rgb(by["Normal"], "XYZ")
        new = {
            "Diffuse Color": ("RGB", prefilter(np.clip(alb, 0, 1), "albedo", q, device)),
            "Glossy Color": ("RGB", np.zeros_like(alb)),
            "Normal": ("XYZ", prefilter(np.clip(nrm, -1, 1), "normal", q, device)),
            "Denoising Albedo": ("RGB", prefilter(np.clip(rgb(by["Denoising Albedo"]), 0, 1), "albedo", q, device)),
            "Denoising Normal": ("XYZ", prefilter(np.clip(rgb(by["Denoising Normal"], "XYZ"), -1, 1), "normal", q, device)),
        }
        if "Diffuse Color" in real:
            ra = rgb(real["Diffuse Color"]) + rgb(real["Glossy Color"])
            err["albedo"].append(float(np.sqrt(np.mean((new["Diffuse Color"][1] - ra) ** 2))))
            err["normal"].append(float(np.sqrt(np.mean((new["Normal"][1] - rgb(real["Normal"], "XYZ")) ** 2))))
        extra = []
        for name, part in by.items():
            if name == "Combined":
                continue
            if name in new:
                letters, img = new[name]
                chans = {f"{CLEAN}.{name}.{c}": img[..., k].astype(np.float16) for k, c in enumerate(letters)}
            else:
                chans = {f"{CLEAN}.{k.split('.', 1)[1]}": v.pixels for k, v in part.channels.items()}
            header = dict(part.header)
            header["name"] = f"{CLEAN}.{name}"
            extra.append(OpenEXR.Part(header, chans, name=f"{CLEAN}.{name}"))
        OpenEXR.File(main_parts + extra).write(os.path.join(tmp, r["noisy_file"]))
        shutil.copyfile(os.path.join(a.dataset, r["ref_file"]), os.path.join(tmp, r["ref_file"]))
        r["spp_aux"] = "0"
        print(f"\r{i + 1}/{len(rows)} views", end="", file=sys.stderr)
    print(file=sys.stderr)
    with open(os.path.join(tmp, "manifest.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, a.out)
    if err["albedo"]:
        print(f"RMSE against the real clean layer over {len(err['albedo'])} views: albedo "
              f"{np.mean(err['albedo']):.4f}, normal {np.mean(err['normal']):.4f}")
    print(f"aux_prefilter: {len(rows)} views -> {a.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
