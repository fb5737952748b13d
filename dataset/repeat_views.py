#!/usr/bin/env python3
"""Write a dataset folder whose manifest repeats another dataset's views, for timing runs.

The published training schedule (50 epochs over 7,560 training frames) needs the full
12,600-view sweep, about seven hours of rendering on a 2-core machine. A training step's time
does not depend on the pixels, so the schedule's wall time can be measured on the committed
sample repeated to the published split sizes:

    python3 dataset/repeat_views.py --src samples/plaza48 --out /tmp/plaza-repeated \
        --train 7560 --val 2520 --test 2520
    lightspeed train --data /tmp/plaza-repeated --out /tmp/schedule-w16

Each split's rows are the source split's rows over and over (new view ids, same key points,
so the split stays by point), pointing at the source's EXR files through symbolic links.
The model such a run trains has seen 28 distinct training views: it is not a result.
Standard library only.
"""

import argparse
import csv
import os
import sys
import tempfile


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--src", required=True, help="dataset folder with manifest.csv")
    ap.add_argument("--out", required=True, help="folder to create (links + manifest.csv)")
    for split, n in (("train", 7560), ("val", 2520), ("test", 2520)):
        ap.add_argument(f"--{split}", type=int, default=n, help=f"{split} rows (default {n})")
    a = ap.parse_args()

    src_manifest = os.path.join(a.src, "manifest.csv")
    try:
        with open(src_manifest, newline="") as f:
            reader = csv.DictReader(f)
            fields = reader.fieldnames or []
            rows = list(reader)
    except OSError as e:
        print(f"error: {src_manifest}: {e.strerror}", file=sys.stderr)
        return 2
    missing = {"view", "split", "noisy_file", "ref_file"} - set(fields)
    if missing:
        print(f"error: {src_manifest}: no column {', '.join(sorted(missing))}", file=sys.stderr)
        return 2

    out_rows = []
    for split in ("train", "val", "test"):
        want = getattr(a, split)
        pool = [r for r in rows if r["split"] == split]
        if want > 0 and not pool:
            print(f"error: {src_manifest}: no {split} views to repeat", file=sys.stderr)
            return 2
        out_rows += [dict(pool[i % len(pool)]) for i in range(want)]
    for i, r in enumerate(out_rows):
        r["view"] = str(i)

    os.makedirs(a.out, exist_ok=True)
    for name in sorted({r[k] for r in out_rows for k in ("noisy_file", "ref_file")}):
        link = os.path.join(a.out, name)
        if not os.path.lexists(link):
            os.symlink(os.path.abspath(os.path.join(a.src, name)), link)
    fd, tmp = tempfile.mkstemp(dir=a.out, suffix=".csv.tmp")
    with os.fdopen(fd, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(out_rows)
    os.replace(tmp, os.path.join(a.out, "manifest.csv"))
    counts = {s: getattr(a, s) for s in ("train", "val", "test")}
    print(f"{a.out}: {len(out_rows)} views {counts}, files linked from {a.src}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
