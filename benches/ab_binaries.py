#!/usr/bin/env python3
"""Two builds of guided-stereo against each other: before / after a change, alternating.

Each round runs `bench` of binary A, then of binary B, in fresh processes (eval forward at
each --size, then one training step at the first size), so that both see the same minutes of
a shared machine. Prints min and median per binary and the ratio B / A (below 1: B faster),
with the load average before each run.

Usage (from the repository root):
  cp target/release/guided-stereo /tmp/before    # build the old commit first
  python3 benches/ab_binaries.py --a /tmp/before --b target/release/guided-stereo \
      [--rounds 3] [--size 256x512] [--no-train] [--json out.json]
"""
import argparse
import json
import os
import statistics
import subprocess


def load():
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def bench(binary, args):
    out = subprocess.run([binary, "bench", "--json", *args], check=True, capture_output=True,
                         text=True).stdout
    return [json.loads(line) for line in out.splitlines() if line.startswith("{")]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--a", required=True, help="the baseline binary (before)")
    ap.add_argument("--b", required=True, help="the binary under test (after)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--runs", type=int, default=3, help="timed forwards per process")
    ap.add_argument("--size", action="append", help="HxW (repeatable; default 256x512)")
    ap.add_argument("--no-train", action="store_true", help="skip the training step")
    ap.add_argument("--json", help="also write every record to this file")
    a = ap.parse_args()
    sizes = a.size or ["256x512"]
    times = {}  # (measure, binary) -> [seconds]
    records = []
    for r in range(a.rounds):
        for name, binary in (("a", a.a), ("b", a.b)):
            before = load()
            size_args = [x for s in sizes for x in ("--size", s)]
            for o in bench(binary, [*size_args, "--runs", str(a.runs)]):
                key = f"eval {o['height']}x{o['width']}"
                times.setdefault((key, name), []).extend(o["runs_s"])
                records.append({"round": r, "binary": name, "measure": key, "load": before,
                                "runs_s": o["runs_s"], "peak_rss_mib": o.get("peak_rss_mib")})
            if not a.no_train:
                before = load()
                for o in bench(binary, ["--no-forward", "--train", "--size", sizes[0], "--runs", "2"]):
                    t = o["result"]
                    key = f"train step {sizes[0]}"
                    times.setdefault((key, name), []).extend(t["runs_s"])
                    records.append({"round": r, "binary": name, "measure": key, "load": before,
                                    "runs_s": t["runs_s"], "peak_rss_mib": t.get("peak_rss_mib")})
    summary = []
    for key in dict.fromkeys(k for k, _ in times):
        ta, tb = times[(key, "a")], times[(key, "b")]
        row = {"measure": key, "a_min": min(ta), "a_median": statistics.median(ta),
               "b_min": min(tb), "b_median": statistics.median(tb),
               "ratio_min": min(tb) / min(ta),
               "ratio_median": statistics.median(tb) / statistics.median(ta)}
        summary.append(row)
        print(f"{key:<22} A min {row['a_min']:.3f} median {row['a_median']:.3f} s | "
              f"B min {row['b_min']:.3f} median {row['b_median']:.3f} s | "
              f"B/A min {row['ratio_min']:.3f} median {row['ratio_median']:.3f}")
    print(f"rounds {a.rounds}, load now {load()}, A = {a.a}, B = {a.b}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"a": a.a, "b": a.b, "rounds": a.rounds, "summary": summary,
                       "records": records}, f, indent=1)


if __name__ == "__main__":
    main()
