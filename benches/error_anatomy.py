#!/usr/bin/env python3
"""Where the guided output's error is on one pair: the EPE of `infer --weights guided` with
sparse hints, split by where the pixel lies (the expansion's region, the prior's wide layer
only, outside both) and by what it is (occluded in the right view, near a depth edge, weakly
textured, by the ground truth), beside the unguided output and the expanded hints on the
same pixels. It says which pixels hold the error that is left, so work on guidance goes
where the error is.

Hints: a uniform random subset of the pixels with valid ground truth (numpy's default_rng
with --seed), written as a KITTI 16-bit PNG and given to `infer --hints`; the regions come
from `guided-stereo expand` with the first layer's (tau 15, L 30) and the wide layer's
(tau 40, L 60) settings, the recorded guidance of `--weights guided`.

Definitions (from the ground truth d):
- occluded: pixel x of a row is occluded when a pixel x' > x of the same row lands further
  left in the right view, x' - d(x') < x - d(x) - 0.5;
- depth edge: the 7x7 morphological gradient (max - min) of d exceeds 3 px;
- weak texture: the 7x7 mean of |Sobel x| of the grey left image is below 4 (0..255).

Also: the EPE when the occluded pixels (true mask) are filled along their row from the
nearest non-occluded pixel on the left, or with the smaller of its two neighbours', the
classical occlusion fills; and with the true disparity there (the bound).

Needs numpy and opencv-python. Usage (repository root, after `cargo build --release`):
  python3 benches/error_anatomy.py [--left L --right R --gt GT] [--density 0.005]
      [--seed 1] [--flags='--median on'] [--json out.json]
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


def occluded(d, valid):
    """Pixels of the left view that a pixel further right hides in the right view."""
    out = np.zeros(d.shape, bool)
    xs = np.arange(d.shape[1])
    for y in range(d.shape[0]):
        target = xs - np.where(valid[y], d[y], 0.0)
        right_min = np.minimum.accumulate(target[::-1])[::-1]
        beyond = np.concatenate([right_min[1:], [np.inf]])
        out[y] = (beyond < target - 0.5) & valid[y]
    return out


def row_fill(d, mask, smaller):
    """Each masked pixel takes the nearest unmasked pixel's value on its left (or the
    smaller of its left and right neighbours' with `smaller`)."""
    out = d.copy()
    w = d.shape[1]
    xs = np.arange(w)
    for y in range(d.shape[0]):
        m = mask[y]
        li = np.maximum.accumulate(np.where(~m, xs, -1))
        left = np.where(li >= 0, d[y, np.clip(li, 0, w - 1)], np.inf)
        if smaller:
            ri = np.minimum.accumulate(np.where(~m, xs, w)[::-1])[::-1]
            right = np.where(ri < w, d[y, np.clip(ri, 0, w - 1)], np.inf)
            left = np.minimum(left, right)
        ok = m & np.isfinite(left)
        out[y, ok] = left[ok]
    return out


