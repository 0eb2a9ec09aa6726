#!/usr/bin/env python3
"""Reference values of OpenCV's rectification for the tests: writes tests/fixtures/rectify/.

For three made-up rigs at the Motorcycle pair's size (741 x 500): `pinhole` (5 coefficients,
about 1.3 degrees between the cameras), `rational` (8 coefficients) and `fisheye`
(equidistant), this writes the calibration files users have, as the tools write them:

- `stereo.yml`, `stereo.xml`: cv::FileStorage (YAML, XML) of K1 D1 K2 D2 R T and the size;
- `intrinsics.yml` + `extrinsics.yml`: the OpenCV sample's split (M1 D1 M2 D2 / R T);
- `rational.yml`: the 8-coefficient rig;
- `camchain.yaml`, `camchain_equidistant.yaml`: Kalibr (metres, T_cn_cnm1) of the pinhole
  rig (its k3 is 0: radtan's 4 coefficients are the same lens) and of the fisheye rig;
- `left.yaml` + `right.yaml`: ROS camera_info (camera_calibration_parsers' layout) of the
  fisheye rig with the rectification OpenCV's cv::fisheye.stereoRectify gives it;

and `reference.json`: OpenCV's R1 R2 P1 P2 Q of stereoRectify (CALIB_ZERO_DISPARITY) for
alpha -1, 0, 0.5, 1 per rig, and initUndistortRectifyMap (pinhole) / fisheye
initUndistortRectifyMap values at a few pixels, with the OpenCV version.

    python3 -m pip install numpy opencv-python-headless==4.10.0.84
    python3 benches/rectify_opencv.py [OUT_DIR]
"""

import json
import sys
from pathlib import Path

import cv2
import numpy as np

OUT = Path(sys.argv[1] if len(sys.argv) > 1 else Path(__file__).resolve().parents[1] / "tests/fixtures/rectify")
W, H = 741, 500
ALPHAS = [-1.0, 0.0, 0.5, 1.0]
SAMPLES = [(0, 0), (740, 0), (0, 499), (740, 499), (370, 250), (123, 456), (600, 77)]


def rig(dist1, dist2):
    k1 = np.array([[720.0, 0, 372.5], [0, 718.0, 248.0], [0, 0, 1]])
    k2 = np.array([[712.0, 0, 365.0], [0, 714.0, 252.5], [0, 0, 1]])
    r, _ = cv2.Rodrigues(np.array([0.012, -0.018, 0.009]))
    t = np.array([[-193.0], [1.8], [-2.4]])
    return dict(K1=k1, D1=np.array([dist1]), K2=k2, D2=np.array([dist2]), R=r, T=t)


RIGS = {
    # k3 = 0: Kalibr's radtan (4 coefficients) describes the same rig (camchain.yaml).
    "pinhole": rig([-0.11, 0.045, 0.0008, -0.0006, 0.0], [-0.095, 0.03, -0.0005, 0.0007, 0.0]),
    "rational": rig(
        [-0.11, 0.045, 0.0008, -0.0006, -0.004, 0.02, 0.01, -0.002],
        [-0.095, 0.03, -0.0005, 0.0007, 0.0, 0.015, -0.004, 0.001],
    ),
}
FISHEYE = rig([-0.02, 0.006, -0.001, 0.0002], [-0.018, 0.004, -0.0008, 0.0001])


def write_storage(path, entries):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for k, v in entries.items():
        fs.write(k, v)
    fs.release()


def listed(v):
    return "[" + ", ".join(repr(float(x)) for x in np.ravel(v)) + "]"


def kalibr(path, r, model):
    """Kalibr's camchain.yaml layout; metres."""
    t = np.eye(4)
    t[:3, :3] = r["R"]
    t[:3, 3] = r["T"].ravel() / 1000.0
    lines = []
    for i, (k, d) in enumerate([(r["K1"], r["D1"]), (r["K2"], r["D2"])]):
        lines.append(f"cam{i}:")
        if i == 1:
            lines.append("  T_cn_cnm1:")
            lines += [f"  - {listed(row)}" for row in t]
        lines += [
            f"  cam_overlaps: [{1 - i}]",
            "  camera_model: pinhole",
            f"  distortion_coeffs: {listed(d.ravel()[:4])}",
            f"  distortion_model: {model}",
            f"  intrinsics: {listed([k[0, 0], k[1, 1], k[0, 2], k[1, 2]])}",
            f"  resolution: [{W}, {H}]",
            f"  rostopic: /cam{i}/image_raw",
        ]
    path.write_text("\n".join(lines) + "\n")


