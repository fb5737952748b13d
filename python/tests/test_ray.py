"""Scale-out with Ray Data (examples/denoise_ray.py) on a local Ray of two CPUs: a folder of
the committed sample's frames denoised by two workers equals the CLI's output."""
import importlib.util
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import ray

from test_lightspeed import ROOT, SAMPLE, read_rgb_exr

VIEWS = ["view_00263", "view_00585", "view_00587", "view_00774"]


def load_example():
    spec = importlib.util.spec_from_file_location("denoise_ray", ROOT / "examples" / "denoise_ray.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_ray_data_denoises_a_folder_as_the_cli_does(tmp_path):
    src = tmp_path / "frames"
    src.mkdir()
    for v in VIEWS:
        shutil.copy(SAMPLE / f"{v}.noisy.exr", src)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        written = load_example().denoise_folder(src, tmp_path / "npy", workers=2, batch=2)
    finally:
        ray.shutdown()
    assert sorted(p.name for p in written) == [f"{v}.npy" for v in VIEWS]
    cli = os.environ.get("LIGHTSPEED_BIN", str(ROOT / "target" / "debug" / "lightspeed"))
    subprocess.run([cli, "denoise", str(src), "--out", str(tmp_path / "cli")], check=True, capture_output=True)
    for v in VIEWS:
        got = np.load(tmp_path / "npy" / f"{v}.npy")
        want = read_rgb_exr(tmp_path / "cli" / f"{v}.noisy.exr")
        assert got.shape == want.shape == (64, 64, 3)
        assert np.max(np.abs(got - want) / np.maximum(np.abs(want), 1.0)) <= 1e-6
