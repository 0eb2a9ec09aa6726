#!/usr/bin/env python3
"""What a goal of `guided EPE <= F x the best simple alternative` asks, from a
`guidance_table.py --json` file: per density, the expanded region's share of the pixels, and
the EPE that guided would need outside the region with its EPE inside kept (against the
unguided network's and guided's own there), or inside with its EPE outside kept (against
paste's inside). Arithmetic on the measured records, nothing run.

Usage: python3 benches/goal_gap.py docs/results/guidance_vs_simple/motorcycle.json [--factor 0.8]
    [--noise clean]
"""
import argparse
import json


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("table")
    ap.add_argument("--factor", type=float, default=0.8)
    ap.add_argument("--noise", default="clean")
    args = ap.parse_args()
    with open(args.table) as f:
        rows = json.load(f)["full"][args.noise]
    by = {(r["density"], r["mode"]): r for r in rows}
    for d in sorted({r["density"] for r in rows}):
        g, none, paste = by[(d, "guided")], by[(d, "none")], by[(d, "paste")]
        share = g["region_share"]
        best = min(by[(d, m)]["all"]["epe"] for m in ("none", "paste", "complete") if (d, m) in by)
        target = args.factor * best
        g_in, g_out = g["region"]["epe"], g["outside"]["epe"]
        n_out, p_in = none["outside"]["epe"], paste["region"]["epe"]
        need_out = (target - share * g_in) / (1 - share)
        need_in = (target - (1 - share) * g_out) / share
        print(
            f"{d * 100:g} %: region {share * 100:.0f} % of the pixels, target {target:.3f} "
            f"({args.factor} x {best:.3f}); outside the region guided needs {need_out:.3f} = "
            f"{need_out / n_out:.2f}x unguided there ({n_out:.3f}; it has {g_out:.3f} = "
            f"{g_out / n_out:.2f}x), or inside {need_in:.3f} = {need_in / p_in:.2f}x paste there "
            f"({p_in:.3f}; it has {g_in:.3f})"
        )


if __name__ == "__main__":
    main()
