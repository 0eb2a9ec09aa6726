"""Rectification against OpenCV itself (opencv-python-headless, which CI installs): the same
P1 / P2 / Q and the same rectified images from the OpenCV and the Kalibr file of one rig, the
fisheye model's maps, the network's disparity on our rectified pair against OpenCV's, and
the alignment check before and after.

The raw pair is Motorcycle as the rig's raw cameras would see it, made with OpenCV's own
initInverseRectificationMap (independent of our code). The calibration files are
tests/fixtures/rectify/ (benches/rectify_opencv.py wrote them with OpenCV).
"""

import json
from pathlib import Path

import numpy as np
import pytest

import guided_stereo as gs

cv2 = pytest.importorskip("cv2", reason="OpenCV (pip install opencv-python-headless) is the reference")

ROOT = Path(__file__).resolve().parents[2]
FIX = ROOT / "tests" / "fixtures" / "rectify"
DATA = ROOT / "data" / "motorcycle"
W, H = 741, 500


def rig(path):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    out = {k: fs.getNode(k).mat() for k in ["K1", "D1", "K2", "D2", "R", "T"]}
    fs.release()
    return out


def opencv_rectify(r, alpha):
    return cv2.stereoRectify(r["K1"], r["D1"], r["K2"], r["D2"], (W, H), r["R"], r["T"],
                             flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha)


@pytest.fixture(scope="module")
def raw_pair():
    """Motorcycle through the inverse of OpenCV's rectification of the fixture rig."""
    r = rig(FIX / "stereo.yml")
    r1, r2, p1, p2, *_ = opencv_rectify(r, 0.0)
    out = []
    for name, k, d, rr, pp in [("left", r["K1"], r["D1"], r1, p1), ("right", r["K2"], r["D2"], r2, p2)]:
        img = gs.read_rgb(DATA / f"{name}.png")
        mx, my = cv2.initInverseRectificationMap(k, d, rr, pp, (W, H), cv2.CV_32FC1)
        out.append(cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT))
    return out


def opencv_images(r, rect, raw):
    r1, r2, p1, p2 = rect[:4]
    out = []
    for img, k, d, rr, pp in zip(raw, [r["K1"], r["K2"]], [r["D1"], r["D2"]], [r1, r2], [p1, p2]):
        mx, my = cv2.initUndistortRectifyMap(k, d, rr, pp, (W, H), cv2.CV_32FC1)
        out.append(cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT))
    return out


def close(ours, theirs, rel=1e-6):
    ours, theirs = np.asarray(ours, float), np.asarray(theirs, float)
    bound = rel * np.maximum(np.abs(theirs), 1.0)
    assert np.all(np.abs(ours - theirs) <= bound), (ours, theirs)


@pytest.mark.parametrize("alpha", [0.0, 0.5, 1.0, -1.0])
@pytest.mark.parametrize("files,scale", [(["stereo.yml"], 1.0), (["stereo.xml"], 1.0),
                                          (["intrinsics.yml", "extrinsics.yml"], 1.0),
                                          (["camchain.yaml"], 1000.0)])
def test_the_rectified_pair_and_calibration_are_opencvs(raw_pair, files, scale, alpha):
    r = rig(FIX / "stereo.yml")
    want = opencv_rectify(r, alpha)
    left, right, calib, info = gs.rectify(raw_pair[0], raw_pair[1], [FIX / f for f in files], alpha=alpha)
    assert info["source"] == "stereoRectify" and info["alpha"] == alpha
    close(info["R1"], want[0], 1e-9)
    close(info["R2"], want[1], 1e-9)
    close(info["P1"], want[2])
    p2 = np.asarray(info["P2"])
    p2[0, 3] *= scale  # Kalibr's file is in metres
    close(p2, want[3])
    q = np.asarray(info["Q"])
    q[3] /= scale
    close(q, want[4])
    assert calib.focal == info["P1"][0][0] and calib.doffs == 0.0
    assert abs(calib.baseline * scale - (-want[3][0, 3] / want[3][0, 0])) < 1e-6 * 193
    for ours, theirs in zip([left, right], opencv_images(r, want, raw_pair)):
        d = np.abs(ours.astype(int) - theirs.astype(int))
        assert d.mean() < 1.0, f"mean |ours - OpenCV| = {d.mean():.3f} grey levels"
        # Rounding apart, one grey level: OpenCV weighs in 15-bit fixed point, we in f32.
        assert (d > 1).mean() < 0.01, f"{(d > 1).mean():.4f} of the values differ by > 1"


def ros_field(text, key):
    """The `data: [...]` list of a camera_info field (one line, as the fixture writes it)."""
    block = text[text.index(key + ":"):]
    line = block[block.index("data:") + 5:].splitlines()[0]
    return np.array(json.loads(line))


def test_the_fisheye_model_is_opencvs(raw_pair):
    """ROS camera_info with the equidistant model and OpenCV's fisheye rectification."""
    left, right, _, info = gs.rectify(raw_pair[0], raw_pair[1], [FIX / "left.yaml", FIX / "right.yaml"])
    assert info["source"] == "file"
    for side, ours, img in [("left", left, raw_pair[0]), ("right", right, raw_pair[1])]:
        text = (FIX / f"{side}.yaml").read_text()
        kk = ros_field(text, "camera_matrix").reshape(3, 3)
        d = ros_field(text, "distortion_coefficients")
        rr = ros_field(text, "rectification_matrix").reshape(3, 3)
        k = np.asarray(info["P1" if side == "left" else "P2"])
        mx, my = cv2.fisheye.initUndistortRectifyMap(kk, d.reshape(4, 1), rr, k, (W, H), cv2.CV_32FC1)
        theirs = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        diff = np.abs(ours.astype(int) - theirs.astype(int))
        assert diff.mean() < 1.0 and (diff > 1).mean() < 0.01, diff.mean()


def test_the_disparity_on_our_rectified_pair_is_the_one_on_opencvs(raw_pair):
    r = rig(FIX / "stereo.yml")
    want = opencv_rectify(r, 0.0)
    left, right, _, _ = gs.rectify(raw_pair[0], raw_pair[1], [FIX / "stereo.yml"])
    ol, orr = opencv_images(r, want, raw_pair)
    crop = (slice(120, 376), slice(120, 632))  # 256 x 512, two forwards
    model = gs.StereoModel.kitti2015()
    ours = model.predict(np.ascontiguousarray(left[crop]), np.ascontiguousarray(right[crop]))
    theirs = model.predict(np.ascontiguousarray(ol[crop]), np.ascontiguousarray(orr[crop]))
    d = np.abs(ours - theirs)
    assert np.nanmean(d) < 0.2, f"mean |d_ours - d_OpenCV| = {np.nanmean(d):.3f} px"


def test_the_alignment_check_catches_the_raw_pair_and_passes_the_rectified_one(raw_pair):
    before = gs.check_alignment(raw_pair[0], raw_pair[1])
    assert before["misaligned"] and before["vertical_px"] >= 1.5, before
    left, right, _, _ = gs.rectify(raw_pair[0], raw_pair[1], [FIX / "stereo.yml"])
    after = gs.check_alignment(left, right)
    assert not after["misaligned"] and after["vertical_px"] < 0.5, after
    with pytest.raises(gs.GuidedStereoError, match="641x500"):
        gs.rectify(raw_pair[0][:, :641], raw_pair[1][:, :641], [FIX / "stereo.yml"])
