"""Validate ONNX files with onnx.checker (full_check=True: types and shapes inferred too).

Usage: python check_model.py FILE.onnx...
Prints one line per file; exit code 0 when every file passes, 1 otherwise.
"""
import sys

import onnx


def main(paths):
    if not paths:
        print(__doc__.strip(), file=sys.stderr)
        return 2
    failed = 0
    for p in paths:
        try:
            model = onnx.load(p)
            onnx.checker.check_model(model, full_check=True)
            meta = {m.key: m.value for m in model.metadata_props}
            ops = sorted({n.op_type for n in model.graph.node})
            print(f"{p}: ok (opset {model.opset_import[0].version}, ops {','.join(ops)}, "
                  f"precision {meta.get('lightspeed.precision', '?')})")
        except Exception as e:  # noqa: BLE001 - report any failure as one line
            failed += 1
            print(f"{p}: FAILED: {type(e).__name__}: {e}".replace("\n", " "))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
