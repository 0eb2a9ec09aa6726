#!/usr/bin/env python3
"""EPE of a prediction against ground truth over all valid pixels and over the pixels a
left-right check kept (both PFM; inf / NaN = invalid), and the share it invalidated.

Usage: python3 score.py GT.pfm ALL.pfm CHECKED.pfm [--json]
"""
import json
import math
import struct
import sys


def read_pfm(path):
    with open(path, "rb") as f:
        assert f.readline().strip() == b"Pf", f"{path}: not a grey PFM"
        w, h = map(int, f.readline().split())
        scale = float(f.readline())
        fmt = "<" if scale < 0 else ">"
        vals = struct.unpack(f"{fmt}{w * h}f", f.read(4 * w * h))
    rows = [vals[(h - 1 - y) * w:(h - y) * w] for y in range(h)]  # bottom-to-top
    return w, h, [v for r in rows for v in r]


def ok(v):
    return math.isfinite(v) and v > 0


gt, full, checked = (read_pfm(p)[2] for p in sys.argv[1:4])
err_all = [abs(p - g) for p, g in zip(full, gt) if ok(g)]
kept = [abs(p - g) for p, c, g in zip(full, checked, gt) if ok(g) and math.isfinite(c)]
dropped = sum(1 for c in checked if not math.isfinite(c)) / len(checked)
out = {
    "epe_all": sum(err_all) / len(err_all),
    "bad3_all": sum(e >= 3 for e in err_all) / len(err_all),
    "epe_kept": sum(kept) / len(kept),
    "bad3_kept": sum(e >= 3 for e in kept) / len(kept),
    "invalidated_share": dropped,
    "valid_gt_px": len(err_all),
    "kept_valid_gt_px": len(kept),
}
print(json.dumps(out) if "--json" in sys.argv else
      f"EPE all {out['epe_all']:.4f} (bad-3 {100 * out['bad3_all']:.2f} %), kept "
      f"{out['epe_kept']:.4f} (bad-3 {100 * out['bad3_kept']:.2f} %), invalidated "
      f"{100 * dropped:.1f} % of the pixels")
