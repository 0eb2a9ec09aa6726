#!/usr/bin/env python3
"""The speed goals of the disparity band and Winograd, against the official PyTorch PSMNet on
this CPU: our prediction with 5 % hints and without, before (every level, the direct kernel)
and with the defaults (`--disp-range auto`, `--conv3d auto`), beside PyTorch's eval forward
on the same pixels, alternating within each round.

Per size (a top-left crop of the pair and its ground truth, the pixels bench_torch.py reads
with `--left/--right`; `full` is the whole pair, which PyTorch gets padded to a multiple of
16) and round, in fresh processes, the order reversed every other round:
  - ours guided, defaults:    eval --modes guided --weights guided --hint-density 0.05
  - ours guided, before:      the same with --disp-range full --conv3d direct
  - ours unguided, defaults:  eval --modes none --weights guided (the same network, no hints;
    `auto` without hints searches every level), and before
  - PyTorch: bench_torch.py --mode eval, fp32 (add --torch-precision bf16 on AMX CPUs)
Ours is eval's `seconds` of the row (consistency check, expansion, fields, prior, forward;
no image or weights loading), PyTorch's the timed forward after its warm-up. Prints min and
median seconds, the ratio of medians and of minima to PyTorch, EPE and bad-3 on the crop.

Usage (from the repository root, after `cargo build --release`; the peer venv has Pillow,
which this script needs for the crops):
  V=$(bash ../shared/peer/setup.sh)
  $V/bin/python benches/speed_goals.py --python $V/bin/python --peer ../shared/peer \
      [--size 256x512 --size full] [--rounds 2] [--json out.json]
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile

from PIL import Image

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from band_compare import cpu, load  # noqa: E402
from pfm import crop_pfm  # noqa: E402


def crop_pair(left, right, gt, size, folder):
    """The top-left `size` crop of the pair and its ground truth, as files in `folder`."""
    if size == "full":
        return left, right, gt
    h, w = (int(v) for v in size.split("x"))
    out = []
    for p in (left, right):
        im = Image.open(p).convert("RGB")
        if im.height < h or im.width < w:
            sys.exit(f"{p}: {im.width}x{im.height} is smaller than the crop {w}x{h}")
        q = os.path.join(folder, f"{size}_{os.path.basename(p)}")
        im.crop((0, 0, w, h)).save(q)
        out.append(q)
    q = os.path.join(folder, f"{size}_gt.pfm")
    crop_pfm(gt, q, h, w)
    return out[0], out[1], q


def ours(binary, pair, mode, extra):
    left, right, gt = pair
    cmd = [binary, "eval", "--left", left, "--right", right, "--gt", gt, "--modes", mode,
           "--seed", "0", "--json"] + extra
    v = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
                   .strip().splitlines()[-1])
    if "records" not in v:  # `--modes none` alone prints the plain eval object
        return v["seconds"], v["epe"], v["bad3"]
    r = v["records"][0]
    return r["seconds"], r["all"]["epe"], r["all"]["bad3"]


def torch_eval(python, peer, pair, size, precision, threads):
    left, right, _ = pair
    if size == "full":
        w, h = Image.open(left).size
        size = f"{-(-h // 16) * 16}x{-(-w // 16) * 16}"
    cmd = [python, os.path.join(peer, "bench_torch.py"), "--mode", "eval", "--size", size,
           "--runs", "1", "--threads", str(threads), "--precision", precision,
           "--left", left, "--right", right]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    secs = [json.loads(l)["seconds"] for l in out.splitlines() if '"seconds"' in l]
    return secs[0], size


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--binary", default="target/release/guided-stereo")
    ap.add_argument("--python", required=True, help="python of the PyTorch peer venv")
    ap.add_argument("--peer", required=True, help="folder with bench_torch.py (shared/peer)")
    ap.add_argument("--left", default="data/motorcycle/left.png")
    ap.add_argument("--right", default="data/motorcycle/right.png")
    ap.add_argument("--gt", default="data/motorcycle/disp_gt.pfm")
    ap.add_argument("--size", action="append", help="HxW crop or 'full' (default 256x512, full)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--torch-precision", default="fp32", choices=["fp32", "bf16"])
    ap.add_argument("--precision", default="auto", help="ours: --precision")
    ap.add_argument("--json", help="write the results here")
    a = ap.parse_args()
    os.environ["RAYON_NUM_THREADS"] = os.environ["OMP_NUM_THREADS"] = str(a.threads)
    hints = ["--weights", "guided", "--hint-density", "0.05", "--precision", a.precision]
    settings = {
        "guided 5 %, defaults": ("guided", hints + ["--disp-range", "auto", "--conv3d", "auto"]),
        "guided 5 %, before": ("guided", hints + ["--disp-range", "full", "--conv3d", "direct"]),
        "unguided, defaults": ("none", ["--weights", "guided", "--precision", a.precision,
                                        "--disp-range", "auto", "--conv3d", "auto"]),
        "unguided, before": ("none", ["--weights", "guided", "--precision", a.precision,
                                      "--disp-range", "full", "--conv3d", "direct"]),
    }
    names = list(settings) + ["PyTorch eval"]
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for size in a.size or ["256x512", "full"]:
            pair = crop_pair(a.left, a.right, a.gt, size, tmp)
            rows = {n: {"seconds": [], "load": []} for n in names}
            for i in range(a.rounds):
                for n in (names if i % 2 == 0 else list(reversed(names))):
                    rows[n]["load"].append(load())
                    if n == "PyTorch eval":
                        s, rows[n]["size"] = torch_eval(a.python, a.peer, pair, size,
                                                        a.torch_precision, a.threads)
                    else:
                        mode, extra = settings[n]
                        s, rows[n]["epe"], rows[n]["bad3"] = ours(a.binary, pair, mode, extra)
                    rows[n]["seconds"].append(s)
                print(f"  {size}: round {i + 1}/{a.rounds} done", file=sys.stderr, flush=True)
            t = rows["PyTorch eval"]["seconds"]
            for n in names:
                s = rows[n]["seconds"]
                rows[n].update(min_s=min(s), median_s=statistics.median(s),
                               ratio_min=min(s) / min(t),
                               ratio_median=statistics.median(s) / statistics.median(t))
            results[size] = rows
    print(f"CPU: {cpu()}; {a.threads} threads; ours --precision {a.precision}, PyTorch "
          f"{a.torch_precision}; pair {a.left}; {a.rounds} rounds, alternating")
    print("| size | run | EPE | bad-3 | s (min) | s (median) | / PyTorch (min) | / PyTorch (median) | load |")
    print("|---|---|---|---|---|---|---|---|---|")
    for size, rows in results.items():
        for n, r in rows.items():
            acc = (f"{r['epe']:.4f} | {100 * r['bad3']:.2f} %" if "epe" in r
                   else f"- | - (padded {r['size']})")
            print(f"| {size} | {n} | {acc} | {r['min_s']:.2f} | {r['median_s']:.2f} | "
                  f"{r['ratio_min']:.2f} | {r['ratio_median']:.2f} | {r['load']} |")
    if a.json:
        with open(a.json + ".tmp", "w") as f:
            json.dump({"cpu": cpu(), "threads": a.threads, "rounds": a.rounds,
                       "precision": a.precision, "torch_precision": a.torch_precision,
                       "results": results}, f, indent=1)
        os.replace(a.json + ".tmp", a.json)


if __name__ == "__main__":
    main()
