"""lightspeed: real-time denoising of low-resolution path-traced frames, in process.

    import lightspeed
    d = lightspeed.Denoiser()                      # the built-in default model, on tract
    passes = lightspeed.read_exr("view.noisy.exr") # or your renderer's own buffers
    y = d.denoise(passes["Combined"][..., :3],
                  albedo=passes["Diffuse Color"] + passes["Glossy Color"],
                  roughness=passes["Glossy Direct"] + passes["Glossy Indirect"],
                  normal=passes["Normal"])

Along a camera path, a Sequence carries the state from frame to frame: with a recurrent
model (d.recurrent) it gives each frame the previous output warped into it; with a per-frame
model it filters the outputs (temporal accumulation):

    seq = lightspeed.Sequence()
    for frame in path:
        y = seq.denoise(d, color, depth=frame_depth, camera=matrix_world, fov_deg=70.0,
                        albedo=..., roughness=..., normal=...)

Arrays are float32 numpy arrays H×W×C or N×H×W×C, linear radiance in and out. The network
runs with the GIL released; one Denoiser may be shared by several threads.
"""

from ._lightspeed import DEFAULT_MODEL, Denoiser, Sequence, read_exr

__all__ = ["DEFAULT_MODEL", "Denoiser", "Sequence", "read_exr"]
