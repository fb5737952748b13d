#!/usr/bin/env python3
"""The README's results table, made from the committed JSON so that it cannot drift.

    python3 python_check/results_table.py            # print the table (markdown)

Quality on the held-out scenes of both scene families:
- docs/results/random-test60_*.json, written by `lightspeed eval samples/random-test60 --split
  test --runtimes tract --precisions fp32 [--model M] [--with-oidn OIDN.json] --json F`;
- docs/results/structured-seed0-test_*.json, the same on `data/structured-seed0 --split test`
  (dataset/manifests/structured-seed0.csv renders it);
OIDN's rows from python_check/oidn_baseline.py on the same views. Speed: the fastest row of
`lightspeed bench --with-oidn` per model, OIDN timed by oidnBenchmark in the same run — two
runs per model on the AMD EPYC (AVX2; docs/bench/bench_avx2_*.json: mixed-k9s2-w32 and
plaza-w16 2026-12-17, the fast tier 2026-12-24, its int8 file calibrated on 64 training frames
of data/ms4, docs/experiments.md "Filtering at reduced resolution"), one on the Intel
Xeon Ice Lake (AVX-512 + VNNI; docs/bench/pareto2_*.json, studies/pareto2.bench.sh) and two
on the AMD EPYC Zen 5 (AVX-512, VNNI, AVX512-BF16; docs/bench/bench_zen5_*.json, 2026-12-24,
docs/benchmarks.md "On an AMD EPYC Zen 5"; the high tier's two of five runs that afternoon,
docs/experiments.md "The albedo's detail after the kernel head"), and for the two tiers the
runs of 2026-12-25 after their int8 files' transposed convolutions became int8 and the high
tier's 25-channel logits left OpenVINO in NHWC (docs/bench/int8_layout/, `lightspeed bench
[--quality high] --runtimes tract,ort,openvino --precisions fp32,bf16,int8 --batches 1,32
--budget 4 --with-oidn`: the default's eight, the high tier's three, the last three pairs
alternating; docs/experiments.md "int8 transposed convolutions and NHWC logits"). Standard
library only; tests/docs.rs checks that the README holds exactly this output.
"""
import json
import os

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
# name, what it is, its structured-family JSON; a CPU's column is "—" where the model has no
# bench runs on it
MODELS = [
    ("rs-d3w16-k3s4-pooled-detail",
     "the default, `--quality fast`: multi-scale, pooled pyramid of 3×3 kernels, albedo detail, both families",
     "structured-seed0-test_rs-d3w16-k3s4-pooled-detail"),
    ("rs-d3w16-k5s4-pooled-detail",
     "`--quality high`: the same with 5×5 kernels",
     "structured-seed0-test_rs-d3w16-k5s4-pooled-detail"),
    ("mixed-k9s2-w32", "the default until 2026-12-24: one level at full resolution, 9×9 kernels at two scales",
     "structured-seed0-test_default"),
    ("rs-d3w16-k5s4", "the fast tier until 2026-12-24: à-trous kernel pyramid, 30 structured scenes; retired, in git history",
     "structured-seed0-test_rs-d3w16-k5s4"),
    ("plaza-w16", "trained on the plaza alone", "structured-seed0-test_plaza-w16"),
]


def runs(*names):
    """The bench JSONs of one model on one CPU that exist (one run per name)."""
    return [load(n) for n in names if os.path.exists(os.path.join(ROOT, n))]


def load(rel):
    with open(os.path.join(ROOT, rel)) as f:
        return json.load(f)


def quality(row):
    return f"{row['psnr_db']:.2f} / {row['ssim']:.3f} / {row['flip']:.3f}"


def span(values, fmt="{:,.0f}"):
    lo, hi = min(values), max(values)
    a, b = fmt.format(lo), fmt.format(hi)
    return a if a == b else f"{a}–{b}"


def fastest(run):
    return max(run["rows"], key=lambda x: x["frames_per_s"])


def oidn_fps(run, q):
    return max(o["frames_per_s"] for o in run["oidn_benchmark"] if o["quality"] == q)


