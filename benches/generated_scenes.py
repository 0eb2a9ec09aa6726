#!/usr/bin/env python3
"""An `eval` option on generated scenes: the guided checkpoint's `eval` with and without the
flags of `--guidance` (residual propagation `--residual-sigma 20`, the default; the median
filter `--median on`; `--pin on` over `--base='--pin off'`), or of two checkpoints
(`--weights-on`) or two binaries (`--binary-on`, a code change), mean EPE and bad-3 over the scenes that `examples/write_scenes.rs`
writes (seeds 90000.., never used for training), per hint density, noise and mode. The
generated scenes are where such settings are chosen; Motorcycle is checked with
`benches/guidance_table.py --guidance='...'`.

Usage (from the repository root, after `cargo build --release --examples`):
  python3 benches/generated_scenes.py [--scenes 8] [--densities 0.005,0.01,0.02,0.05,0.1]
      [--guidance='--residual-sigma 20'] [--base='FLAGS OF BOTH'] [--modes guided]
      [--weights guided] [--weights-on FILE] [--thin 0.4] [--weak 0] [--curve 0.002] [--layers 30]
      [--contrast 0.5] [--camouflage 0.4]
      [--noises clean] [--json out.json]

With `--base='--hint-region rows:0.4:1'` (hints only in part of the image) the table adds the
EPE of the covered and the uncovered rows, each variant's.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from noise_levels import add_noises_argument, chosen_noises  # noqa: E402


def variant_means(records, noise, density, mode, keys):
    """Per variant (`off`, `on`): the mean over the scenes of each of `keys` in one row of
    the table (noise, density, mode). `benches/generated_ratios.py` reads the records so."""
    means = {}
    for v in ("off", "on"):
        rs = [r for r in records if r["noise"] == noise and r["variant"] == v
              and r["density"] == density and r["mode"] == mode]
        means[v] = [sum(r[k] for r in rs) / len(rs) for k in keys]
    return means


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--binary", default="target/release/guided-stereo")
    ap.add_argument("--writer", default="target/release/examples/write_scenes")
    ap.add_argument("--scenes", type=int, default=8)
    ap.add_argument("--densities", default="0.005,0.01,0.02,0.05,0.1")
    ap.add_argument("--guidance", default="--residual-sigma 20")
    ap.add_argument("--base", default="", help="eval flags of both variants")
    ap.add_argument("--weights", default="guided", help="eval --weights")
    ap.add_argument("--weights-on", help="eval --weights of the 'on' variant (default: --weights)")
    ap.add_argument("--binary-on",
                    help="guided-stereo binary of the 'on' variant (default: --binary): a code "
                         "change against a copy of the binary before it")
    ap.add_argument("--modes", default="guided",
                    help="eval modes, comma-separated (e.g. none,paste,guided)")
    ap.add_argument("--thin", type=float, default=0.0,
                    help="share of layers drawn as thin bars and wheels (write_scenes THIN)")
    ap.add_argument("--weak", type=float, default=0.5,
                    help="share of weakly textured surfaces (write_scenes WEAK)")
    ap.add_argument("--curve", type=float, default=0.0,
                    help="largest curvature of a layer, px per px² (write_scenes CURVE)")
    ap.add_argument("--layers", type=int, default=8,
                    help="foreground layers per scene (write_scenes LAYERS)")
    ap.add_argument("--contrast", type=float, default=1.0,
                    help="contrast of the rich textures (write_scenes CONTRAST)")
    ap.add_argument("--camouflage", type=float, default=0.0,
                    help="share of layers in the background's texture (write_scenes CAMOUFLAGE)")
    add_noises_argument(ap)
    ap.add_argument("--json", help="write every record here")
    a = ap.parse_args()
    noises = chosen_noises(ap, a.noises)
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([a.writer, tmp, str(a.scenes), "0.2", str(a.thin), str(a.weak),
                        str(a.curve), str(a.layers), str(a.contrast), str(a.camouflage)],
                       check=True,
                       capture_output=True)
        for name, sigma, outliers in noises:
            for variant, flags, weights, binary in [
                    ("off", [], a.weights, a.binary),
                    ("on", a.guidance.split(), a.weights_on or a.weights, a.binary_on or a.binary)]:
                for s in range(a.scenes):
                    d = os.path.join(tmp, f"s{s}")
                    cmd = [binary, "eval", "--left", f"{d}/left.png", "--right",
                           f"{d}/right.png", "--gt", f"{d}/gt.pfm", "--weights", weights,
                           "--modes", a.modes, "--densities", a.densities,
                           "--hint-noise", str(sigma), "--hint-outliers", str(outliers),
                           "--seed", str(s), "--plot", "/dev/null", "--json"] + a.base.split() + flags
                    print("$ " + " ".join(cmd), file=sys.stderr)
                    res = json.loads(subprocess.run(cmd, check=True, capture_output=True,
                                                    text=True).stdout)
                    for r in res["records"]:
                        out.append({"noise": name, "variant": variant, "scene": s,
                                    "mode": r["mode"],
                                    "density": r["density"], "epe": r["all"]["epe"],
                                    "bad3": r["all"]["bad3"],
                                    "covered": (r.get("covered") or {}).get("epe"),
                                    "uncovered": (r.get("uncovered") or {}).get("epe"),
                                    "noise_px": (r.get("checked") or {}).get("noise_px"),
                                    "check": r.get("check_vs_truth")})
    curve = (f", curve {a.curve:g}" if a.curve else "") + (
        f", {a.layers} layers" if a.layers != 8 else "") + (
        f", contrast {a.contrast:g}" if a.contrast != 1 else "") + (
        f", camouflage {a.camouflage:g}" if a.camouflage else "")
    print(f"{a.scenes} generated scenes (seeds 90000.., slant 0.2, thin {a.thin:g}, "
          f"weak texture {a.weak:g}{curve}), "
          f"weights {a.weights}; both: {a.base!r}; "
          f"on: {a.guidance!r}, weights {a.weights_on or a.weights}"
          + (f", binary {a.binary_on}" if a.binary_on else ""))
    modes = list(dict.fromkeys(r["mode"] for r in out))
    parts = all(r["covered"] is not None and r["uncovered"] is not None for r in out)
    head = "| density | noise | mode | EPE off | EPE on | on / off | bad-3 off | bad-3 on |"
    rule = "|---|---|---|---|---|---|---|---|"
    if parts:
        head += " covered off | covered on | uncovered off | uncovered on |"
        rule += "---|---|---|---|"
    print(head)
    print(rule)
    for name, _, _ in noises:
        for p in sorted({r["density"] for r in out}):
            for mode in modes:
                m = variant_means(out, name, p, mode,
                                  ["epe", "bad3", "covered", "uncovered"] if parts
                                  else ["epe", "bad3"])
                line = (f"| {100 * p:g} % | {name} | {mode} | {m['off'][0]:.3f} | "
                        f"{m['on'][0]:.3f} | {m['on'][0] / m['off'][0]:.2f} | "
                        f"{100 * m['off'][1]:.2f} % | {100 * m['on'][1]:.2f} % |")
                if parts:
                    line += (f" {m['off'][2]:.3f} | {m['on'][2]:.3f} | {m['off'][3]:.3f} |"
                             f" {m['on'][3]:.3f} |")
                print(line)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
