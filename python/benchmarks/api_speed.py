"""The Python package's speed and memory against `lightspeed bench`, in one run.

    pip install ./python            # the optimised extension (not the dev profile the tests use)
    python python/benchmarks/api_speed.py --lightspeed target/release/lightspeed --json F

For each runtime x precision, in `--rounds` interleaved rounds: `lightspeed bench` at batches 1
and 32 (its median latency over its timed runs), then `Denoiser.denoise` on the same frames
(samples/plaza48, tiled to the batch), timed the same way (median of the calls after a warm-up).
It reports, per round:

- the ratio of the Python batch's frames/s to bench's (the package's target: >= 0.9);
- the single-frame call's overhead: the Python call's median minus bench's batch-1 median, in
  microseconds (the array checks, the feature assembly and the output array; the network
  itself is the same);
- with `--calls N`, the resident memory (VmRSS) after a warm-up and after N more single-frame
  calls on one Denoiser (and with `out=`), sampled every N/10 calls: the growth in KiB.

Compare only the numbers of one run: both sides share the machine, so run it quiet (pause a
background render with `kill -STOP PID`, then `kill -CONT PID`).
"""
import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import lightspeed

REPO = Path(__file__).resolve().parents[2]


def cpu_name():
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def rss_kib():
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError("no VmRSS in /proc/self/status")


def sample_frames(folder, features):
    """The sample's frames as the keyword arguments of denoise, each N x H x W x C."""
    files = sorted(Path(folder).glob("*.noisy.exr"))
    if not files:
        sys.exit(f"{folder}: no *.noisy.exr files")
    passes = {"color": [], "albedo": [], "normal": [], "roughness": [], "depth": []}
    for f in files:
        p = lightspeed.read_exr(f)
        passes["color"].append(p["Combined"][..., :3])
        passes["albedo"].append(p["Diffuse Color"] + p["Glossy Color"])
        passes["normal"].append(p["Normal"])
        passes["roughness"].append(p["Glossy Direct"] + p["Glossy Indirect"])
        passes["depth"].append(p["Depth"][..., :1] if p["Depth"].ndim == 3 else p["Depth"][..., None])
    want = {"color"} | {f for f in ("albedo", "normal", "roughness", "depth") if f in features}
    return {k: np.ascontiguousarray(np.stack(v)) for k, v in passes.items() if k in want}


def tiled(frames, n):
    """The first n frames, the sample repeated as bench tiles it."""
    total = next(iter(frames.values())).shape[0]
    idx = [i % total for i in range(n)]
    return {k: np.ascontiguousarray(v[idx]) for k, v in frames.items()}


def time_calls(fn, budget, min_runs=5, warmup=3):
    """Median seconds per call of fn() over as many calls as fit in budget seconds."""
    for _ in range(warmup):
        fn()
    times = []
    t_end = time.perf_counter() + budget
    while len(times) < min_runs or time.perf_counter() < t_end:
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), len(times)


