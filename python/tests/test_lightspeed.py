"""The Python package as a user calls it, against the CLI on the committed sample.

Run from the checkout: `python_check/.venv/bin/python -m pytest python/tests` (tests/python.rs
does, with LIGHTSPEED_BIN set to the CLI it compares against).
"""
import os
import subprocess
import tempfile
import threading
from pathlib import Path

import numpy as np
import pytest

import lightspeed

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "samples" / "plaza48"
VIEWS = ["view_00263", "view_00585"]


def buffers(view):
    p = lightspeed.read_exr(SAMPLE / f"{view}.noisy.exr")
    return dict(
        color=np.ascontiguousarray(p["Combined"][..., :3]),
        albedo=p["Diffuse Color"] + p["Glossy Color"],
        roughness=p["Glossy Direct"] + p["Glossy Indirect"],
        normal=p["Normal"],
    )


def read_rgb_exr(path):
    """The CLI's output: a plain RGB EXR (not Blender's layout), read with OpenEXR."""
    import OpenEXR

    with OpenEXR.File(str(path), separate_channels=True) as f:
        ch = f.parts[0].channels
        return np.stack([np.asarray(ch[c].pixels, np.float32) for c in "RGB"], axis=-1)


@pytest.fixture(scope="module")
def den():
    return lightspeed.Denoiser(runtime="tract")


def test_read_exr_gives_passes_as_hwc_float32():
    p = lightspeed.read_exr(SAMPLE / "view_00263.noisy.exr")
    assert p["Combined"].shape == (64, 64, 4) and p["Combined"].dtype == np.float32
    assert p["Normal"].shape == (64, 64, 3) and p["Depth"].shape == (64, 64, 1)
    with pytest.raises(ValueError, match="not a readable EXR"):
        lightspeed.read_exr(ROOT / "README.md")


def test_equals_the_cli_and_a_batch_equals_its_frames(den):
    assert den.features == ["rgb", "albedo", "roughness", "normal"]
    assert den.aux == "noisy"  # the default model was trained on 1-spp aux
    cli = os.environ.get("LIGHTSPEED_BIN", str(ROOT / "target" / "debug" / "lightspeed"))
    with tempfile.TemporaryDirectory() as out:
        files = [str(SAMPLE / f"{v}.noisy.exr") for v in VIEWS]
        subprocess.run([cli, "denoise", *files, "--out", out], check=True, capture_output=True)
        ref = [read_rgb_exr(Path(out) / f"{v}.noisy.exr") for v in VIEWS]
    single = [den.denoise(**buffers(v)) for v in VIEWS]
    for y, r in zip(single, ref):
        assert y.shape == (64, 64, 3) and y.dtype == np.float32
        assert np.max(np.abs(y - r)) <= 1e-6 * max(1.0, float(np.max(np.abs(r))))
    b = [buffers(v) for v in VIEWS]
    batch = den.denoise(**{k: np.stack([x[k] for x in b]) for k in b[0]})
    assert batch.shape == (2, 64, 64, 3)
    for i in range(2):
        np.testing.assert_allclose(batch[i], single[i], rtol=1e-6, atol=1e-7)


def test_out_non_contiguous_and_threads(den):
    b = buffers(VIEWS[0])
    want = den.denoise(**b)
    out = np.full((64, 64, 3), -1, np.float32)
    got = den.denoise(**b, out=out)
    assert got is out and np.array_equal(out, want)
    # a non-contiguous view is copied once and gives the same result
    wide = np.zeros((64, 128, 3), np.float32)
    wide[:, ::2] = b["color"]
    assert not wide[:, ::2].flags["C_CONTIGUOUS"]
    assert np.array_equal(den.denoise(**{**b, "color": wide[:, ::2]}), want)
    # one Denoiser, two threads
    res = [None, None]

    def run(i):
        res[i] = den.denoise(**b)

    ts = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    [t.start() for t in ts]
    [t.join() for t in ts]
    assert all(np.array_equal(r, want) for r in res)


