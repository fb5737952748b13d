"""Denoise a folder of Blender EXR frames in parallel with Ray Data: one lightspeed.Denoiser
per worker (created once, reused for every batch), frames read and denoised on the workers.

    python_check/.venv/bin/pip install "ray[data]==2.61.0"     # and the package: pip install ./python
    python_check/.venv/bin/python examples/denoise_ray.py samples/plaza48 denoised-npy

writes OUT/NAME.npy (H×W×3 float32, linear RGB) per NAME.noisy.exr. On this machine
`ray.init()` starts a local Ray; on a cluster, run the same script on its head node (or set
RAY_ADDRESS=ray://HEAD:10001): `ray.init()` joins the cluster and map_batches spreads the
workers over its nodes, each of which needs the lightspeed package and the frames at the same
path (a shared file system or object store). Each worker runs the network on one thread, so
`--workers` = the cores (or the cluster's CPUs) uses them all.
"""
import argparse
from pathlib import Path

import numpy as np
import ray

import lightspeed


class Denoise:
    """A Ray Data callable class: one Denoiser per worker process."""

    def __init__(self, model=None, runtime="tract"):
        self.den = lightspeed.Denoiser(model=model, runtime=runtime, threads=1)

    def __call__(self, batch):
        out = []
        for path in batch["path"]:
            p = lightspeed.read_exr(path)
            out.append(
                self.den.denoise(
                    np.ascontiguousarray(p["Combined"][..., :3]),
                    albedo=p["Diffuse Color"] + p["Glossy Color"],
                    roughness=p["Glossy Direct"] + p["Glossy Indirect"],
                    normal=p["Normal"],
                )
            )
        return {"path": batch["path"], "denoised": np.stack(out)}


def denoise_folder(src, dst, workers=2, batch=8, model=None, runtime="tract"):
    """Denoise every SRC/*.noisy.exr into DST/NAME.npy; returns the files written."""
    files = sorted(str(f) for f in Path(src).glob("*.noisy.exr"))
    if not files:
        raise SystemExit(f"{src}: no *.noisy.exr files")
    dst = Path(dst)
    dst.mkdir(parents=True, exist_ok=True)
    ds = ray.data.from_items([{"path": f} for f in files])
    ds = ds.map_batches(
        Denoise,
        fn_constructor_kwargs={"model": model, "runtime": runtime},
        batch_size=batch,
        batch_format="numpy",
        concurrency=workers,
        num_cpus=1,
    )
    written = []
    for row in ds.iter_rows():
        name = Path(row["path"]).name.removesuffix(".noisy.exr")
        tmp, out = dst / f"{name}.npy.tmp", dst / f"{name}.npy"
        with open(tmp, "wb") as f:
            np.save(f, np.asarray(row["denoised"], np.float32))
        tmp.rename(out)  # never a half-written file under the final name
        written.append(out)
    return written


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("src", help="folder of NAME.noisy.exr frames")
    ap.add_argument("dst", help="output folder for NAME.npy (created)")
    ap.add_argument("--workers", type=int, default=2, help="Ray workers (one core each)")
    ap.add_argument("--batch", type=int, default=8, help="frames per map_batches call")
    ap.add_argument("--model", default=None, help="ONNX file or training folder (default: built in)")
    ap.add_argument("--runtime", default="tract", help="tract, ort, candle or openvino")
    a = ap.parse_args()
    if Path(a.dst).resolve() == Path(a.src).resolve():
        raise SystemExit("dst must not be the input folder")
    ray.init()
    n = len(denoise_folder(a.src, a.dst, a.workers, a.batch, a.model, a.runtime))
    print(f"denoised {n} frames into {a.dst}")
