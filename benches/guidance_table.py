#!/usr/bin/env python3
"""Guidance against every simple alternative on one pair: `guided-stereo eval --densities`
sweeps of none (unguided), paste, complete (the hints completed alone, IP-Basic) and guided,
clean and with two noise levels, then the same clean sweep with hints only in a band of
rows (`--hint-region`). Prints two Markdown tables:

1. density x noise x mode: EPE / bad-3 over all pixels, EPE inside and outside the expanded
   region, and EPE and bad-3 over the best simple row's (none, paste, complete);
2. partial coverage: per density and mode, EPE over the covered and the uncovered rows, set
   against the unguided network's there (uncovered) and against the same mode with full
   coverage on the same rows (covered; the full sweeps run with `--score-region`).

Usage (from the repository root, after `cargo build --release`):
  python3 benches/guidance_table.py [--left L --right R --gt GT] [--weights guided]
      [--densities 0.005,0.01,0.02,0.05,0.1] [--region rows:0.4:1] [--json out.json]
      [--guidance='--residual-sigma 20'] [--noises clean] [--declare-region]

`--region holes:12:0.08` scores dropouts of whole areas instead of a band of rows (the
uncovered pixels are then those of the discs).
"""
import argparse
import json
import os
import subprocess
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from noise_levels import add_noises_argument, chosen_noises  # noqa: E402

MODES = "none,paste,complete,guided"


def sweep(a, sigma, outliers, region=None, score=None, extra=""):
    cmd = [a.binary, "eval", "--left", a.left, "--right", a.right, "--gt", a.gt,
           "--weights", a.weights, "--modes", MODES, "--densities", a.densities,
           "--hint-noise", str(sigma), "--hint-outliers", str(outliers),
           "--seed", str(a.seed), "--plot", "/dev/null", "--json"]
    if region:
        cmd += ["--hint-region", region]
    if score:
        cmd += ["--score-region", score]
    cmd += a.guidance.split() + extra.split()
    print("$ " + " ".join(cmd), file=sys.stderr)
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return json.loads(out)["records"]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--binary", default="target/release/guided-stereo")
    ap.add_argument("--left", default="data/motorcycle/left.png")
    ap.add_argument("--right", default="data/motorcycle/right.png")
    ap.add_argument("--gt", default="data/motorcycle/disp_gt.pfm")
    ap.add_argument("--weights", default="guided")
    ap.add_argument("--densities", default="0.005,0.01,0.02,0.05,0.1")
    ap.add_argument("--region", default="rows:0.4:1")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="write every record here")
    add_noises_argument(ap, "hint noise levels of the full-coverage table (clean always runs)")
    ap.add_argument("--guidance", default="",
                    help="guidance flags for eval, e.g. '--residual-sigma 20'")
    ap.add_argument("--declare-region", action="store_true",
                    help="the partial run declares --region as the sensor's coverage "
                         "(--guided-area): outside it the network's own output")
    a = ap.parse_args()
    noises = chosen_noises(ap, a.noises, always=["clean"])

    # Full coverage, also scored on the rows the partial run covers.
    results = {name: sweep(a, s, o, score=a.region) for name, s, o in noises}
    declared = f"--guided-area {a.region}" if a.declare_region else ""
    partial = sweep(a, 0.0, 0.0, a.region, extra=declared)

    print(f"pair {a.left}, weights {a.weights}, seed {a.seed}")
    print("| density | noise | mode | EPE | bad-3 | EPE in region | EPE outside | EPE / best simple | bad-3 / best simple |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, recs in results.items():
        for r in recs:
            part = lambda k: f"{r[k]['epe']:.3f}" if r.get(k) else "-"
            ratio = lambda k: f"{r[k]:.2f}" if r.get(k) is not None else "-"
            print(f"| {100 * r['density']:g} % | {name} | {r['mode']} | {r['all']['epe']:.3f} | "
                  f"{100 * r['all']['bad3']:.2f} % | {part('region')} | {part('outside')} | "
                  f"{ratio('epe_vs_best_simple')} | {ratio('bad3_vs_best_simple')} |")

    full = {(r["density"], r["mode"]): r for r in results["clean"]}
    unguided = {r["density"]: r for r in partial if r["mode"] == "none"}
    print()
    print(f"hints only in {a.region} (clean): covered / uncovered rows")
    print("| density | mode | EPE covered | / same mode, full coverage (covered rows) | EPE uncovered | / unguided (uncovered rows) |")
    print("|---|---|---|---|---|---|")
    for r in partial:
        d = r["density"]
        ref = full[(d, r["mode"])]
        # The full-coverage run scored on the same covered rows (--score-region).
        full_cov = ref["covered"]["epe"]
        cov, unc = r["covered"]["epe"], r["uncovered"]["epe"]
        base_unc = unguided[d]["uncovered"]["epe"]
        print(f"| {100 * d:g} % | {r['mode']} | {cov:.3f} | {cov / full_cov:.2f} | "
              f"{unc:.3f} | {unc / base_unc:.2f} |")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"args": vars(a), "full": results, "partial": partial}, f, indent=1)


if __name__ == "__main__":
    main()
