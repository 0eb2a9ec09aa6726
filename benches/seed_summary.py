#!/usr/bin/env python3
"""The goals of `guidance_table.py` over several hint seeds: one `--json` file per seed in,
per noise and density the mean over the seeds of guided's EPE and bad-3 against the best
simple row (none, paste, complete) of the same seed, with the range of the per-seed ratios;
then the partial-coverage ratios (covered rows against full coverage, uncovered rows against
the unguided network) the same way. At low density one seed's hints can move a ratio by 0.08:
a goal met on one seed is not met until it holds on the mean and says how far the seeds range.
Arithmetic on the measured records, nothing run.

Usage (from the repository root):
  for s in 0 1 2 3; do python3 benches/guidance_table.py --seed $s --json /tmp/s$s.json; done
  python3 benches/seed_summary.py /tmp/s0.json /tmp/s1.json /tmp/s2.json /tmp/s3.json [--json F]
"""
import argparse
import json
import statistics

SIMPLE = ("none", "paste", "complete")


def ratios(rows):
    """Per density: guided's EPE and bad-3 over the best simple row's, from one seed's rows."""
    by = {(r["density"], r["mode"]): r for r in rows}
    out = {}
    for d in sorted({r["density"] for r in rows}):
        simple = [by[(d, m)]["all"] for m in SIMPLE if (d, m) in by]
        g = by[(d, "guided")]["all"]
        out[d] = (g["epe"] / min(s["epe"] for s in simple),
                  g["bad3"] / min(s["bad3"] for s in simple))
    return out


def partial(table):
    """Per density: guided's covered rows over the same rows with full coverage, and its
    uncovered rows over the unguided network's, from one seed's table."""
    full = {r["density"]: r for r in table["full"]["clean"] if r["mode"] == "guided"}
    none = {r["density"]: r for r in table["partial"] if r["mode"] == "none"}
    return {r["density"]: (r["covered"]["epe"] / full[r["density"]]["covered"]["epe"],
                           r["uncovered"]["epe"] / none[r["density"]]["uncovered"]["epe"])
            for r in table["partial"] if r["mode"] == "guided"}


def spread(values):
    return {"mean": statistics.fmean(values), "min": min(values), "max": max(values)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tables", nargs="+", help="guidance_table.py --json files, one per seed")
    ap.add_argument("--json", help="write the summary here")
    a = ap.parse_args()
    tables = []
    for path in a.tables:
        with open(path) as f:
            tables.append(json.load(f))
    seeds = [t["args"]["seed"] for t in tables]
    if len(set(seeds)) != len(seeds):
        ap.error(f"each table must be of another seed (seeds {seeds})")
    # The noise levels every table holds.
    noises = [n for n in tables[0]["full"] if all(n in t["full"] for t in tables)]
    summary = {"seeds": seeds, "full": {}, "partial": {}}
    print(f"seeds {seeds}: mean (min-max) over the seeds of guided / best simple")
    print("| density | noise | EPE / best simple | bad-3 / best simple |")
    print("|---|---|---|---|")
    for noise in noises:
        per_seed = [ratios(t["full"][noise]) for t in tables]
        for d in sorted(per_seed[0]):
            epe = spread([r[d][0] for r in per_seed])
            bad = spread([r[d][1] for r in per_seed])
            summary["full"].setdefault(noise, {})[str(d)] = {"epe": epe, "bad3": bad}
            print(f"| {100 * d:g} % | {noise} | {epe['mean']:.2f} ({epe['min']:.2f}-"
                  f"{epe['max']:.2f}) | {bad['mean']:.2f} ({bad['min']:.2f}-{bad['max']:.2f}) |")
    print()
    region = tables[0]["args"]["region"]
    print(f"hints only in {region} (clean), guided: mean (min-max) over the seeds")
    print("| density | covered / full coverage | uncovered / unguided |")
    print("|---|---|---|")
    per_seed = [partial(t) for t in tables]
    for d in sorted(per_seed[0]):
        cov = spread([p[d][0] for p in per_seed])
        unc = spread([p[d][1] for p in per_seed])
        summary["partial"][str(d)] = {"covered": cov, "uncovered": unc}
        print(f"| {100 * d:g} % | {cov['mean']:.3f} ({cov['min']:.3f}-{cov['max']:.3f}) | "
              f"{unc['mean']:.3f} ({unc['min']:.3f}-{unc['max']:.3f}) |")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(summary, f, indent=1)


if __name__ == "__main__":
    main()
