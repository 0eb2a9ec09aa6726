#!/usr/bin/env python3
"""The disparity band against every level, and Winograd against the direct kernel: accuracy
and time of the guided prediction.

Runs `guided-stereo eval --modes guided --weights guided --hint-density D` on a pair with
ground truth, once per (`--disp-range`, `--conv3d`) setting and round, alternating the
settings within each round so that all of them see the same minutes of a shared machine.
Prints per setting: the
band's EPE and bad-3 (the same every round: the hints are seeded), the guided prediction's
seconds (min and median over the rounds; eval's `seconds` of the row: consistency check,
expansion, fields, prior and forward, without loading), their ratio to `full`, and the load
average before each run.

Usage (from the repository root, after `cargo build --release`):
  python3 benches/band_compare.py [--rounds 3] [--density 0.05] \
      [--range full --range auto --range 0:95 ...] [--conv3d direct --conv3d winograd] \
      [--json out.json]
"""
import argparse
import json
import os
import platform
import statistics
import subprocess


def load():
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def cpu():
    try:
        with open("/proc/cpuinfo") as f:
            text = f.read()
    except OSError:
        return platform.processor()
    def field(name):
        return next((l.split(":", 1)[1].strip() for l in text.splitlines()
                     if l.split(":", 1)[0].strip() == name), "?")
    # "AMD EPYC" alone names Zen 1 to Zen 4 alike: the family and model tell them apart.
    model = f"{field('model name')} (family {field('cpu family')} model {field('model')})"
    flags = next((l.split(":", 1)[1].split() for l in text.splitlines() if l.startswith("flags")), [])
    wanted = [f for f in flags if f.startswith(("avx", "amx", "fma"))]
    return f"{model}; flags {' '.join(wanted)}; {os.cpu_count()} cores"


def run(binary, pair, density, band, conv3d, seed):
    left, right, gt = pair
    out = subprocess.run(
        [binary, "eval", "--left", left, "--right", right, "--gt", gt, "--weights", "guided",
         "--modes", "guided", "--hint-density", str(density), "--seed", str(seed),
         "--disp-range", band, "--conv3d", conv3d, "--json"],
        check=True, capture_output=True, text=True).stdout
    v = json.loads(out.strip().splitlines()[-1])
    rec = v["records"][0]
    return rec["all"]["epe"], rec["all"]["bad3"], rec["seconds"]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--binary", default="target/release/guided-stereo")
    ap.add_argument("--left", default="data/motorcycle/left.png")
    ap.add_argument("--right", default="data/motorcycle/right.png")
    ap.add_argument("--gt", default="data/motorcycle/disp_gt.pfm")
    ap.add_argument("--density", type=float, default=0.05)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--range", action="append", help="--disp-range values (default full, auto)")
    ap.add_argument("--conv3d", action="append",
                    help="--conv3d values (default auto); several: every range with each")
    ap.add_argument("--json", help="write the results here")
    a = ap.parse_args()
    convs = a.conv3d or ["auto"]
    # A setting is the range, with its --conv3d value after a slash when there are several.
    settings = [(r, c) for r in (a.range or ["full", "auto"]) for c in convs]
    name = {s: s[0] if len(convs) == 1 else f"{s[0]} / {s[1]}" for s in settings}
    ranges = [name[s] for s in settings]
    pair = (a.left, a.right, a.gt)
    rows = {r: {"epe": None, "bad3": None, "seconds": [], "load": []} for r in ranges}
    for i in range(a.rounds):
        order = settings if i % 2 == 0 else list(reversed(settings))
        for band, conv in order:
            r = name[(band, conv)]
            rows[r]["load"].append(load())
            epe, bad3, secs = run(a.binary, pair, a.density, band, conv, a.seed)
            rows[r].update(epe=epe, bad3=bad3)
            rows[r]["seconds"].append(secs)
    base = rows.get(name.get(("full", convs[0])))
    print(f"CPU: {cpu()}")
    print(f"pair {a.left}, guided weights, {100 * a.density:g} % hints (seed {a.seed}), {a.rounds} rounds")
    first = ranges[0] if base is None else name[("full", convs[0])]
    print(f"| --disp-range{'' if len(convs) == 1 else ' / --conv3d'} | EPE | bad-3 | s (min) | "
          f"s (median) | time / {first} (median) | load |")
    print("|---|---|---|---|---|---|---|")
    for r in ranges:
        s = rows[r]["seconds"]
        ratio = statistics.median(s) / statistics.median(base["seconds"]) if base else None
        rows[r]["ratio_to_full"] = ratio
        print(f"| {r} | {rows[r]['epe']:.4f} | {100 * rows[r]['bad3']:.2f} % | {min(s):.1f} | "
              f"{statistics.median(s):.1f} | {ratio:.2f} | {rows[r]['load']} |"
              if ratio is not None else
              f"| {r} | {rows[r]['epe']:.4f} | {100 * rows[r]['bad3']:.2f} % | {min(s):.1f} | "
              f"{statistics.median(s):.1f} | - | {rows[r]['load']} |")
    if a.json:
        with open(a.json + ".tmp", "w") as f:
            json.dump({"cpu": cpu(), "pair": pair, "density": a.density, "seed": a.seed,
                       "rounds": a.rounds, "rows": rows}, f, indent=1)
        os.replace(a.json + ".tmp", a.json)


if __name__ == "__main__":
    main()