def cli_bench(exe, model, runtime, precision, threads, budget, data):
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "bench.json"
        cmd = [
            str(exe), "bench", "--runtimes", runtime, "--precisions", precision,
            "--batches", "1,32", "--budget", str(budget), "--threads", str(threads),
            "--data", str(data), "--json", str(out),
        ]
        if model:
            cmd += ["--model", str(model)]
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            sys.exit(f"{' '.join(cmd)} failed ({r.returncode}): {r.stderr.strip()}")
        rows = json.loads(out.read_text())["rows"]
    by_batch = {row["batch"]: row for row in rows if row["runtime"] == runtime}
    if 1 not in by_batch or 32 not in by_batch:
        sys.exit(f"lightspeed bench gave no {runtime} {precision} rows: {r.stdout[-2000:]}")
    return by_batch


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--lightspeed", default=str(REPO / "target/release/lightspeed"),
                    help="the CLI to compare with (default: target/release/lightspeed)")
    ap.add_argument("--model", default=None, help="ONNX model (default: the built-in default model)")
    ap.add_argument("--runtimes", default="tract,ort,openvino", help="comma-separated (default: tract,ort,openvino)")
    ap.add_argument("--precisions", default="fp32", help="comma-separated (default: fp32)")
    ap.add_argument("--threads", type=int, default=0, help="threads per runtime, 0 = every core (default 0)")
    ap.add_argument("--rounds", type=int, default=2, help="interleaved rounds (default 2)")
    ap.add_argument("--budget", type=float, default=4.0, help="seconds per timed case and side (default 4)")
    ap.add_argument("--calls", type=int, default=0, help="single-frame calls for the memory check (0: none)")
    ap.add_argument("--data", default=str(REPO / "samples/plaza48"), help="frames (default samples/plaza48)")
    ap.add_argument("--json", default=None, help="write the results here")
    a = ap.parse_args()
    if a.json and Path(a.json).exists() and Path(a.json).is_dir():
        sys.exit(f"{a.json}: is a folder, expected a JSON file path")

    result = {
        "schema": "lightspeed-python-api-speed/1",
        "cpu": cpu_name(),
        "cores": os.cpu_count(),
        "date": time.strftime("%Y-%m-%d"),
        "lightspeed": a.lightspeed,
        "threads": a.threads,
        "budget_s": a.budget,
        "rows": [],
        "memory": [],
    }
    print(f"CPU: {result['cpu']}, {result['cores']} cores")
    for runtime in a.runtimes.split(","):
        for precision in a.precisions.split(","):
            den = lightspeed.Denoiser(model=a.model, runtime=runtime, precision=precision, threads=a.threads)
            frames = sample_frames(a.data, den.features)
            b1, b32 = tiled(frames, 1), tiled(frames, 32)
            one = {k: v[0] for k, v in b1.items()}
            out32 = np.empty_like(b32["color"])
            for rnd in range(a.rounds):
                cli = cli_bench(a.lightspeed, a.model, runtime, precision, a.threads, a.budget, a.data)
                t1, n1 = time_calls(lambda: den.denoise(**one), a.budget)
                t32, n32 = time_calls(lambda: den.denoise(**b32, out=out32), a.budget)
                row = {
                    "runtime": runtime,
                    "precision": precision,
                    "round": rnd + 1,
                    "bench_batch32_frames_per_s": cli[32]["frames_per_s"],
                    "python_batch32_frames_per_s": 32 / t32,
                    "ratio_batch32": (32 / t32) / cli[32]["frames_per_s"],
                    "bench_batch1_latency_us": cli[1]["latency_ms_median"] * 1e3,
                    "python_batch1_latency_us": t1 * 1e6,
                    "overhead_batch1_us": t1 * 1e6 - cli[1]["latency_ms_median"] * 1e3,
                    "python_calls": [n1, n32],
                }
                result["rows"].append(row)
                print(
                    f"{runtime} {precision} round {rnd + 1}: batch 32 python {row['python_batch32_frames_per_s']:.0f} "
                    f"vs bench {row['bench_batch32_frames_per_s']:.0f} frames/s = {row['ratio_batch32']:.3f}; "
                    f"batch 1 python {row['python_batch1_latency_us']:.0f} us vs bench "
                    f"{row['bench_batch1_latency_us']:.0f} us: overhead {row['overhead_batch1_us']:.0f} us",
                    flush=True,
                )
            if a.calls:
                out1 = np.empty_like(one["color"])
                for use_out in (False, True):
                    kw = {"out": out1} if use_out else {}
                    for _ in range(200):
                        den.denoise(**one, **kw)
                    start = rss_kib()
                    samples = []
                    for i in range(a.calls):
                        den.denoise(**one, **kw)
                        if (i + 1) % max(1, a.calls // 10) == 0:
                            samples.append(rss_kib())
                    m = {
                        "runtime": runtime,
                        "precision": precision,
                        "out": use_out,
                        "calls": a.calls,
                        "rss_kib_after_warmup": start,
                        "rss_kib_samples": samples,
                        "growth_kib": max(samples) - start,
                    }
                    result["memory"].append(m)
                    print(
                        f"{runtime} {precision} {'out= ' if use_out else ''}memory: {start} KiB after 200 calls, "
                        f"+{m['growth_kib']} KiB at most over {a.calls} more (samples {samples})",
                        flush=True,
                    )
            del den
    if a.json:
        tmp = Path(a.json).with_suffix(".tmp")
        tmp.write_text(json.dumps(result, indent=1) + "\n")
        tmp.replace(a.json)


if __name__ == "__main__":
    main()
