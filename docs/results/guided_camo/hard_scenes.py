"""Where two checkpoints' unguided errors differ on generated scenes: per scene EPE, bad-3 and the
99th percentile of the error, split by weak texture (7x7 mean |Sobel x| of the grey left image
below 4, as `guidance::reach::texture`: `../denoise_strength/weak_share.py`'s measure), for
predictions written beside each scene's ground truth.

    target/release/examples/write_scenes /tmp/gA 8 0.2 0 0.5 0 8 1 0     # the default set
    for s in 0 1 2 3 4 5 6 7; do for w in guided camo300.safetensors; do
        target/release/guided-stereo infer --left /tmp/gA/s$s/left.png \\
            --right /tmp/gA/s$s/right.png --weights $w --pfm /tmp/gA/s$s/$(basename $w .safetensors).pfm
    done; done
    PYTHONPATH=python target/ci-venv/bin/python docs/results/guided_camo/hard_scenes.py /tmp/gA guided camo300

Needs numpy and the Python package (`guided_stereo`, for its PNG and PFM readers)."""
import sys
from pathlib import Path

import numpy as np

import guided_stereo as gs

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "denoise_strength"))
from weak_share import WEAK_TEXTURE, texture  # noqa: E402


def main():
    root, names = Path(sys.argv[1]), sys.argv[2:]
    print("| scene | weak share | " + " | ".join(
        f"{n} EPE / weak / textured / bad-3 % / p99" for n in names) + " |")
    print("|---|---|" + "---|" * len(names))
    for d in sorted(root.glob("s*")):
        gt = gs.read_disparity(d / "gt.pfm")
        valid = np.isfinite(gt) & (gt > 0)
        weak = texture(gs.read_rgb(d / "left.png").astype(np.float32)) < WEAK_TEXTURE
        cells = []
        for n in names:
            e = np.abs(gs.read_disparity(d / f"{n}.pfm") - gt)
            cells.append(f"{e[valid].mean():.2f} / {e[valid & weak].mean():.2f} / "
                         f"{e[valid & ~weak].mean():.2f} / {100 * (e[valid] > 3).mean():.1f} / "
                         f"{np.percentile(e[valid], 99):.1f}")
        print(f"| {d.name} | {weak[valid].mean():.2f} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