def speed(runs):
    """`fps (runtime precision, batch): ratio× OIDN fast` over one or more runs of one CPU."""
    best = [fastest(r) for r in runs]
    ratio = [b["frames_per_s"] / oidn_fps(r, "fast") for b, r in zip(best, runs)]
    # the runs' fastest rows, in run order, where they differ ("openvino bf16 / int8")
    kinds = list(dict.fromkeys(f"{b['runtime']} {b['precision']}" for b in best))
    rt = kinds[0].split()[0]
    if len(kinds) > 1 and all(k.split()[0] == rt for k in kinds):
        kinds = [kinds[0]] + [k.split()[1] for k in kinds[1:]]
    how = f"{' / '.join(kinds)}, batch {'/'.join(dict.fromkeys(str(b['batch']) for b in best))}"
    return f"{span([b['frames_per_s'] for b in best])} ({how}): {span(ratio, '{:.2f}')}×"


def ours(doc):
    return next(r for r in doc["rows"] if r["method"].startswith("lightspeed"))


def main():
    # the noisy, blur and OIDN rows come from the model timed on every CPU
    base = next(m for m in MODELS if m[0] == "mixed-k9s2-w32")
    rt60 = {r["method"]: r for r in load(f"docs/results/random-test60_{base[0]}.json")["rows"]}
    st = {r["method"]: r for r in load(f"docs/results/{base[2]}.json")["rows"]}
    oidn_r = {r["method"]: r for r in load("docs/results/random-test60_oidn.json")["rows"]}
    oidn_s = {r["method"]: r for r in load("docs/results/structured-seed0-test_oidn.json")["rows"]}
    epyc = {m: runs(f"docs/bench/bench_avx2_{m}.json", f"docs/bench/bench_avx2_{m}_run2.json") for m, _, _ in MODELS}
    icelake = {m: runs(f"docs/bench/pareto2_{m}.json") for m, _, _ in MODELS}
    zen5 = {m: runs(f"docs/bench/bench_zen5_{m}.json", f"docs/bench/bench_zen5_{m}_run2.json") for m, _, _ in MODELS}
    tiers = "docs/bench/int8_layout"
    zen5["rs-d3w16-k3s4-pooled-detail"] = runs(
        *(f"{tiers}/bench_fast_early_run{r}.json" for r in range(1, 6)),
        *(f"{tiers}/bench_fast_run{r}.json" for r in range(1, 4)))
    zen5["rs-d3w16-k5s4-pooled-detail"] = runs(*(f"{tiers}/bench_high_run{r}.json" for r in range(1, 4)))
    rows = []
    blur = lambda d: next(r for m, r in d.items() if m.startswith("Gaussian blur"))  # noqa: E731
    rows.append(("noisy 1-spp input", quality(rt60["noisy (1 spp)"]), quality(st["noisy (1 spp)"]), "—", "—", "—"))
    rows.append((blur(rt60)["method"], quality(blur(rt60)), quality(blur(st)), "—", "—", "—"))
    for q in ("fast", "high"):
        e = span([oidn_fps(r, q) for r in epyc[base[0]]])
        i = span([oidn_fps(r, q) for r in icelake[base[0]]])
        z = span([oidn_fps(r, q) for r in zen5[base[0]]])
        rows.append((f"OIDN 2.5 {q} (colour + albedo + normal)", quality(oidn_r[f"oidn {q}"]),
                     quality(oidn_s[f"oidn {q}"]), f"{e} (oidnBenchmark)", f"{i} (oidnBenchmark)",
                     f"{z} (oidnBenchmark)"))
    for model, what, st_json in MODELS:
        r = ours(load(f"docs/results/random-test60_{model}.json"))
        s = ours(load(f"docs/results/{st_json}.json"))
        name = f"lightspeed `{model}`" if "retired" in what else f"**lightspeed `{model}`**"
        rows.append((f"{name} ({what})", quality(r), quality(s),
                     *(speed(cpu[model]) if cpu[model] else "—" for cpu in (epyc, icelake, zen5))))
    out = ["| method | random family: 5 held-out scenes (`samples/random-test60`, 60 views) "
           "| structured family: 10 held-out scenes (120 views) "
           "| frames/s, × OIDN fast: AMD EPYC (AVX2; two runs) "
           "| frames/s, × OIDN fast: Intel Xeon Ice Lake (AVX-512, VNNI) "
           "| frames/s, × OIDN fast: AMD EPYC Zen 5 (AVX-512, VNNI, bf16; two runs, the tiers eight and three) |",
           "|---|---:|---:|---:|---:|---:|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    print("\n".join(out))


if __name__ == "__main__":
    main()
