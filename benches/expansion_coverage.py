#!/usr/bin/env python3
"""How much of an image the hints' expansion reaches: the share of pixels inside the
cross-based colour regions (`guided-stereo expand --json`, `coverage`) of uniform random hint
positions, for the prior's first layer (tau 15, L 30) and its wide layer (tau 40, L 60), at
several densities. It needs no ground truth, so it can be measured on any real image (the
OAK-D pair, which has none) and set against the generated scenes the options are decided on:
it says how much of a scene each layer carries, a statistic of the images' colour, not of the
network.

Usage (from the repository root, after `cargo build --release --examples`):
  python3 benches/expansion_coverage.py [--images A.png,B.png] [--scenes 8 --weak 0,0.5]
      [--densities 0.005,0.02,0.1] [--seed 0] [--json out.json]
"""
import argparse
import json
import os
import random
import struct
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from pfm import write_pfm  # noqa: E402

LAYERS = [("first", 15, 30), ("wide", 40, 60)]


def png_size(path):
    """(width, height) from a PNG's header."""
    with open(path, "rb") as f:
        head = f.read(24)
    if head[:8] != b"\x89PNG\r\n\x1a\n":
        sys.exit(f"{path}: not a PNG")
    return struct.unpack(">II", head[16:24])


def coverage(binary, left, density, seed, tmp):
    """Per layer, the share of pixels the expansion of uniform hints at `density` reaches."""
    w, h = png_size(left)
    rng = random.Random(seed)
    # Any positive value: the regions depend on the positions and the colours only.
    data = [10.0 if rng.random() < density else 0.0 for _ in range(w * h)]
    hints = os.path.join(tmp, "hints.pfm")
    write_pfm(hints, w, h, data)
    out = {}
    for name, tau, length in LAYERS:
        cmd = [binary, "expand", "--left", left, "--hints", hints, "--out",
               os.path.join(tmp, "e.png"), "--tau", str(tau), "--length", str(length), "--json"]
        res = subprocess.run(cmd, check=True, capture_output=True, text=True)
        out[name] = json.loads(res.stdout)["coverage"]
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--binary", default="target/release/guided-stereo")
    ap.add_argument("--writer", default="target/release/examples/write_scenes")
    ap.add_argument("--images", default="data/oakd_desk/left.png,data/motorcycle/left.png",
                    help="left images, comma-separated ('' for none)")
    ap.add_argument("--scenes", type=int, default=8, help="generated scenes per set (0: none)")
    ap.add_argument("--weak", default="0,0.5",
                    help="shares of weakly textured surfaces, one generated set each")
    ap.add_argument("--curve", default="0", help="write_scenes CURVE of the generated sets")
    ap.add_argument("--contrast", default="1", help="write_scenes CONTRAST of the generated sets")
    ap.add_argument("--camouflage", default="0",
                    help="write_scenes CAMOUFLAGE of the generated sets")
    ap.add_argument("--densities", default="0.005,0.02,0.1")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="write every record here")
    a = ap.parse_args()
    densities = [float(d) for d in a.densities.split(",")]
    records = []
    with tempfile.TemporaryDirectory() as tmp:
        sources = [(os.path.basename(os.path.dirname(p)) or p, [p])
                   for p in a.images.split(",") if p]
        for weak in (a.weak.split(",") if a.scenes > 0 else []):
            d = os.path.join(tmp, f"weak{weak}")
            os.makedirs(d)
            # The generated sets of benches/generated_scenes.py: slant 0.2, no thin
            # structures, 8 layers.
            subprocess.run([a.writer, d, str(a.scenes), "0.2", "0", weak, a.curve, "8",
                            a.contrast, a.camouflage],
                           check=True, capture_output=True)
            sources.append((f"generated, weak {weak}",
                            [os.path.join(d, f"s{s}", "left.png") for s in range(a.scenes)]))
        print(f"share of pixels the expansion of uniform hints reaches (seed {a.seed}); "
              f"first layer tau 15 L 30, wide layer tau 40 L 60; generated: mean (min-max)")
        head = " | ".join(f"{layer} {100 * dens:g} %" for layer, _, _ in LAYERS for dens in densities)
        print(f"| images | {head} |")
        print("|---" * (1 + len(LAYERS) * len(densities)) + "|")
        for name, lefts in sources:
            # Both layers from one call per image and density.
            got = {dens: [coverage(a.binary, p, dens, a.seed, tmp) for p in lefts]
                   for dens in densities}
            cells = []
            for layer, _, _ in LAYERS:
                for dens in densities:
                    vals = [c[layer] for c in got[dens]]
                    records.append({"images": name, "layer": layer, "density": dens,
                                    "coverage": vals})
                    mean = sum(vals) / len(vals)
                    cells.append(f"{mean:.2f}" if len(vals) == 1
                                 else f"{mean:.2f} ({min(vals):.2f}-{max(vals):.2f})")
            print(f"| {name} | " + " | ".join(cells) + " |")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(records, f, indent=1)


if __name__ == "__main__":
    main()
