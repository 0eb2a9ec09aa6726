#!/usr/bin/env python3
"""The temporal prior on a still real scene: one pair given as N identical frames to
`guided-stereo infer --sequence`, against the pair alone (`infer` without `--sequence`).
The images do not change, so a frame that differs from the pair alone is the prior's doing:
with ground truth (`--gt`) each frame's EPE and bad-3, and for every pair the mean |d| of
each frame against the pair alone and the share of pixels more than 3 px from it (the
drift). A prior that helps lowers the EPE a little and drifts little; one that feeds its own
errors back grows both frame after frame.

Usage (from the repository root, after `cargo build --release`):
  python3 benches/still_scene.py [--left L --right R [--gt GT.pfm]] [--frames 3] [--json out.json]
      [-- infer options, e.g. --weights guided]
The default pairs: data/motorcycle (with its ground truth) and, when it exists,
../shared/data/oakd_desk_nogt (no ground truth: drift only).
"""
import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from pfm import read_pfm  # noqa: E402


def valid(v):
    return v == v and abs(v) != float("inf") and v > 0


def scores(pred, gt):
    """(EPE, bad-3 share) of `pred` over the valid pixels of `gt` (PFM value lists)."""
    errs = [abs(p - g) for p, g in zip(pred, gt) if valid(g)]
    return sum(errs) / len(errs), sum(e > 3 for e in errs) / len(errs)


def drift(pred, alone):
    """(mean |d|, share > 3 px) of `pred` against `alone` where both are finite."""
    d = [abs(p - a) for p, a in zip(pred, alone) if p == p and a == a]
    return sum(d) / len(d), sum(x > 3 for x in d) / len(d)


def run_pair(name, left, right, gt, frames, extra, tmp):
    binary = "target/release/guided-stereo"
    alone_pfm = os.path.join(tmp, f"{name}_alone.pfm")
    subprocess.run([binary, "infer", "--left", left, "--right", right, "--pfm", alone_pfm, *extra],
                   check=True, capture_output=True)
    alone = read_pfm(alone_pfm)[2]
    dirs = {side: os.path.join(tmp, f"{name}_{side}") for side in ("l", "r", "out")}
    for side, src in (("l", left), ("r", right)):
        os.makedirs(dirs[side])
        for t in range(frames):
            shutil.copy(src, os.path.join(dirs[side], f"{t:03}.png"))
    subprocess.run([binary, "infer", "--left", dirs["l"], "--right", dirs["r"], "--pfm",
                    dirs["out"], "--sequence", *extra], check=True, capture_output=True)
    row = {"pair": name, "left": left, "frames": []}
    truth = read_pfm(gt)[2] if gt else None
    if truth:
        row["alone"] = dict(zip(("epe", "bad3"), scores(alone, truth)))
    for t in range(frames):
        pred = read_pfm(os.path.join(dirs["out"], f"{t:03}.pfm"))[2]
        f = dict(zip(("drift_mean", "drift_over_3px"), drift(pred, alone)))
        if truth:
            f.update(zip(("epe", "bad3"), scores(pred, truth)))
        row["frames"].append(f)
    return row


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--left")
    p.add_argument("--right")
    p.add_argument("--gt")
    p.add_argument("--frames", type=int, default=3)
    p.add_argument("--json")
    args, extra = p.parse_known_args()
    extra = [a for a in extra if a != "--"]
    if args.gt and not args.gt.endswith(".pfm"):
        sys.exit(f"--gt {args.gt}: a PFM, please")
    if args.left:
        pairs = [("pair", args.left, args.right, args.gt)]
    else:
        pairs = [("motorcycle", "data/motorcycle/left.png", "data/motorcycle/right.png",
                  "data/motorcycle/disp_gt.pfm")]
        oak = "../shared/data/oakd_desk_nogt"
        if os.path.isdir(oak):
            pairs.append(("oakd_desk", f"{oak}/left.png", f"{oak}/right.png", None))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, left, right, gt in pairs:
            row = run_pair(name, left, right, gt, args.frames, extra, tmp)
            rows.append(row)
            head = (f"{name}: alone EPE {row['alone']['epe']:.4f} bad-3 "
                    f"{100 * row['alone']['bad3']:.2f} %" if "alone" in row else f"{name}:")
            print(head)
            for t, f in enumerate(row["frames"]):
                acc = (f"EPE {f['epe']:.4f} bad-3 {100 * f['bad3']:.2f} %  " if "epe" in f else "")
                print(f"  frame {t}: {acc}against alone: mean |d| {f['drift_mean']:.3f}, "
                      f"> 3 px {100 * f['drift_over_3px']:.2f} %")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"infer_options": extra, "frames": args.frames, "rows": rows}, f, indent=1)
            f.write("\n")


if __name__ == "__main__":
    main()
