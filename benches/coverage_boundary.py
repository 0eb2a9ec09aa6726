#!/usr/bin/env python3
"""Where partial coverage costs: the guided output with hints only below a row (a forward
LiDAR's band, eval's `--hint-region rows:FROM:1`) against the same hints over the whole
image, per band of rows by distance from the coverage's first row, on one pair with ground
truth. It says whether the covered rows lose everywhere (the network reads the missing hints
as a change of scene) or only near the line, where full coverage has hints above that
partial coverage cannot have; and, above the line, whether the uncovered rows stay at the
unguided output.

Hints: a uniform random subset of the pixels with valid ground truth (numpy's default_rng
with --seed), written as a KITTI 16-bit PNG; the partial set is the same hints with the
rows above the line removed. Three `infer` runs: full, partial, no hints.

Needs numpy and opencv-python. Usage (repository root, after `cargo build --release`):
  python3 benches/coverage_boundary.py [--left L --right R --gt GT] [--weights guided]
      [--density 0.1] [--from 0.4] [--seed 0] [--flags='--pin off'] [--json out.json]
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile

import cv2
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from disparity_np import read_disp, read_pfm  # noqa: E402

BANDS = [(0, 8), (8, 16), (16, 32), (32, 64), (64, 128), (128, 10**6)]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--binary", default="target/release/guided-stereo")
    ap.add_argument("--left", default="data/motorcycle/left.png")
    ap.add_argument("--right", default="data/motorcycle/right.png")
    ap.add_argument("--gt", default="data/motorcycle/disp_gt.pfm")
    ap.add_argument("--weights", default="guided")
    ap.add_argument("--density", type=float, default=0.1)
    ap.add_argument("--from", dest="start", type=float, default=0.4,
                    help="first covered row, fraction of the height")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--flags", default="", help="more flags for every infer run")
    ap.add_argument("--json", help="write the rows here")
    a = ap.parse_args()

    gt = read_disp(a.gt)
    valid = np.isfinite(gt) & (gt > 0)
    gt = np.where(valid, gt, 0.0)
    h = gt.shape[0]
    # The first covered row: eval's rule, a row is covered when its centre is at or below it.
    line = int(np.ceil(a.start * h - 0.5))
    rng = np.random.default_rng(a.seed)
    idx = np.flatnonzero(valid)
    chosen = rng.choice(idx, int(len(idx) * a.density), replace=False)
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        full = np.zeros(gt.shape, np.uint16)
        full.flat[chosen] = np.round(gt.flat[chosen] * 256).astype(np.uint16)
        part = full.copy()
        part[:line] = 0
        pair = ["--left", a.left, "--right", a.right, "--weights", a.weights, *a.flags.split()]
        for name, hints in [("full", full), ("partial", part), ("none", None)]:
            cmd = [a.binary, "infer", *pair, "--pfm", f"{tmp}/{name}.pfm"]
            if hints is not None:
                cv2.imwrite(f"{tmp}/{name}.png", hints)
                cmd += ["--hints", f"{tmp}/{name}.png"]
            print("$ " + " ".join(cmd), file=sys.stderr)
            subprocess.run(cmd, check=True, capture_output=True)
            out[name] = np.abs(read_pfm(f"{tmp}/{name}.pfm") - gt)
    rows = np.arange(h)[:, None] * np.ones(gt.shape[1], dtype=int)[None, :]
    table = []
    print(f"pair {a.left}, weights {a.weights}, {len(chosen)} hints ({100 * a.density:g} %, "
          f"seed {a.seed}), covered rows {line}..{h} (from {a.start:g}); flags {a.flags!r}")
    print("| rows | pixels | EPE full coverage | EPE partial | partial / full | EPE unguided |")
    print("|---|---|---|---|---|---|")
    spans = [("below", lo, hi) for lo, hi in BANDS] + [("above", lo, hi) for lo, hi in BANDS]
    spans.insert(len(BANDS), ("covered", 0, 10**6))
    spans.append(("uncovered", 0, 10**6))
    for side, lo, hi in spans:
        if side in ("below", "covered"):
            m = valid & (rows >= line + lo) & (rows < line + hi)
        else:
            m = valid & (rows < line - lo) & (rows >= line - hi)
        if not m.any():
            continue
        f, p, n = (float(out[k][m].mean()) for k in ("full", "partial", "none"))
        top = "" if hi >= 10**6 else f"{hi}"
        label = (f"all {side}" if side in ("covered", "uncovered")
                 else f"{side} the line, {lo}-{top or 'end'} px")
        print(f"| {label} | {int(m.sum())} | {f:.3f} | {p:.3f} | {p / f:.2f} | {n:.3f} |")
        table.append({"rows": label, "pixels": int(m.sum()), "full": f, "partial": p,
                      "unguided": n})
    if a.json:
        with open(a.json, "w") as fh:
            json.dump({"weights": a.weights, "density": a.density, "from": a.start,
                       "seed": a.seed, "line": line, "rows": table}, fh, indent=1)


if __name__ == "__main__":
    main()