def camera_info(path, name, k, d, r, p, model):
    """camera_calibration_parsers' YAML layout."""
    def mat(rows, cols, v):
        return f"  rows: {rows}\n  cols: {cols}\n  data: {listed(v)}\n"

    path.write_text(
        f"image_width: {W}\nimage_height: {H}\ncamera_name: {name}\n"
        + "camera_matrix:\n" + mat(3, 3, k)
        + f"distortion_model: {model}\n"
        + "distortion_coefficients:\n" + mat(1, np.size(d), d)
        + "rectification_matrix:\n" + mat(3, 3, r)
        + "projection_matrix:\n" + mat(3, 4, p)
    )


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    p = RIGS["pinhole"]
    write_storage(OUT / "stereo.yml", {**p, "image_width": W, "image_height": H})
    write_storage(OUT / "stereo.xml", {**p, "imageSize": np.array([W, H], dtype=np.int32)})
    write_storage(OUT / "intrinsics.yml", {"M1": p["K1"], "D1": p["D1"], "M2": p["K2"], "D2": p["D2"]})
    write_storage(OUT / "extrinsics.yml", {"R": p["R"], "T": p["T"]})
    write_storage(OUT / "rational.yml", {**RIGS["rational"], "image_width": W, "image_height": H})
    kalibr(OUT / "camchain.yaml", p, "radtan")
    kalibr(OUT / "camchain_equidistant.yaml", FISHEYE, "equidistant")

    ref = {"opencv": cv2.__version__, "size": [W, H], "rigs": {}}
    for name, r in RIGS.items():
        out = {k: np.asarray(v).tolist() for k, v in r.items()}
        out["alphas"] = {}
        for alpha in ALPHAS:
            r1, r2, p1, p2, q, _, _ = cv2.stereoRectify(
                r["K1"], r["D1"], r["K2"], r["D2"], (W, H), r["R"], r["T"],
                flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha)
            maps = {}
            for side, (k, d, rr, pp) in {"left": (r["K1"], r["D1"], r1, p1), "right": (r["K2"], r["D2"], r2, p2)}.items():
                mx, my = cv2.initUndistortRectifyMap(k, d, rr, pp, (W, H), cv2.CV_32FC1)
                maps[side] = [[x, y, float(mx[y, x]), float(my[y, x])] for x, y in SAMPLES]
            out["alphas"][str(alpha)] = dict(R1=r1.tolist(), R2=r2.tolist(), P1=p1.tolist(), P2=p2.tolist(), Q=q.tolist(), maps=maps)
        ref["rigs"][name] = out

    # The fisheye rig: OpenCV's own fisheye rectification, written as ROS camera_info (the
    # rectification solved), and its fisheye maps.
    f = FISHEYE
    r1, r2, p1, p2, q = cv2.fisheye.stereoRectify(
        f["K1"], f["D1"].reshape(4, 1), f["K2"], f["D2"].reshape(4, 1), (W, H), f["R"], f["T"],
        flags=cv2.CALIB_ZERO_DISPARITY, balance=0.0, fov_scale=1.0)
    camera_info(OUT / "left.yaml", "left", f["K1"], f["D1"], r1, p1, "equidistant")
    camera_info(OUT / "right.yaml", "right", f["K2"], f["D2"], r2, p2, "equidistant")
    maps = {}
    for side, (k, d, rr, pp) in {"left": (f["K1"], f["D1"], r1, p1), "right": (f["K2"], f["D2"], r2, p2)}.items():
        mx, my = cv2.fisheye.initUndistortRectifyMap(k, d.reshape(4, 1), rr, pp, (W, H), cv2.CV_32FC1)
        maps[side] = [[x, y, float(mx[y, x]), float(my[y, x])] for x, y in SAMPLES]
    ref["fisheye"] = {k: np.asarray(v).tolist() for k, v in f.items()}
    ref["fisheye"].update(R1=r1.tolist(), R2=r2.tolist(), P1=p1.tolist(), P2=p2.tolist(), maps=maps)
    (OUT / "reference.json").write_text(json.dumps(ref, indent=1) + "\n")
    print(f"wrote {OUT} (OpenCV {cv2.__version__})")


if __name__ == "__main__":
    main()