def test_bad_input_is_a_clear_exception_and_out_is_untouched(den):
    b = buffers(VIEWS[0])
    cases = [
        (TypeError, "color: expected a float32 numpy array, got a float64", {"color": b["color"].astype(np.float64)}),
        (TypeError, "albedo: expected a float32 numpy array, got a uint8", {"albedo": b["albedo"].astype(np.uint8)}),
        (ValueError, "color: 4 channels, expected 3", {"color": np.zeros((64, 64, 4), np.float32)}),
        (ValueError, "normal: shape \\[32, 64, 3\\] does not match", {"normal": b["normal"][:32]}),
        (ValueError, "color: an empty array", {"color": np.zeros((0, 64, 3), np.float32)}),
        (ValueError, "needs the 'albedo' buffer", {"albedo": None}),
    ]
    for exc, msg, change in cases:
        args = {**b, **change}
        with pytest.raises(exc, match=msg):
            den.denoise(**args)
    out = np.full((64, 64, 3), 7, np.float32)
    with pytest.raises(ValueError, match="needs the 'normal' buffer"):
        den.denoise(**{**b, "normal": None}, out=out)
    assert np.all(out == 7), "out= must not be written when the call fails"
    with pytest.raises(ValueError, match="out: shape"):
        den.denoise(**b, out=np.zeros((64, 64, 4), np.float32))
    with pytest.raises(ValueError, match="runtime 'cuda'"):
        lightspeed.Denoiser(runtime="cuda")
    with pytest.raises(ValueError, match="precision 'fp8'"):
        lightspeed.Denoiser(precision="fp8")
    with pytest.raises(ValueError, match="README.md"):
        lightspeed.Denoiser(model=ROOT / "README.md")
    with pytest.raises(ValueError, match="no bf16 compute"):
        lightspeed.Denoiser(runtime="tract", precision="bf16")
    # NaN and Inf are treated as in EXR files: no NaN comes out
    bad = b["color"].copy()
    bad[0, 0] = [np.nan, np.inf, -1]
    assert np.all(np.isfinite(den.denoise(**{**b, "color": bad})))
    # NaN in an aux buffer is a broken G-buffer: refused, naming the buffer
    bad = b["albedo"].copy()
    bad[3, 5, 1] = np.nan
    with pytest.raises(ValueError, match="albedo: 1 NaN values"):
        den.denoise(**{**b, "albedo": bad})


def test_aux_picks_the_model_trained_on_that_kind(den):
    b = buffers(VIEWS[0])
    clean = lightspeed.Denoiser(aux="clean")
    assert clean.aux == "clean" and clean.features == den.features
    assert not np.array_equal(clean.denoise(**b), den.denoise(**b))
    assert lightspeed.Denoiser(aux="noisy").aux == "noisy"
    with pytest.raises(ValueError, match="aux 'bright': expected noisy or clean"):
        lightspeed.Denoiser(aux="bright")
    with pytest.raises(ValueError, match="pass model or aux"):
        lightspeed.Denoiser(model=ROOT / "models" / "mixed-k9s2-w32.onnx", aux="clean")


def test_quality_tiers(den):
    b = buffers(VIEWS[0])
    fast = lightspeed.Denoiser(quality="fast", runtime="tract")
    by_file = lightspeed.Denoiser(model=ROOT / "models" / "rs-d3w16-k3s4-pooled-detail.onnx", runtime="tract")
    y = fast.denoise(**b)
    assert np.array_equal(y, by_file.denoise(**b))
    assert np.array_equal(y, den.denoise(**b)), "fast is the default"
    assert lightspeed.DEFAULT_MODEL == "models/rs-d3w16-k3s4-pooled-detail.onnx"
    high = lightspeed.Denoiser(quality="high", runtime="tract")
    high_by_file = lightspeed.Denoiser(model=ROOT / "models" / "rs-d3w16-k5s4-pooled-detail.onnx", runtime="tract")
    yh = high.denoise(**b)
    assert np.array_equal(yh, high_by_file.denoise(**b))
    assert not np.array_equal(yh, y), "high is another model"
    # int8 without a model: the shipped calibrated int8 file of the default or the tier
    for kw, name in [({}, "rs-d3w16-k3s4-pooled-detail"), ({"quality": "high"}, "rs-d3w16-k5s4-pooled-detail")]:
        q8 = lightspeed.Denoiser(precision="int8", runtime="tract", **kw).denoise(**b)
        by_file = lightspeed.Denoiser(model=ROOT / "models" / f"{name}.int8.onnx", runtime="tract")
        assert np.array_equal(q8, by_file.denoise(**b)), kw
    previous = lightspeed.Denoiser(model=ROOT / "models" / "mixed-k9s2-w32.onnx", runtime="tract")
    assert not np.array_equal(y, previous.denoise(**b))
    assert fast.features == den.features and fast.aux == "noisy"
    with pytest.raises(ValueError, match="--quality fast: no fast model is trained on clean aux"):
        lightspeed.Denoiser(quality="fast", aux="clean")
    with pytest.raises(ValueError, match="quality 'ultra': expected fast or high"):
        lightspeed.Denoiser(quality="ultra")
    with pytest.raises(ValueError, match="model or quality, not both"):
        lightspeed.Denoiser(model=ROOT / "models" / "plaza-w16.onnx", quality="high")


def _wall_frame(cx, w=32, noise=None):
    """A camera at x = cx looking along +Y (90° fov) at a wall 4 m away: the planar depth, the
    camera-to-world matrix (Blender's: looks along local -Z) and a pattern painted on the wall
    by its world x."""
    px = (np.arange(w) + 0.5) * 2.0 / w - 1.0
    x = cx + 4.0 * px
    img = np.repeat((0.5 + 0.4 * np.sin(1.3 * x))[None, :, None], w, axis=0).repeat(3, axis=2)
    if noise is not None:
        img = img + noise
    cam = np.array([[1, 0, 0, cx], [0, 0, -1, 0], [0, 1, 0, 1], [0, 0, 0, 1]], dtype=np.float32)
    return img.astype(np.float32), np.full((w, w), 4.0, np.float32), cam


