#!/usr/bin/env python3
"""The README's results table, made from the committed JSON so that it cannot drift.

    python3 python_check/results_table.py            # print the table (markdown)

Quality: docs/results/random-test60_*.json, written by `lightspeed eval samples/random-test60
--split test --runtimes tract --precisions fp32 [--model M] [--with-oidn OIDN.json] --json F`
(OIDN's rows from python_check/oidn_baseline.py). Speed: docs/bench/bench_avx2_*.json, two
`lightspeed bench --with-oidn` runs per model on the AMD EPYC (AVX2). Standard library only;
tests/docs.rs checks that the README holds exactly this output.
"""
import json
import os

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
MODELS = [("mixed-k9s2-w32", "the default"), ("plaza-w16", "trained on the plaza alone")]


def load(rel):
    with open(os.path.join(ROOT, rel)) as f:
        return json.load(f)


def quality(row):
    return f"{row['psnr_db']:.2f} / {row['ssim']:.3f} / {row['flip']:.3f}"


def span(values, fmt="{:,.0f}"):
    lo, hi = min(values), max(values)
    a, b = fmt.format(lo), fmt.format(hi)
    return a if a == b else f"{a}–{b}"


def bench_runs(model):
    runs = [load(f"docs/bench/bench_avx2_{model}.json"), load(f"docs/bench/bench_avx2_{model}_run2.json")]
    best = [max(r["rows"], key=lambda x: x["frames_per_s"]) for r in runs]
    oidn = {q: [max(o["frames_per_s"] for o in r["oidn_benchmark"] if o["quality"] == q) for r in runs]
            for q in ("fast", "high")}
    return runs, best, oidn


def main():
    rows = []
    default = load(f"docs/results/random-test60_{MODELS[0][0]}.json")
    by_method = {r["method"]: r for r in default["rows"]}
    oidn_q = {r["method"]: r for r in load("docs/results/random-test60_oidn.json")["rows"]}
    runs, best, oidn = bench_runs(MODELS[0][0])
    noisy = by_method["noisy (1 spp)"]
    blur = next(r for m, r in by_method.items() if m.startswith("Gaussian blur"))
    rows.append(("noisy 1-spp input", quality(noisy), "—"))
    rows.append((blur["method"], quality(blur), "—"))
    for q in ("fast", "high"):
        rows.append((f"OIDN 2.5 {q} (colour + albedo + normal)", quality(oidn_q[f"oidn {q}"]),
                     f"{span(oidn[q])} (oidnBenchmark, best of per-frame and tiled)"))
    for model, what in MODELS:
        ev = load(f"docs/results/random-test60_{model}.json")
        ours = next(r for r in ev["rows"] if r["method"].startswith("lightspeed"))
        runs, best, oidn = bench_runs(model)
        fps = [b["frames_per_s"] for b in best]
        ratio = [b["frames_per_s"] / f for b, f in zip(best, oidn["fast"])]
        how = f"{best[0]['runtime']} {best[0]['precision']}, batch {best[0]['batch']}"
        rows.append((f"**lightspeed `{model}`** ({what})", quality(ours),
                     f"{span(fps)} ({how}): {span(ratio, '{:.2f}')}× OIDN fast"))
    cpu = runs[0]["cpu"]["model"]
    out = ["| method | 5 held-out scenes (`samples/random-test60`, 60 views): PSNR dB / SSIM / ꟻLIP "
           f"| 64×64 frames/s on the {cpu} (AVX2, 2 cores; two runs) |",
           "|---|---:|---:|"]
    out += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    print("\n".join(out))


if __name__ == "__main__":
    main()
