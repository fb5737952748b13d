"""Make a dataset folder holding exactly the views of a manifest (a study's snapshot), its EXR
files hard-linked from a folder that holds them all (copied where the file system cannot link).

Usage: python3 dataset/subset.py SRC_DIR MANIFEST.csv --out NEW_DIR

Every row of MANIFEST.csv must be a view of SRC_DIR/manifest.csv with the same camera matrix
and files; the new folder's manifest.csv is MANIFEST.csv's rows. NEW_DIR must not exist.
"""
import argparse
import csv
import os
import shutil
import sys


def fail(msg):
    print(f"error: {msg}", file=sys.stderr)
    sys.exit(2)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("src", help="dataset folder with manifest.csv and every view's EXR files")
    ap.add_argument("manifest", help="the subset's manifest.csv (e.g. studies/pareto4.manifest.csv)")
    ap.add_argument("--out", required=True, help="the new folder (must not exist)")
    a = ap.parse_args()
    src_path = os.path.join(a.src, "manifest.csv")
    try:
        with open(src_path, newline="") as f:
            src = {r["view"]: r for r in csv.DictReader(f)}
        with open(a.manifest, newline="") as f:
            reader = csv.DictReader(f)
            fields, rows = reader.fieldnames, list(reader)
    except (OSError, KeyError, csv.Error) as e:
        fail(e)
    keys = ["scene", "split", "noisy_file", "ref_file"] + [f"m{i}{j}" for i in range(4) for j in range(4)]
    for r in rows:
        s = src.get(r["view"])
        if s is None or any(s.get(k) != r.get(k) for k in keys):
            fail(f"{a.manifest}: view {r['view']} is not the same view in {src_path}")
    if os.path.exists(a.out):
        fail(f"{a.out}: exists; give a new folder")
    tmp = a.out + ".partial"
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    for r in rows:
        for k in ("noisy_file", "ref_file"):
            s, d = os.path.join(a.src, r[k]), os.path.join(tmp, r[k])
            try:
                os.link(s, d)
            except OSError:
                shutil.copy2(s, d)
    with open(os.path.join(tmp, "manifest.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
    os.rename(tmp, a.out)
    print(f"{len(rows)} views into {a.out}")


if __name__ == "__main__":
    main()
