#!/usr/bin/env python3
"""Our rectification against OpenCV's on the fixture rig, and the alignment check's cost: the
figures of README "Your own cameras" (python/tests/test_rectify_opencv.py asserts bounds on
the same quantities).

Measured: the largest relative difference of P1 / P2 / Q and the largest absolute one of R1 /
R2 per calibration file and alpha; the rectified images' mean and max |ours - OpenCV| (grey
levels) and the fraction that differs by more than 1; the network's disparity on both
rectified pairs (256 x 512 crop, mean |difference|); the alignment check on the raw and the
rectified pair, on the bundled rectified pairs, and its time against the 256 x 512 forward
(min and median of --rounds, alternating).

    cargo build --release --workspace --features ndarray --lib
    cp target/release/lib_native.so python/guided_stereo/_native.abi3.so
    PYTHONPATH=python python3 benches/rectify_compare.py [--rounds 3] [--json OUT]
"""

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "python" / "tests"))
import guided_stereo as gs  # noqa: E402
from test_rectify_opencv import DATA, FIX, H, W, opencv_images, opencv_rectify, rig  # noqa: E402


def cpu():
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor()


def raw_pair(r):
    r1, r2, p1, p2, *_ = opencv_rectify(r, 0.0)
    out = []
    for name, k, d, rr, pp in [("left", r["K1"], r["D1"], r1, p1), ("right", r["K2"], r["D2"], r2, p2)]:
        mx, my = cv2.initInverseRectificationMap(k, d, rr, pp, (W, H), cv2.CV_32FC1)
        out.append(cv2.remap(gs.read_rgb(DATA / f"{name}.png"), mx, my, cv2.INTER_LINEAR))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json")
    a = ap.parse_args()
    r = rig(FIX / "stereo.yml")
    raw = raw_pair(r)
    res = {"cpu": cpu(), "threads": os.cpu_count(), "opencv": cv2.__version__,
           "load": os.getloadavg(), "files": []}
    for files, scale in [(["stereo.yml"], 1.0), (["stereo.xml"], 1.0),
                         (["intrinsics.yml", "extrinsics.yml"], 1.0), (["camchain.yaml"], 1000.0)]:
        for alpha in [0.0, 0.5, 1.0, -1.0]:
            want = opencv_rectify(r, alpha)
            left, right, _, info = gs.rectify(raw[0], raw[1], [FIX / f for f in files], alpha=alpha)
            p2 = np.asarray(info["P2"]); p2[0, 3] *= scale
            q = np.asarray(info["Q"]); q[3] /= scale
            rel = max(float(np.max(np.abs(o - t) / np.maximum(np.abs(t), 1.0)))
                      for o, t in [(np.asarray(info["P1"]), want[2]), (p2, want[3]), (q, want[4])])
            rot = max(float(np.max(np.abs(np.asarray(info[k]) - want[i]))) for i, k in [(0, "R1"), (1, "R2")])
            imgs = []
            for o, t in zip([left, right], opencv_images(r, want, raw)):
                d = np.abs(o.astype(int) - t.astype(int))
                imgs.append({"mean": float(d.mean()), "max": int(d.max()), "over_1": float((d > 1).mean())})
            res["files"].append({"files": files, "alpha": alpha, "P_Q_max_rel": rel, "R_max_abs": rot, "images": imgs})
            print(f"{'+'.join(files):28s} alpha {alpha:4}: P/Q rel {rel:.1e}, R abs {rot:.1e}, "
                  f"image |d| mean {imgs[0]['mean']:.3f}/{imgs[1]['mean']:.3f}, max {imgs[0]['max']}/{imgs[1]['max']}, "
                  f">1: {100 * imgs[0]['over_1']:.3f}/{100 * imgs[1]['over_1']:.3f} %")

    want = opencv_rectify(r, 0.0)
    left, right, _, _ = gs.rectify(raw[0], raw[1], [FIX / "stereo.yml"])
    ol, orr = opencv_images(r, want, raw)
    crop = (slice(120, 376), slice(120, 632))
    model = gs.StereoModel.kitti2015()
    c = lambda im: np.ascontiguousarray(im[crop])  # noqa: E731
    fwd, chk = [], []
    for _ in range(a.rounds):
        t = time.perf_counter(); ours = model.predict(c(left), c(right)); fwd.append(time.perf_counter() - t)
        t = time.perf_counter(); gs.check_alignment(c(left), c(right)); chk.append(time.perf_counter() - t)
    theirs = model.predict(c(ol), c(orr))
    res["disparity_mean_abs_px"] = float(np.nanmean(np.abs(ours - theirs)))
    res["forward_256x512_s"] = {"min": min(fwd), "median": float(np.median(fwd))}
    res["check_256x512_s"] = {"min": min(chk), "median": float(np.median(chk))}
    res["check_cost_ratio"] = float(np.median(chk) / np.median(fwd))
    checks = {"raw": gs.check_alignment(*raw), "rectified": gs.check_alignment(left, right)}
    for name in ["motorcycle", "oakd_desk"]:
        d = ROOT / "data" / name
        checks[name] = gs.check_alignment(gs.read_rgb(d / "left.png"), gs.read_rgb(d / "right.png"))
    res["checks"] = checks
    print(f"disparity on ours vs OpenCV's rectified pair: mean |d| {res['disparity_mean_abs_px']:.4f} px")
    print(f"check 256x512: median {1e3 * np.median(chk):.1f} ms = {100 * res['check_cost_ratio']:.2f} % of the forward "
          f"(median {np.median(fwd):.2f} s)")
    for k, v in checks.items():
        print(f"check {k:10s}: vertical {v['vertical_px']} px, {v['matches']} matches, misaligned {v['misaligned']}, {v['millis']:.1f} ms")
    print(f"CPU {res['cpu']}, {res['threads']} threads, load {res['load']}")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
