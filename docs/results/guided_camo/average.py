"""Weight-space average of two burn safetensors exports of the same network (RULE_average.md):
every tensor `(1 - alpha) a + alpha b`, float32, the first file's metadata (its guidance
record), after checking that both files hold the same tensors with the same shapes and that
their guidance records agree on every key they share. Written atomically.

Usage: python3 average.py A.safetensors B.safetensors OUT.safetensors [ALPHA=0.5]
(needs numpy)."""
import json
import os
import struct
import sys

import numpy as np


def read(path):
    with open(path, "rb") as f:
        data = f.read()
    n = struct.unpack("<Q", data[:8])[0]
    header = json.loads(data[8:8 + n])
    meta = header.pop("__metadata__", {})
    body = memoryview(data)[8 + n:]
    tensors = {}
    for name, t in header.items():
        if t["dtype"] != "F32":
            sys.exit(f"{path}: tensor {name} is {t['dtype']}, expected F32")
        lo, hi = t["data_offsets"]
        tensors[name] = np.frombuffer(body[lo:hi], dtype="<f4").reshape(t["shape"])
    return tensors, meta


def main():
    a_path, b_path, out = sys.argv[1:4]
    alpha = float(sys.argv[4]) if len(sys.argv) > 4 else 0.5
    a, meta_a = read(a_path)
    b, meta_b = read(b_path)
    if a.keys() != b.keys():
        sys.exit(f"{a_path} and {b_path} hold different tensors: "
                 f"{sorted(a.keys() ^ b.keys())[:5]}")
    for name in a:
        if a[name].shape != b[name].shape:
            sys.exit(f"{name}: shape {a[name].shape} in {a_path}, {b[name].shape} in {b_path}")
    key = "guided_stereo.guidance"
    ga, gb = (json.loads(m[key]) if key in m else {} for m in (meta_a, meta_b))
    differ = {k for k in ga.keys() & gb.keys() if ga[k] != gb[k]}
    if differ:
        sys.exit(f"the guidance records differ in {sorted(differ)}")
    header, chunks, offset = {}, [], 0
    for name in sorted(a):
        v = ((1 - alpha) * a[name].astype(np.float64)
             + alpha * b[name].astype(np.float64)).astype("<f4")
        raw = v.tobytes()
        header[name] = {"dtype": "F32", "shape": list(v.shape),
                        "data_offsets": [offset, offset + len(raw)]}
        chunks.append(raw)
        offset += len(raw)
    header["__metadata__"] = meta_a
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    tmp = out + ".tmp"
    with open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(text)) + text + b"".join(chunks))
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, out)
    changed = sum(int(not np.array_equal(a[n], b[n])) for n in a)
    print(f"{out}: {len(a)} tensors ({changed} differ between the inputs), alpha {alpha:g}")


if __name__ == "__main__":
    main()
