"""Reference outputs: run an ONNX file in Python onnxruntime (CPU) on given inputs.

Usage: python ort_reference.py MODEL.onnx INPUT.f32 N,C,H,W OUTPUT.f32

INPUT.f32 is raw little-endian float32 in N×C×H×W order: the model's `input` tensor (features
after the model's transform). OUTPUT.f32 receives the `output` tensor the same way, and its
shape is printed. The lightspeed tests compare every Rust runtime against this.
"""
import sys

import numpy as np
import onnxruntime as ort


def main(argv):
    if len(argv) != 4:
        print(__doc__.strip(), file=sys.stderr)
        return 2
    model, inp, shape, out = argv
    dims = [int(d) for d in shape.split(",")]
    x = np.fromfile(inp, dtype="<f4")
    if x.size != int(np.prod(dims)):
        print(f"{inp}: {x.size} values, expected {dims}", file=sys.stderr)
        return 2
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])
    (y,) = sess.run(["output"], {"input": x.reshape(dims)})
    y.astype("<f4").tofile(out)
    print(",".join(str(d) for d in y.shape))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
