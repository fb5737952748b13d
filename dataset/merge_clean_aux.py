"""Give an existing dataset folder the clean aux passes of another render of the same views.

Usage: python merge_clean_aux.py DATASET_DIR --from RENDER_DIR --out OUT_DIR

DATASET_DIR is a render_cycles.py folder rendered without clean aux (its 1-spp frames are the
ones to keep, e.g. a committed sample that models are scored on). RENDER_DIR holds the same
views (the same view ids, the same cameras) rendered with ``render_cycles.py --clean-aux N``.
OUT_DIR gets, for every view of DATASET_DIR's manifest, its noisy file with the ``CleanAux``
view layer of RENDER_DIR's file added (the 1-spp passes kept bit for bit; the layer's
Combined, which nothing reads, left out), its reference file
copied, and its manifest with ``spp_aux`` filled in. The cameras of the two manifests must
agree (1e-5), or nothing is written.

Run it with the Python that has OpenEXR (python_check/.venv: ``pip install -r
python_check/requirements.txt``); bpy's Python has no EXR writer. Exit code 2 on bad input
(one line naming the file), no partial output: OUT_DIR is written under a temporary name and
renamed at the end.
"""
import argparse
import csv
import json
import os
import shutil
import sys

import numpy as np
import OpenEXR

CLEAN_AUX_LAYER = "CleanAux"


def window(part):
    """A part's data window as (x0, y0, x1, y1)."""
    return tuple(int(v) for v in np.asarray(part.header["dataWindow"]).ravel())


def fail(msg):
    print(f"merge_clean_aux: {msg}", file=sys.stderr)
    sys.exit(2)


def read_manifest(d):
    path = os.path.join(d, "manifest.csv")
    if not os.path.isfile(path):
        fail(f"{path}: no such file (not a render_cycles.py folder)")
    with open(path, newline="") as f:
        r = csv.DictReader(f)
        return r.fieldnames, {row["view"]: row for row in r}


def clean_parts(path):
    try:
        f = OpenEXR.File(path, separate_channels=True)
    except Exception as e:  # noqa: BLE001 (OpenEXR raises plain exceptions)
        fail(f"{path}: not a readable EXR ({e})")
    # its Combined (Blender writes one for every layer) is never read: left out, a quarter of
    # the layer's bytes
    parts = [p for p in f.parts if p.name().startswith(CLEAN_AUX_LAYER + ".")
             and p.name() != CLEAN_AUX_LAYER + ".Combined"]
    if not parts:
        fail(f"{path}: no view layer '{CLEAN_AUX_LAYER}' (render it with render_cycles.py --clean-aux N)")
    return parts


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset", help="folder whose 1-spp frames are kept")
    ap.add_argument("--from", dest="source", required=True,
                    help="folder with the same views rendered with --clean-aux N")
    ap.add_argument("--out", required=True, help="new folder to write (must not exist)")
    a = ap.parse_args()
    if os.path.exists(a.out):
        fail(f"{a.out}: exists (the merge writes a new folder; it never overwrites)")
    cols, rows = read_manifest(a.dataset)
    _, src = read_manifest(a.source)
    if "spp_aux" not in cols:
        cols.insert(cols.index("spp_ref") + 1, "spp_aux")
    for view, row in rows.items():
        s = src.get(view)
        if s is None:
            fail(f"{os.path.join(a.source, 'manifest.csv')}: no view {view} (of {a.dataset})")
        for k in (f"m{r}{c}" for r in range(4) for c in range(4)):
            if abs(float(row[k]) - float(s[k])) > 1e-5:
                fail(f"{os.path.join(a.source, 'manifest.csv')}: view {view} has another camera "
                     f"({k} {s[k]} vs {row[k]}): not the same view")
        if int(s.get("spp_aux") or 0) < 1:
            fail(f"{os.path.join(a.source, 'manifest.csv')}: view {view} has no clean aux (spp_aux 0)")

    tmp = a.out.rstrip("/") + ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    for i, (view, row) in enumerate(rows.items()):
        noisy = os.path.join(a.dataset, row["noisy_file"])
        try:
            f = OpenEXR.File(noisy, separate_channels=True)
        except Exception as e:  # noqa: BLE001
            fail(f"{noisy}: not a readable EXR ({e})")
        if any(p.name().startswith(CLEAN_AUX_LAYER + ".") for p in f.parts):
            fail(f"{noisy}: already has a '{CLEAN_AUX_LAYER}' view layer")
        extra = clean_parts(os.path.join(a.source, src[view]["noisy_file"]))
        size = window(f.parts[0])
        for p in extra:
            if window(p) != size:
                fail(f"{os.path.join(a.source, src[view]['noisy_file'])}: part '{p.name()}' has "
                     f"data window {window(p)}, {noisy} {size}: not the same resolution")
        OpenEXR.File(list(f.parts) + extra).write(os.path.join(tmp, row["noisy_file"]))
        shutil.copyfile(os.path.join(a.dataset, row["ref_file"]), os.path.join(tmp, row["ref_file"]))
        row["spp_aux"] = src[view]["spp_aux"]
        print(f"\r{i + 1}/{len(rows)} views", end="", file=sys.stderr)
    print(file=sys.stderr)
    # render_cycles.py's per-view records (.meta/view_*.json), so that a rerun there rebuilds
    # the same manifest
    meta = os.path.join(a.dataset, ".meta")
    if os.path.isdir(meta):
        shutil.copytree(meta, os.path.join(tmp, ".meta"))
        for row in rows.values():
            p = os.path.join(tmp, ".meta", os.path.splitext(row["noisy_file"])[0].replace(".noisy", "") + ".json")
            if os.path.isfile(p):
                with open(p) as f:
                    rec = json.load(f)
                rec["spp_aux"] = int(row["spp_aux"])
                with open(p, "w") as f:
                    json.dump(rec, f)
    with open(os.path.join(tmp, "manifest.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for row in rows.values():
            w.writerow(row)
    os.replace(tmp, a.out)
    print(f"merge_clean_aux: {len(rows)} views -> {a.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
