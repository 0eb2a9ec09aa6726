#!/usr/bin/env python3
"""guided-stereo (burn) against the official PyTorch PSMNet on this CPU, side by side.

Runs each measurement alternately (ours, PyTorch, ours, PyTorch, ...) in fresh processes with
the same sizes, inputs, thread count and max_disp, then prints min and median of both and their
ratio (burn / PyTorch: below 1 means burn is faster), the load average, and the figures of
issue 5: the forward's share of the CPU's fp32 GEMM peak, how the cost grows with H*W*D, the
guided forward's overhead and the sparsity-expansion time.

Usage (from the repository root, after `cargo build --release`):
  VENV=$(bash ../shared/peer/setup.sh)
  python3 benches/compare_torch.py --python $VENV/bin/python --peer ../shared/peer [--rounds 3]
      [--threads 2] [--quick] [--json out.json] [--avx2-binary PATH] [--bf16 auto|on|off]

--bf16: rows against PyTorch's bf16 autocast, its fastest CPU setting; by default only on CPUs
with AMX or AVX512-BF16, elsewhere skipped with the reason. Ours runs `--precision bf16` in
those rows (AMX kernels, or AVX512-BF16 ones on CPUs without AMX). On CPUs with both, one more
pair of rows forces the AVX512-BF16 path on both sides (GUIDED_STEREO_ISA=avx512bf16 against
ONEDNN_MAX_CPU_ISA=AVX512_CORE_BF16, eval 256x512), ours in bf16 and in `--precision auto`:
what a CPU without AMX would run.

--avx2-binary: an AVX2-only build of ours, made by removing "x86-v4" from burn's features in a
copy of Cargo.toml (`CARGO_TARGET_DIR=/tmp/tv3 cargo build --release`).

The PyTorch side is the CPU-patched official code in the team's shared folder (not part of this
repository). Timings on shared machines are noisy: read min and median, and the load.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def load():
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def run_json(cmd, env):
    """Runs cmd, returns the JSON objects it printed on stdout (one per line)."""
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    objs = []
    for line in out.splitlines():
        line = line.strip()
        if line.startswith("{"):
            objs.append(json.loads(line))
    return objs


def ours_eval(binary, env, size, max_disp, runs, precision="fp32"):
    objs = run_json([binary, "bench", "--size", size, "--max-disp", str(max_disp), "--runs", str(runs),
                     "--precision", precision, "--json"], env)
    r = next(o for o in objs if o.get("mode") == "eval-forward")
    return r["runs_s"], r.get("peak_rss_mib"), r


def ours_train(binary, env, size, max_disp, runs, precision="fp32"):
    objs = run_json([binary, "bench", "--no-forward", "--train", "--size", size, "--max-disp",
                     str(max_disp), "--runs", str(runs), "--precision", precision, "--json"], env)
    r = next(o for o in objs if o.get("mode") == "train-step")["result"]
    return r["runs_s"], r.get("peak_rss_mib"), r


def torch_run(python, peer, env, mode, size, max_disp, runs, threads, precision="fp32"):
    objs = run_json([python, os.path.join(peer, "bench_torch.py"), "--mode", mode, "--size", size,
                     "--max-disp", str(max_disp), "--runs", str(runs), "--threads", str(threads),
                     "--precision", precision], env)
    times = [o["seconds"] for o in objs if "seconds" in o]
    summary = next(o for o in objs if o.get("summary"))
    return times, summary["peak_rss_gib"] * 1024, summary


def cpu_flags():
    """The CPU's feature flags from /proc/cpuinfo (empty where there is none)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def bf16_hardware(flags):
    """The bf16 instruction sets this CPU has (oneDNN's bf16 kernels need one of them)."""
    return [f for f in ("amx_bf16", "avx512_bf16") if f in flags]


