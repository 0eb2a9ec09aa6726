#!/usr/bin/env python3
"""Mean |bf16 - fp32| and EPE of the demo's KITTI PNGs (numpy + Pillow, e.g. the peer venv).

Usage: python3 compare_pngs.py /tmp/demo_fp32 /tmp/demo_bf16 data/motorcycle/disp_gt.png
"""
import sys

import numpy as np
from PIL import Image


def read(path):
    return np.array(Image.open(path)).astype(np.float64) / 256


fp32_dir, bf16_dir, gt_path = sys.argv[1:4]
gt = read(gt_path)
valid = gt > 0
print("Motorcycle (bundled, 741x500), demo outputs (KITTI 16-bit PNGs, 1/256 px steps), bf16 against fp32")
for name, what in (("motorcycle_disparity", "unguided (kitti2015 weights)"),
                   ("motorcycle_guided", "guided (guided weights, 17,164 hints = 5 %)")):
    a, b = read(f"{fp32_dir}/{name}.png"), read(f"{bf16_dir}/{name}.png")
    d = np.abs(a - b)
    ea, eb = np.abs(a - gt)[valid].mean(), np.abs(b - gt)[valid].mean()
    print(f"{what}: mean |bf16 - fp32| {d.mean():.4f} px, 99th percentile {np.percentile(d, 99):.4f}, "
          f"max {d.max():.3f}; EPE fp32 {ea:.4f}, bf16 {eb:.4f} (difference {abs(ea - eb):.4f})")
