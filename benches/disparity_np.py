"""Disparity maps as numpy arrays for the benchmark scripts that need numpy and opencv-python
(`pfm.py` is the plain-Python reader): PFM in either byte order, or a KITTI 16-bit PNG."""
import sys

import cv2
import numpy as np


def read_pfm(path):
    """A PFM as float64 rows top to bottom (the first channel of a colour one)."""
    with open(path, "rb") as f:
        kind = f.readline().strip()
        if kind not in (b"Pf", b"PF"):
            sys.exit(f"{path}: not a PFM file")
        w, h = map(int, f.readline().split())
        scale = float(f.readline())
        chans = 3 if kind == b"PF" else 1
        d = np.fromfile(f, "<f4" if scale < 0 else ">f4", w * h * chans)
    if d.size != w * h * chans:
        sys.exit(f"{path}: truncated PFM")
    d = d.reshape(h, w, chans)[..., 0] if chans == 3 else d.reshape(h, w)
    return np.flipud(d).astype(np.float64)


def read_disp(path):
    """A disparity map from a PFM or a KITTI 16-bit PNG (value / 256), float64."""
    if path.endswith(".pfm"):
        return read_pfm(path)
    png = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if png is None:
        sys.exit(f"{path}: not a readable disparity PNG")
    return png.astype(np.float64) / 256.0
