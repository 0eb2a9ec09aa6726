#!/usr/bin/env python3
"""The decision figures of a rule over `generated_scenes.py --json` files: per file, the guided
mode's mean EPE over the scenes with the option on against off, per density and noise, and the
mean of those ratios; where the records have them (`--base='--hint-region ...'`), the same for
the pixels inside the region without hints (`uncovered`); then bad-3's mean ratio, and per
scene the on / off EPE ratio averaged over the rows: its median over the scenes and on how many
scenes it is above 1 (a mean EPE over a few scenes is carried by the worst of them: on weakly
textured generated scenes, by how far the network guesses where nothing matches;
`docs/results/guided_camo/RULE.md`).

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


def per_scene(records, mode):
    """Per scene, the mean over (noise, density) rows of its on / off EPE ratio."""
    by = {}
    for r in records:
        if r["mode"] == mode:
            by.setdefault((r["scene"], r["noise"], r["density"]), {})[r["variant"]] = r["epe"]
    scenes = {}
    for (scene, _, _), v in by.items():
        if "on" in v and "off" in v and v["off"] > 0:
            scenes.setdefault(scene, []).append(v["on"] / v["off"])
    return {s: statistics.mean(v) for s, v in sorted(scenes.items())}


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
        bad3 = ratios(records, args.mode, "bad3")
        if bad3 and all(r == r for _, _, r in bad3):
            line.append(f"bad-3 on/off mean {statistics.mean(r for _, _, r in bad3):.3f};")
        scenes = per_scene(records, args.mode)
        if scenes:
            worse = sum(v > 1 for v in scenes.values())
            line.append(f"per scene EPE on/off median {statistics.median(scenes.values()):.3f}, "
                        f"above 1 on {worse} of {len(scenes)}")
        print(" ".join(line))


if __name__ == "__main__":
    main()