def alternate(name, ours, theirs, rounds):
    """Runs ours() and theirs() alternately `rounds` times; each returns (seconds list, rss MiB)."""
    rec = {"name": name, "ours_s": [], "torch_s": [], "ours_rss_mib": 0.0, "torch_rss_mib": 0.0,
           "load": []}
    for i in range(rounds):
        # Alternate which goes first, so neither always runs on a machine warmed by the other.
        order = [("ours", ours), ("torch", theirs)] if i % 2 == 0 else [("torch", theirs), ("ours", ours)]
        for who, fn in order:
            rec["load"].append(load())
            t, rss, _ = fn()
            rec[f"{who}_s"] += t
            rec[f"{who}_rss_mib"] = max(rec[f"{who}_rss_mib"], rss or 0.0)
        print(f"  {name}: round {i + 1}/{rounds} done", file=sys.stderr, flush=True)
    for who in ("ours", "torch"):
        xs = rec[f"{who}_s"]
        rec[f"{who}_min_s"], rec[f"{who}_median_s"] = min(xs), statistics.median(xs)
    rec["ratio_min"] = rec["ours_min_s"] / rec["torch_min_s"]
    rec["ratio_median"] = rec["ours_median_s"] / rec["torch_median_s"]
    return rec


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--python", required=True, help="python of the PyTorch peer venv")
    ap.add_argument("--peer", required=True, help="folder with bench_torch.py (shared/peer)")
    ap.add_argument("--binary", default=os.path.join(ROOT, "target", "release", "guided-stereo"))
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="256x512 only (eval and train), 2 rounds")
    ap.add_argument("--json", help="also write all records to this file")
    ap.add_argument("--avx2-binary", help="also compare on AVX2 only: this guided-stereo binary, "
                    "built without burn's x86-v4 feature (gemm and burn-flex then have no AVX-512 "
                    "code) and run with GUIDED_STEREO_ISA=avx2, against PyTorch with "
                    "ONEDNN_MAX_CPU_ISA=AVX2 (eval 256x512)")
    ap.add_argument("--bf16", choices=["auto", "on", "off"], default="auto",
                    help="rows against PyTorch's bf16 autocast (its fastest CPU setting; ours runs "
                    "bf16 in them): auto = only on CPUs with AMX or AVX512-BF16 (elsewhere "
                    "oneDNN has no bf16 kernels: one forward took over 600 s on an AVX2-only Zen 2)")
    a = ap.parse_args()
    rounds = 2 if a.quick else a.rounds
    flags = cpu_flags()
    bf16_isa = bf16_hardware(flags)
    run_bf16 = a.bf16 == "on" or (a.bf16 == "auto" and bool(bf16_isa))

    env = dict(os.environ)
    env["RAYON_NUM_THREADS"] = str(a.threads)
    env["OMP_NUM_THREADS"] = str(a.threads)
    env["MKL_NUM_THREADS"] = str(a.threads)
    b, py, peer, th = a.binary, a.python, a.peer, a.threads

    started = time.time()
    records = []
    evals = [("256x512", 192)] if a.quick else [("256x512", 192), ("256x512", 96), ("384x1248", 192)]
    for size, d in evals:
        rec = alternate(f"eval {size} D={d}",
                        lambda: ours_eval(b, env, size, d, 1),
                        lambda: torch_run(py, peer, env, "eval", size, d, 1, th), rounds)
        rec.update(kind="eval", size=size, max_disp=d)
        records.append(rec)
    if a.avx2_binary:
        ours_env = dict(env, GUIDED_STEREO_ISA="avx2")
        torch_env = dict(env, ONEDNN_MAX_CPU_ISA="AVX2")
        rec = alternate("eval 256x512 D=192 AVX2",
                        lambda: ours_eval(a.avx2_binary, ours_env, "256x512", 192, 1),
                        lambda: torch_run(py, peer, torch_env, "eval", "256x512", 192, 1, th), rounds)
        rec.update(kind="eval-avx2", size="256x512", max_disp=192)
        records.append(rec)
    rec = alternate("train step 256x512 D=192",
                    lambda: ours_train(b, env, "256x512", 192, 1),
                    lambda: torch_run(py, peer, env, "train", "256x512", 192, 1, th), rounds)
    rec.update(kind="train", size="256x512", max_disp=192)
    records.append(rec)
    skipped = []
    if run_bf16:
        bf16_evals = evals if not a.quick else [("256x512", 192)]
        ours_precision = "bf16"
        for size, d in bf16_evals:
            rec = alternate(f"eval {size} D={d} {ours_precision} vs bf16",
                            lambda: ours_eval(b, env, size, d, 1, ours_precision),
                            lambda: torch_run(py, peer, env, "eval", size, d, 1, th, "bf16"), rounds)
            rec.update(kind="eval-vs-bf16", size=size, max_disp=d, ours_precision=ours_precision)
            records.append(rec)
        rec = alternate(f"train 256x512 {ours_precision} vs bf16",
                        lambda: ours_train(b, env, "256x512", 192, 1, ours_precision),
                        lambda: torch_run(py, peer, env, "train", "256x512", 192, 1, th, "bf16"),
                        rounds)
        rec.update(kind="train-vs-bf16", size="256x512", max_disp=192, ours_precision=ours_precision)
        records.append(rec)
        if "amx_bf16" in flags and "avx512_bf16" in flags:
            ours_env = dict(env, GUIDED_STEREO_ISA="avx512bf16")
            torch_env = dict(env, ONEDNN_MAX_CPU_ISA="AVX512_CORE_BF16")
            rec = alternate("eval 256x512 bf16 AVX512-BF16",
                            lambda: ours_eval(b, ours_env, "256x512", 192, 1, "bf16"),
                            lambda: torch_run(py, peer, torch_env, "eval", "256x512", 192, 1, th, "bf16"),
                            rounds)
            rec.update(kind="eval-vs-bf16-avx512bf16", size="256x512", max_disp=192, ours_precision="bf16")
            records.append(rec)
            # What `--precision auto` runs there (fp32: our AVX512-BF16 kernels measured slower).
            rec = alternate("eval 256x512 auto AVX512-BF16",
                            lambda: ours_eval(b, ours_env, "256x512", 192, 1, "auto"),
                            lambda: torch_run(py, peer, torch_env, "eval", "256x512", 192, 1, th, "bf16"),
                            rounds)
            rec.update(kind="eval-auto-vs-bf16-avx512bf16", size="256x512", max_disp=192,
                       ours_precision="auto")
            records.append(rec)
    else:
        why = ("--bf16 off" if a.bf16 == "off" else
               "this CPU has neither amx_bf16 nor avx512_bf16, so PyTorch's bf16 autocast has no "
               "bf16 kernels here (one forward took over 600 s on an AVX2-only Zen 2); fp32 is "
               "PyTorch's fastest setting on this CPU")
        skipped.append({"kind": "vs-bf16", "skipped": why})

    gemm = next(o for o in run_json([b, "bench", "--no-forward", "--gemm", "2048", "--json"], env)
                if o.get("mode") == "gemm")["result"]
    extras = {"gemm": gemm}
    if not a.quick:
        objs = run_json([b, "bench", "--no-forward", "--expansion", "--guided", "fs", "--runs", "5",
                         "--json"], env)
        for o in objs:
            if o.get("mode") in ("expansion", "guided-vs-unguided"):
                extras[o["mode"]] = o["result"]

    gflop = {("256x512", 192): 369.39, ("384x1248", 192): 1350.59}
    print(f"\nguided-stereo (burn-flex) vs PyTorch {records[0].get('torch', '')}CPU, {th} threads, "
          f"alternating, {rounds} rounds, {time.time() - started:.0f} s in all")
    print(f"{'measurement':<34} {'burn min/median s':>19} {'torch min/median s':>19} "
          f"{'ratio min/median':>17} {'RSS burn/torch MiB':>19} {'load':>10}")
    for r in records:
        loads = [x for x in r["load"] if x is not None]
        print(f"{r['name']:<34} {r['ours_min_s']:>8.2f} / {r['ours_median_s']:<8.2f} "
              f"{r['torch_min_s']:>8.2f} / {r['torch_median_s']:<8.2f} "
              f"{r['ratio_min']:>7.2f} / {r['ratio_median']:<7.2f} "
              f"{r['ours_rss_mib']:>8.0f} / {r['torch_rss_mib']:<8.0f} "
              f"{min(loads) if loads else float('nan'):>4.1f}-{max(loads) if loads else float('nan'):<4.1f}")
    isa = "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else "neither AVX2 nor AVX-512"
    print(f"CPU: {isa}; bf16 hardware: {', '.join(bf16_isa) or 'none'}"
          + (" (the rows above are this CPU's AVX2 rows: ours runs its AVX2 kernels, oneDNN its AVX2 ones)"
             if isa == "AVX2" else ""))
    for sk in skipped:
        print(f"rows against PyTorch bf16 autocast skipped: {sk['skipped']}")
    peak = gemm["gflops_at_min"]
    print(f"\nfp32 GEMM 2048 (this CPU's practical peak, {gemm['threads']} threads): "
          f"{gemm['gflops_at_min']:.1f} GFLOP/s (min time), {gemm['gflops_at_median']:.1f} (median)")
    for r in records:
        g = gflop.get((r["size"], r["max_disp"]))
        if r["kind"] == "eval" and g:
            print(f"{r['name']}: burn {g / r['ours_min_s']:.1f} GFLOP/s = {100 * g / r['ours_min_s'] / peak:.0f} % "
                  f"of peak; PyTorch {g / r['torch_min_s']:.1f} GFLOP/s = {100 * g / r['torch_min_s'] / peak:.0f} %")
    by = {(r["size"], r["max_disp"]): r for r in records if r["kind"] == "eval"}
    if ("384x1248", 192) in by and ("256x512", 192) in by and ("256x512", 96) in by:
        work = (384 * 1248) / (256 * 512)
        for who in ("ours", "torch"):
            big = by[("384x1248", 192)][f"{who}_min_s"] / by[("256x512", 192)][f"{who}_min_s"]
            half = by[("256x512", 192)][f"{who}_min_s"] / by[("256x512", 96)][f"{who}_min_s"]
            print(f"scaling ({'burn' if who == 'ours' else 'PyTorch'}): 256x512 -> 384x1248 time x{big:.2f} "
                  f"for H*W x{work:.2f}; max_disp 96 -> 192 time x{half:.2f} for D x2")
    if "guided-vs-unguided" in extras:
        g = extras["guided-vs-unguided"]
        print(f"guided (f^s) forward / unguided, Motorcycle: {g['ratio_min']:.3f} (min), "
              f"{g['ratio_median']:.3f} (median); the guidance work alone (fields, weights, product) "
              f"{1e3 * min(g['guidance_s']):.1f} ms = {100 * g['work_ratio_min']:.2f} % of the unguided forward")
    if "expansion" in extras:
        e = extras["expansion"]
        print(f"sparsity expansion at {e['width']}x{e['height']}, {e['hints']} hints: "
              f"{e['min_ms']:.1f} ms (min), {e['median_ms']:.1f} ms (median)")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"records": records, "extras": extras, "threads": th, "rounds": rounds,
                       "cpu": {"isa": isa, "bf16": bf16_isa}, "skipped": skipped}, f, indent=1)


if __name__ == "__main__":
    main()