def run(cmd):
    print("$ " + " ".join(cmd), file=sys.stderr)
    subprocess.run(cmd, check=True, capture_output=True, text=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--binary", default="target/release/guided-stereo")
    ap.add_argument("--left", default="data/motorcycle/left.png")
    ap.add_argument("--right", default="data/motorcycle/right.png")
    ap.add_argument("--gt", default="data/motorcycle/disp_gt.pfm")
    ap.add_argument("--weights", default="guided")
    ap.add_argument("--density", type=float, default=0.005)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--flags", default="", help="more flags for both infer runs")
    ap.add_argument("--json", help="write the table's rows here")
    a = ap.parse_args()

    gt = read_disp(a.gt)
    valid = np.isfinite(gt) & (gt > 0)
    gt = np.where(valid, gt, 0.0)
    rng = np.random.default_rng(a.seed)
    idx = np.flatnonzero(valid)
    chosen = rng.choice(idx, int(len(idx) * a.density), replace=False)
    with tempfile.TemporaryDirectory() as tmp:
        hints = np.zeros(gt.shape, np.uint16)
        hints.flat[chosen] = np.round(gt.flat[chosen] * 256).astype(np.uint16)
        hp = os.path.join(tmp, "hints.png")
        cv2.imwrite(hp, hints)
        pair = ["--left", a.left, "--right", a.right, "--weights", a.weights, *a.flags.split()]
        run([a.binary, "infer", *pair, "--hints", hp, "--pfm", f"{tmp}/guided.pfm"])
        run([a.binary, "infer", *pair, "--pfm", f"{tmp}/none.pfm"])
        for name, tau, length in [("region", 15, 30), ("wide", 40, 60)]:
            run([a.binary, "expand", "--left", a.left, "--hints", hp, "--tau", str(tau),
                 "--length", str(length), "--out", f"{tmp}/{name}.png"])
        guided = read_pfm(f"{tmp}/guided.pfm")
        none = read_pfm(f"{tmp}/none.pfm")
        region = read_disp(f"{tmp}/region.png")
        wide = read_disp(f"{tmp}/wide.png")

    grey = cv2.cvtColor(cv2.imread(a.left), cv2.COLOR_BGR2GRAY).astype(np.float64)
    texture = cv2.blur(np.abs(cv2.Sobel(grey, cv2.CV_64F, 1, 0, ksize=3)), (7, 7))
    spread = cv2.morphologyEx(gt.astype(np.float32), cv2.MORPH_GRADIENT, np.ones((7, 7)))
    inr = region > 0
    inw = (wide > 0) & ~inr
    out = ~inr & ~(wide > 0)
    occ = occluded(gt, valid)
    edge = spread > 3
    weak = texture < 4
    expanded = np.where(inr, region, np.where(inw, wide, np.nan))

    eg, en = np.abs(guided - gt), np.abs(none - gt)
    ee = np.abs(expanded - gt)
    total = eg[valid].sum()
    rows = []
    for name, m in [
        ("all", valid), ("region (tau 15, L 30)", inr), ("wide layer only (tau 40, L 60)", inw),
        ("outside both", out), ("occluded", occ), ("occluded, outside both", occ & out),
        ("depth edge (7 px)", edge), ("depth edge, outside both", edge & out),
        ("weak texture", weak), ("outside both, none of the three", out & ~occ & ~edge & ~weak),
    ]:
        m = m & valid
        e_exp = ee[m & ~np.isnan(ee)]
        rows.append({
            "pixels": name, "fraction": m.sum() / valid.sum(), "guided": eg[m].mean(),
            "unguided": en[m].mean(),
            "expanded": e_exp.mean() if e_exp.size else None,
            "share_of_guided_error": eg[m].sum() / total,
        })
    fills = {
        "occluded filled from the left": row_fill(guided, occ, False),
        "occluded filled with the smaller neighbour": row_fill(guided, occ, True),
        "occluded set to the truth (bound)": np.where(occ, gt, guided),
    }
    fill_rows = [{"output": "guided", "epe": eg[valid].mean()}] + [
        {"output": k, "epe": np.abs(v - gt)[valid].mean()} for k, v in fills.items()]

    print(f"pair {a.left}, weights {a.weights} {a.flags}, {len(chosen)} hints "
          f"({a.density:.1%}, seed {a.seed}), {valid.sum()} px with ground truth")
    print("| pixels | fraction | EPE guided | EPE unguided | EPE expanded hints | "
          "share of guided error |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        exp = "-" if r["expanded"] is None else f"{r['expanded']:.3f}"
        print(f"| {r['pixels']} | {r['fraction']:.3f} | {r['guided']:.3f} | "
              f"{r['unguided']:.3f} | {exp} | {r['share_of_guided_error']:.3f} |")
    print()
    print("| output | EPE |")
    print("|---|---|")
    for r in fill_rows:
        print(f"| {r['output']} | {r['epe']:.4f} |")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"left": a.left, "density": a.density, "seed": a.seed,
                       "hints": len(chosen), "rows": rows, "fills": fill_rows}, f, indent=1)


if __name__ == "__main__":
    main()
