#!/usr/bin/env python3
"""The decision figures of a rule over `generated_scenes.py --json` files: per file, the guided
mode's mean EPE over the scenes with the option on against off, per density and noise, and the
mean of those ratios; where the records have them (`--base='--hint-region ...'`), the same for
the pixels inside the region without hints (`uncovered`).

Usage: python3 benches/generated_ratios.py FILE.json [FILE.json ...] [--mode guided]
"""
import argparse
import json
import statistics


def ratios(records, mode, key):
    """On / off ratio of the mean of `key` over the scenes, per (noise, density)."""
    groups = {}
    for r in records:
        if r["mode"] != mode or r.get(key) is None:
            continue
        groups.setdefault((r["noise"], r["density"]), {}).setdefault(r["variant"], []).append(r[key])
    out = []
    for (noise, density), by in sorted(groups.items()):
        if "on" in by and "off" in by:
            out.append((noise, density, statistics.mean(by["on"]) / statistics.mean(by["off"])))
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