def test_sequence_carries_the_path_and_refuses_bad_cameras():
    seq = lightspeed.Sequence()
    rng = np.random.default_rng(0)
    frames = [_wall_frame(0.5 * k, noise=rng.normal(0, 0.1, (32, 32, 3))) for k in range(6)]
    clean = [_wall_frame(0.5 * k)[0] for k in range(6)]
    out = [seq.filter(y, depth=d, camera=c, fov_deg=90.0) for y, d, c in frames]
    # the first frame is its own output; later ones are steadier than the inputs
    np.testing.assert_array_equal(out[0], frames[0][0])
    err = lambda a, b: float(np.abs(a[:, :-2] - b[:, :-2]).mean())  # noqa: E731
    assert err(out[5], clean[5]) < 0.8 * err(frames[5][0], clean[5])
    # without noise the warped history is the frame itself: filtering changes nothing (the
    # two right-most columns were outside the previous frame)
    seq.reset()
    still = [seq.filter(*_wall_frame(0.5 * k), fov_deg=90.0) for k in range(3)]
    np.testing.assert_allclose(still[2][:, :-2], clean[2][:, :-2], atol=1e-4)
    y, d, c = frames[0]
    with pytest.raises(ValueError, match="camera: shape"):
        seq.filter(y, depth=d, camera=c[:3, :3])
    with pytest.raises(ValueError, match="fov_deg"):
        seq.filter(y, depth=d, camera=c, fov_deg=0.0)
    with pytest.raises(ValueError, match="one frame"):
        seq.filter(y[None], depth=d, camera=c)
    with pytest.raises(ValueError, match="depth: shape"):
        seq.filter(y, depth=d[:8], camera=c)
    with pytest.raises(ValueError, match="alpha"):
        lightspeed.Sequence(alpha=0.0)
    # alpha 1 keeps no history
    one = lightspeed.Sequence(alpha=1.0)
    for y, d, c in frames[:2]:
        np.testing.assert_array_equal(one.filter(y, depth=d, camera=c, fov_deg=90.0), y)


REC = ROOT / "models" / "rs-d3w16-k5s4-pooled-rec.onnx"
SEQ = ROOT / "samples" / "random-seq-test32"


def test_sequence_denoise_runs_a_recurrent_model_as_the_cli_does(den):
    """Sequence.denoise along a camera path gives a recurrent model the previous output warped
    into each frame, exactly as `lightspeed denoise --sequence` does; with a per-frame model it
    is denoise, then filter."""
    import csv

    with open(SEQ / "manifest.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    path = sorted((r for r in rows if r["path"] == rows[0]["path"]), key=lambda r: int(r["frame"]))
    path = path[:4]
    rec = lightspeed.Denoiser(model=REC, runtime="tract")
    assert rec.recurrent and not den.recurrent

    def frame(r):
        p = lightspeed.read_exr(SEQ / r["noisy_file"])
        b = dict(
            color=np.ascontiguousarray(p["Combined"][..., :3]),
            albedo=p["Diffuse Color"] + p["Glossy Color"],
            roughness=p["Glossy Direct"] + p["Glossy Indirect"],
            normal=p["Normal"],
        )
        cam = np.array([[float(r[f"m{i}{j}"]) for j in range(4)] for i in range(4)], np.float32)
        return b, dict(depth=p["Depth"], camera=cam, fov_deg=float(r["fov_deg"]))

    seq, acc, plain = lightspeed.Sequence(), lightspeed.Sequence(), lightspeed.Sequence()
    outs, filtered = [], []
    for r in path:
        b, g = frame(r)
        outs.append(seq.denoise(rec, b["color"], **g, albedo=b["albedo"],
                                roughness=b["roughness"], normal=b["normal"]))
        filtered.append(acc.denoise(den, b["color"], **g, albedo=b["albedo"],
                                    roughness=b["roughness"], normal=b["normal"]))
        want = plain.filter(den.denoise(**b), g["depth"], g["camera"], g["fov_deg"], b["normal"])
        np.testing.assert_array_equal(filtered[-1], want)
    # the first frame is a still; the later ones carry the history
    first = rec.denoise(**frame(path[0])[0])
    np.testing.assert_array_equal(outs[0], first)
    assert np.max(np.abs(outs[3] - rec.denoise(**frame(path[3])[0]))) > 1e-3
    cli = os.environ.get("LIGHTSPEED_BIN", str(ROOT / "target" / "debug" / "lightspeed"))
    with tempfile.TemporaryDirectory() as out:
        files = [str(SEQ / r["noisy_file"]) for r in path]
        subprocess.run([cli, "denoise", *files, "--model", str(REC), "--sequence", "--out", out,
                        "--format", "exr"], check=True, capture_output=True)
        ref = [read_rgb_exr(Path(out) / r["noisy_file"]) for r in path]
    for y, r in zip(outs, ref):
        assert np.max(np.abs(y - r)) <= 1e-5 * max(1.0, float(np.max(np.abs(r))))
    # a frame of another size starts afresh; a history given to a per-frame model is refused
    with pytest.raises(ValueError, match="one frame"):
        seq.denoise(rec, b["color"][None], **g, albedo=b["albedo"])
