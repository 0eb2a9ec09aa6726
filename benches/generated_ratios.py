#!/usr/bin/env python3
"""The decision figures of a rule over `generated_scenes.py --json` files: per file, the guided
mode's mean EPE over the scenes with the option on against off, per density and noise, and the
mean of those ratios; where the records have them (`--base='--hint-region ...'`), the same for
the pixels inside the region without hints (`uncovered`).

Usage: python3 benches/generated_ratios.py FILE.json [FILE.json ...] [--mode guided]
"""
import argparse
import json
import os
import statistics
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from generated_scenes import variant_means  # noqa: E402


def ratios(records, mode, key):
    """On / off ratio of the mean of `key` over the scenes, per (noise, density); none when
    the records lack `key` (no `--hint-region` for `uncovered`)."""
    rows = [r for r in records if r["mode"] == mode]
    if any(r.get(key) is None for r in rows):
        return []
    out = []
    for noise, density in sorted({(r["noise"], r["density"]) for r in rows}):
        m = variant_means(rows, noise, density, mode, [key])
        out.append((noise, density, m["on"][0] / m["off"][0]))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="+")
    ap.add_argument("--mode", default="guided")
    args = ap.parse_args()
    for path in args.files:
        with open(path) as f:
            records = json.load(f)
        line = [path + ":"]
        for key, name in [("epe", "whole image"), ("uncovered", "inside the region without hints")]:
            rs = ratios(records, args.mode, key)
            if not rs:
                continue
            each = " ".join(f"{d * 100:g}% {noise} {r:.3f}" for noise, d, r in rs)
            line.append(f"{name} on/off {each}, mean {statistics.mean(r for _, _, r in rs):.3f};")
        print(" ".join(line))


if __name__ == "__main__":
    main()
