#!/usr/bin/env python3
"""Winograd against the direct kernel on the network's output: max and mean |d| of the
disparities `guided-stereo infer --pfm` writes with `--conv3d direct` and `--conv3d
winograd` for one pair (every level, `--disp-range full`), unguided with the official
weights and, when `--gt` is given, guided with the bundled checkpoint and 5 % of the ground
truth's pixels as hints (Python's `random`, seed 0, written to a PFM passed to `--hints`).

Usage (from the repository root, after `cargo build --release`):
  python3 benches/winograd_diff.py [--left L --right R] [--gt GT.pfm] [--json out.json]
"""
import argparse
import json
import os
import random
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from pfm import read_pfm, write_pfm  # noqa: E402


def infer(binary, left, right, conv, out, extra):
    subprocess.run([binary, "infer", "--left", left, "--right", right, "--disp-range", "full",
                    "--conv3d", conv, "--pfm", out, *extra], check=True, capture_output=True)
    return read_pfm(out)


def compare(a, b):
    finite = [(p, q) for p, q in zip(a[2], b[2]) if p == p and q == q and abs(p) != float("inf")]
    diffs = [abs(p - q) for p, q in finite]
    return {"max_abs": max(diffs), "mean_abs": sum(diffs) / len(diffs), "pixels": len(diffs),
            "identical": sum(d == 0 for d in diffs) / len(diffs)}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--binary", default="target/release/guided-stereo")
    ap.add_argument("--left", default="data/motorcycle/left.png")
    ap.add_argument("--right", default="data/motorcycle/right.png")
    ap.add_argument("--gt", default="data/motorcycle/disp_gt.pfm")
    ap.add_argument("--density", type=float, default=0.05)
    ap.add_argument("--json", help="write the results here")
    a = ap.parse_args()
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        runs = {"unguided (kitti2015)": []}
        if a.gt:
            w, h, gt = read_pfm(a.gt)
            rng = random.Random(0)
            hints = [v if (v == v and 0 < v < float("inf") and rng.random() < a.density) else 0.0
                     for v in gt]
            hp = os.path.join(tmp, "hints.pfm")
            write_pfm(hp, w, h, hints)
            runs[f"guided (guided, {100 * a.density:g} % hints)"] = ["--weights", "guided",
                                                                    "--hints", hp]
        for label, extra in runs.items():
            out = {c: infer(a.binary, a.left, a.right, c, os.path.join(tmp, f"{c}.pfm"), extra)
                   for c in ("direct", "winograd")}
            results[label] = compare(out["winograd"], out["direct"])
            r = results[label]
            print(f"{label}: winograd - direct over {r['pixels']} px: max |d| {r['max_abs']:.2e} px, "
                  f"mean |d| {r['mean_abs']:.2e} px, identical {100 * r['identical']:.1f} %")
    if a.json:
        with open(a.json + ".tmp", "w") as f:
            json.dump({"left": a.left, "right": a.right, "results": results}, f, indent=1)
        os.replace(a.json + ".tmp", a.json)


if __name__ == "__main__":
    main()
