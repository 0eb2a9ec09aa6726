"""The Python package against the command line on a crop of the bundled pair: the same disparity,
confidence and point cloud; errors as exceptions with the library's message; the GIL
released during inference.

The command line is `target/release/guided-stereo` (or $GUIDED_STEREO_BIN): build it first
with `cargo build --release`.
"""

import json
import os
import struct
import subprocess
import sys
import threading
import time
import zlib
from pathlib import Path

import numpy as np
import pytest

import guided_stereo as gs

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT / "data" / "motorcycle"
BIN = Path(os.environ.get("GUIDED_STEREO_BIN", ROOT / "target" / "release" / "guided-stereo"))


def cli(*args):
    assert BIN.is_file(), f"{BIN}: build the command line first (cargo build --release)"
    out = subprocess.run([str(BIN), *map(str, args)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return out.stdout


def read_pfm(path):
    """A little-endian grey PFM as the CLI writes it (rows bottom to top)."""
    data = Path(path).read_bytes()
    magic, size, scale, rest = data.split(b"\n", 3)
    assert magic == b"Pf" and float(scale) < 0
    w, h = map(int, size.split())
    return np.frombuffer(rest[: 4 * w * h], dtype="<f4").reshape(h, w)[::-1]


def write_pfm(path, values):
    h, w = values.shape
    body = np.ascontiguousarray(values[::-1], dtype="<f4").tobytes()
    Path(path).write_bytes(f"Pf\n{w} {h}\n-1.0\n".encode() + body)


def write_png(path, rgb):
    """An 8-bit RGB PNG (no filter), so that the command line reads the same crop."""
    h, w, _ = rgb.shape
    rows = b"".join(b"\x00" + np.ascontiguousarray(rgb[y]).tobytes() for y in range(h))

    def chunk(kind, body):
        return (struct.pack(">I", len(body)) + kind + body
                + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF))

    Path(path).write_bytes(b"\x89PNG\r\n\x1a\n"
                           + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
                           + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))


# A 256x320 crop of the pair: the package against the command line on it (each forward of the
# whole pair costs half a minute on a 2-core CI machine).
CROP = (slice(100, 356), slice(200, 520))


@pytest.fixture(scope="module")
def crop_files(tmp_path_factory, pair):
    d = tmp_path_factory.mktemp("crop")
    left, right = pair
    write_png(d / "l.png", left[CROP])
    write_png(d / "r.png", right[CROP])
    return d / "l.png", d / "r.png"


def crop_and_hints(pair, seed, density=0.02):
    """The crop of the pair (contiguous), its ground truth, and hints at `density` of its
    valid pixels drawn with `seed`."""
    left, right = pair
    l, r = np.ascontiguousarray(left[CROP]), np.ascontiguousarray(right[CROP])
    gt = gs.read_disparity(DATA / "disp_gt.png")[CROP]
    rng = np.random.default_rng(seed)
    hints = np.where((rng.random(gt.shape) < density) & np.isfinite(gt), gt, 0).astype(np.float32)
    return l, r, gt, hints


def read_ply(path):
    """The CLI's binary PLY: x y z float, red green blue uchar, confidence float."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode()
    assert "property float confidence" in header
    n = int(header.split("element vertex ")[1].split()[0])
    dt = np.dtype([("xyz", "<f4", 3), ("rgb", "u1", 3), ("confidence", "<f4")])
    return np.frombuffer(data[end:], dtype=dt, count=n)


@pytest.fixture(scope="module")
def pair():
    return gs.read_rgb(DATA / "left.png"), gs.read_rgb(DATA / "right.png")


@pytest.fixture(scope="module")
def kitti():
    return gs.StereoModel.kitti2015()


def test_disparity_confidence_and_points_equal_the_command_line(tmp_path, pair, kitti,
                                                              crop_files):
    left, right = pair
    assert left.shape == (500, 741, 3) and left.dtype == np.uint8
    assert (gs.read_rgb(crop_files[0]) == left[CROP]).all(), "the crop's PNG reads back"
    left, right = left[CROP], right[CROP]
    pfm, conf, ply = tmp_path / "d.pfm", tmp_path / "c.pfm", tmp_path / "p.ply"
    calib = DATA / "calib.json"
    cli("infer", "--left", crop_files[0], "--right", crop_files[1], "--pfm", pfm,
        "--confidence", conf, "--ply", ply, "--calib", calib)
    disparity, confidence = kitti.predict_with_confidence(left, right)
    assert disparity.shape == (256, 320) and disparity.dtype == np.float32
    np.testing.assert_array_equal(disparity, read_pfm(pfm))
    np.testing.assert_array_equal(confidence, read_pfm(conf))
    assert confidence.min() >= 0 and confidence.max() <= 1
    # predict gives the same disparity without the confidence.
    np.testing.assert_array_equal(kitti.predict(left, right), disparity)
    # The point cloud, from the same disparity and calibration.
    xyz, rgb, c = gs.point_cloud(disparity, left, gs.Calibration.read(calib), confidence)
    points = read_ply(ply)
    assert len(points) == len(xyz) > 50_000
    np.testing.assert_array_equal(points["xyz"], xyz)
    np.testing.assert_array_equal(points["rgb"], rgb)
    np.testing.assert_array_equal(points["confidence"], c)
    # The scores, against numpy's own (the whole pair's 1.7993 is the demo's test).
    gt = gs.read_disparity(DATA / "disp_gt.png")[CROP]
    m = gs.metrics(disparity, gt)
    valid = np.isfinite(gt) & (gt > 0)
    assert m["valid_px"] == valid.sum() > 50_000
    assert abs(m["epe"] - np.abs(disparity - gt)[valid].mean()) < 1e-5
    assert abs(m["bad3"] - (np.abs(disparity - gt)[valid] > 3).mean()) < 1e-6
    s = gs.sparsification_curve(disparity, confidence, gt)
    assert len(s["kept"]) == 20 and s["oracle_auc"] < s["auc"] < m["epe"]


def test_guided_prediction_with_hints_equals_the_command_line(tmp_path, pair, crop_files):
    left, right = pair[0][CROP], pair[1][CROP]
    gt = gs.read_disparity(DATA / "disp_gt.png")[CROP]
    rng = np.random.default_rng(0)
    hints = np.where((rng.random(gt.shape) < 0.05) & np.isfinite(gt), gt, 0).astype(np.float32)
    write_pfm(tmp_path / "hints.pfm", hints)
    pfm = tmp_path / "g.pfm"
    out = cli("infer", "--left", crop_files[0], "--right", crop_files[1], "--weights",
              "guided", "--hints", tmp_path / "hints.pfm", "--pfm", pfm, "--json")
    band = json.loads(out)["band"]
    guided = gs.StereoModel.guided()
    assert guided.trained_guidance()["prior_logit"] > 0
    # NaN is no hint, as 0 is.
    with_nan = np.where(hints > 0, hints, np.nan).astype(np.float32)
    disparity = guided.predict(left, right, hints=with_nan)
    np.testing.assert_array_equal(disparity, read_pfm(pfm))
    unguided = guided.predict(left, right)
    assert gs.metrics(disparity, gt)["epe"] < 0.6 * gs.metrics(unguided, gt)["epe"]
    # The band: the command line's default (`auto`, from the hints, here 0:128) is Python's
    # too; `full` searches every level, `MIN:MAX` a range; a bad one is refused with the
    # library's message.
    assert band["source"] == "hints" and (band["min"], band["max"]) == (0, 128), band
    full = guided.predict(left, right, hints=hints, disp_range="full")
    assert 0 < np.abs(full - disparity).mean() < 0.2
    assert abs(gs.metrics(full, gt)["epe"] - gs.metrics(disparity, gt)["epe"]) < 0.05
    with pytest.raises(gs.GuidedStereoError, match="70:16"):
        guided.predict(left, right, disp_range="70:16")


def test_bad_input_raises_with_the_library_message(pair, kitti, tmp_path):
    left, right = pair
    with pytest.raises(gs.GuidedStereoError, match="stereo pair.*741x500.*740x500"):
        kitti.predict(left, right[:, :740])
    with pytest.raises(gs.GuidedStereoError, match=r"H x W x 3.*\(500, 741, 4\)"):
        kitti.predict(np.zeros((500, 741, 4), np.uint8), right)
    with pytest.raises(TypeError):
        kitti.predict(left.astype(np.float32), right)
    with pytest.raises(gs.GuidedStereoError, match="hints"):
        kitti.predict(left, right, hints=np.zeros((10, 10), np.float32))
    with pytest.raises(gs.GuidedStereoError, match="expected none, gsm, expand, f or fs"):
        kitti.predict(left, right, hints=np.zeros((500, 741), np.float32), guidance="sideways")
    bad = np.zeros((500, 741), np.float32)
    bad[3, 7] = -5
    with pytest.raises(gs.GuidedStereoError, match=r"\(7, 3\)"):
        kitti.predict(left, right, hints=bad)
    with pytest.raises(gs.GuidedStereoError, match="too small"):
        kitti.predict(left[:64, :64], right[:64, :64])
    with pytest.raises(OSError, match="missing.safetensors"):
        gs.StereoModel.load(tmp_path / "missing.safetensors")
    with pytest.raises(gs.GuidedStereoError, match="baseline"):
        gs.Calibration(focal=100.0, baseline=0.0, cx=1.0, cy=1.0)
    (tmp_path / "calib.txt").write_text("nothing here\n")
    with pytest.raises(gs.GuidedStereoError, match="calib.txt.*not a calibration"):
        gs.Calibration.read(tmp_path / "calib.txt")


def test_the_gil_is_released_while_the_network_runs(pair, kitti):
    left, right = pair
    # A crop as numpy views (not contiguous): the strides are honoured.
    view_l, view_r = left[150:406, 300:556], right[150:406, 300:556]
    assert not view_l.flags["C_CONTIGUOUS"]
    # A ticker thread that gives the GIL up after every tick (sleep(0) releases it), and a
    # switch interval so long that the interpreter never takes the GIL from the main thread:
    # the ticker can then tick during predict only if predict itself releases the GIL. Held,
    # the count cannot move (at most the one tick in flight), however fast or busy the
    # machine is; released, it moves for as long as the forward runs.
    ticks, stop = [0], threading.Event()

    def tick():
        while not stop.is_set():
            ticks[0] += 1
            time.sleep(0)

    interval = sys.getswitchinterval()
    ticker = threading.Thread(target=tick)
    try:
        sys.setswitchinterval(1000.0)
        ticker.start()
        before = ticks[0]
        d = kitti.predict(view_l, view_r)
        during = ticks[0] - before
    finally:
        stop.set()
        sys.setswitchinterval(interval)
        ticker.join()
    assert during > 1, during
    contiguous = kitti.predict(np.ascontiguousarray(view_l), np.ascontiguousarray(view_r))
    np.testing.assert_array_equal(d, contiguous)


def test_precision_is_process_wide_and_bf16_stays_near_fp32(pair, kitti):
    left, right = pair
    crop_l = np.ascontiguousarray(left[150:406, 300:556])
    crop_r = np.ascontiguousarray(right[150:406, 300:556])
    assert gs.precision() == "fp32"
    with pytest.raises(gs.GuidedStereoError, match="expected fp32, bf16 or auto"):
        gs.set_precision("fp16")
    isa = gs.instruction_set()
    assert isa in ("amx", "avx512bf16", "avx512", "avx2", "portable")
    try:
        fp32 = kitti.predict(crop_l, crop_r)
        if isa in ("amx", "avx512bf16"):
            assert gs.set_precision("bf16") == "bf16" and gs.precision() == "bf16"
            bf16 = kitti.predict(crop_l, crop_r)
            diff = float(np.abs(bf16 - fp32).mean())
            assert 0 < diff <= 0.05, diff
        else:
            with pytest.raises(gs.GuidedStereoError, match="bf16 needs AVX512-BF16 or AMX"):
                gs.set_precision("bf16")
        # auto: bf16 with AMX, and with AVX512-BF16 on AMD (measured about 2x faster there).
        amd = "AuthenticAMD" in Path("/proc/cpuinfo").read_text()
        auto = "bf16" if isa == "amx" or (isa == "avx512bf16" and amd) else "fp32"
        assert gs.set_precision("auto") == auto
    finally:
        gs.set_precision("fp32")
    assert gs.precision() == "fp32"
    np.testing.assert_array_equal(kitti.predict(crop_l, crop_r), fp32)
    # The 3x3x3 convolutions: Winograd by default on AVX2 and AVX-512 kernels without AMX,
    # the direct kernel on request, the same disparities to rounding.
    with pytest.raises(gs.GuidedStereoError, match="expected auto, direct or winograd"):
        gs.set_conv3d("fft")
    try:
        assert gs.set_conv3d("direct") == "direct"
        direct = kitti.predict(crop_l, crop_r)
    finally:
        resolved = gs.set_conv3d("auto")
    assert resolved == ("winograd" if isa in ("avx2", "avx512", "avx512bf16") else "direct")
    diff = np.abs(direct - fp32)
    assert float(diff.max()) <= 0.01, float(diff.max())
    if resolved == "winograd":
        assert float(diff.mean()) > 0, "Winograd and the direct kernel gave the same bits"
    else:
        np.testing.assert_array_equal(direct, fp32)


def test_refine_equals_infer_refine(tmp_path, pair, kitti, crop_files):
    """`predict(refine=True)`: two passes, as `infer --refine`, bit for bit, and not the one
    pass's output."""
    left, right = pair
    l, r = np.ascontiguousarray(left[CROP]), np.ascontiguousarray(right[CROP])
    refined = kitti.predict(l, r, refine=True)
    assert float(np.abs(refined - kitti.predict(l, r)).max()) > 0, "refine changed nothing"
    cli("infer", "--left", crop_files[0], "--right", crop_files[1], "--pfm", tmp_path / "r.pfm",
        "--refine")
    np.testing.assert_array_equal(read_pfm(tmp_path / "r.pfm"), refined)


def test_the_median_filter_equals_infer_median(tmp_path, pair, crop_files):
    """`model.median = "on"` filters every prediction as `infer --median on` does, bit for
    bit; "off" gives the network's output back; a bad setting is refused by name."""
    left, right = pair
    l, r = np.ascontiguousarray(left[CROP]), np.ascontiguousarray(right[CROP])
    model = gs.StereoModel.kitti2015()
    assert model.median == "off"
    plain = model.predict(l, r)
    model.median = "on"
    assert model.median == "3:2:20"
    filtered = model.predict(l, r)
    assert float(np.abs(filtered - plain).max()) > 0, "the filter changed nothing"
    cli("infer", "--left", crop_files[0], "--right", crop_files[1], "--pfm", tmp_path / "m.pfm",
        "--median", "on")
    np.testing.assert_array_equal(read_pfm(tmp_path / "m.pfm"), filtered)
    with pytest.raises(gs.GuidedStereoError, match="stride 0"):
        model.median = "3:0:20"
    model.median = "off"
    np.testing.assert_array_equal(model.predict(l, r), plain)


def test_pinning_equals_infer_pin(tmp_path, pair, crop_files):
    """`model.pin` (True by default) pins clean hints' expansion region as `infer --pin`
    does, bit for bit; False gives the output with the prior alone, as `--pin off`."""
    l, r, _, hints = crop_and_hints(pair, 3)
    write_pfm(tmp_path / "h.pfm", hints)
    guided = gs.StereoModel.guided()
    assert guided.pin is True
    pinned = guided.predict(l, r, hints=hints)
    guided.pin = False
    assert guided.pin is False
    unpinned = guided.predict(l, r, hints=hints)
    assert float(np.abs(pinned - unpinned).max()) > 0, "pinning changed nothing"
    for flag, want in (("on", pinned), ("off", unpinned)):
        cli("infer", "--left", crop_files[0], "--right", crop_files[1], "--weights", "guided",
            "--hints", tmp_path / "h.pfm", "--pfm", tmp_path / "p.pfm", "--pin", flag)
        np.testing.assert_array_equal(read_pfm(tmp_path / "p.pfm"), want)


def test_a_declared_area_equals_infer_guided_area(tmp_path, pair, crop_files):
    """`guided_area` confines the guidance as `infer --guided-area` does, bit for bit: with
    every level searched the rows outside are the unguided network's, which the hints' reach
    beyond their rows changes without it; `refine` as `infer --refine --guided-area`; a bad
    area raises, naming the argument."""
    l, r, gt, hints = crop_and_hints(pair, 7)
    line = l.shape[0] // 2
    hints[:line] = 0  # a sensor that sees the lower half only
    write_pfm(tmp_path / "h.pfm", hints)
    guided = gs.StereoModel.guided()
    area = guided.predict(l, r, hints=hints, disp_range="full", guided_area="rows:0.5:1")
    cli("infer", "--left", crop_files[0], "--right", crop_files[1], "--weights", "guided",
        "--hints", tmp_path / "h.pfm", "--pfm", tmp_path / "a.pfm", "--disp-range", "full",
        "--guided-area", "rows:0.5:1")
    np.testing.assert_array_equal(read_pfm(tmp_path / "a.pfm"), area)
    unguided = guided.predict(l, r, disp_range="full")
    reaching = guided.predict(l, r, hints=hints, disp_range="full")
    np.testing.assert_array_equal(area[:line], unguided[:line])
    assert float(np.abs(reaching[:line] - unguided[:line]).max()) > 0, "no reach above the line"
    below = gs.metrics(area[line:], gt[line:])["epe"]
    assert below < 0.8 * gs.metrics(unguided[line:], gt[line:])["epe"], below
    # --refine's second pass takes the first's confident disparities as hints: inside the
    # area only, as the command line's.
    refined = guided.predict(l, r, hints=hints, refine=True, guided_area="rows:0.5:1")
    cli("infer", "--left", crop_files[0], "--right", crop_files[1], "--weights", "guided",
        "--hints", tmp_path / "h.pfm", "--pfm", tmp_path / "r.pfm", "--refine",
        "--guided-area", "rows:0.5:1")
    np.testing.assert_array_equal(read_pfm(tmp_path / "r.pfm"), refined)
    with pytest.raises(gs.GuidedStereoError, match="guided_area.*'sideways'"):
        guided.predict(l, r, hints=hints, guided_area="sideways")
    with pytest.raises(gs.GuidedStereoError, match="guided_area"):
        gs.Sequence(guided, guided_area="rows:0.9:0.1")


def test_guidance_settings_equal_the_command_lines_flags(tmp_path, pair, crop_files):
    """`settings` takes the `[guidance]` table's keys, as the command line's flags: the output
    of `{"reject_radius": 40, "prior_temp_auto": True}` is `--reject-radius 40
    --prior-temp-auto true`'s, bit for bit, and not the default's; a misspelt key, `mode`, and
    an area given twice raise, naming them."""
    l, r, _, hints = crop_and_hints(pair, 11)
    write_pfm(tmp_path / "h.pfm", hints)
    guided = gs.StereoModel.guided()
    chosen = guided.predict(l, r, hints=hints,
                            settings={"reject_radius": 40, "prior_temp_auto": True})
    cli("infer", "--left", crop_files[0], "--right", crop_files[1], "--weights", "guided",
        "--hints", tmp_path / "h.pfm", "--pfm", tmp_path / "s.pfm", "--reject-radius", "40",
        "--prior-temp-auto", "true")
    np.testing.assert_array_equal(read_pfm(tmp_path / "s.pfm"), chosen)
    assert float(np.abs(chosen - guided.predict(l, r, hints=hints)).max()) > 0
    with pytest.raises(gs.GuidedStereoError, match="settings: unknown field `reject_radus`"):
        guided.predict(l, r, hints=hints, settings={"reject_radus": 40})
    with pytest.raises(gs.GuidedStereoError, match="settings: invalid type"):
        guided.predict(l, r, hints=hints, settings={"reject_radius": "wide"})
    with pytest.raises(gs.GuidedStereoError, match="'mode' is not a setting"):
        guided.predict(l, r, hints=hints, settings={"mode": "fs"})
    with pytest.raises(gs.GuidedStereoError, match="guided_area given twice"):
        guided.predict(l, r, hints=hints, guided_area="rows:0.5:1",
                       settings={"guided_area": "rows:0.4:1"})


def test_a_sequence_equals_infer_sequence_and_carries_each_frame_to_the_next(tmp_path, pair, kitti,
                                                                            crop_files):
    """Two frames (the crop twice) through gs.Sequence and `infer --sequence`: the same
    disparities; the second frame differs from the first (it had the first as hints); the
    first is the warm start's second pass, one by one's without it."""
    left, right = pair
    l, r = np.ascontiguousarray(left[CROP]), np.ascontiguousarray(right[CROP])
    seq = gs.Sequence(kitti)
    first, conf = seq.predict_with_confidence(l, r)
    second, _ = seq.predict_with_confidence(l, r)
    assert first.shape == conf.shape == l.shape[:2]
    alone = kitti.predict(l, r)
    assert float(np.abs(first - alone).max()) > 0, "the warm start changed nothing"
    cold = gs.Sequence(kitti, temporal_warm_start=False)
    np.testing.assert_array_equal(cold.predict_with_confidence(l, r)[0], alone)
    assert float(np.abs(second - first).max()) > 0, "the previous frame changed nothing"
    seq.reset()
    np.testing.assert_array_equal(seq.predict_with_confidence(l, r)[0], first)
    dirs = {}
    for side, src in (("l", crop_files[0]), ("r", crop_files[1])):
        d = tmp_path / side
        d.mkdir()
        for t in range(2):
            (d / f"{t:03}.png").write_bytes(Path(src).read_bytes())
        dirs[side] = d
    cli("infer", "--left", dirs["l"], "--right", dirs["r"], "--pfm", tmp_path / "out", "--sequence")
    np.testing.assert_array_equal(read_pfm(tmp_path / "out" / "000.pfm"), first)
    np.testing.assert_array_equal(read_pfm(tmp_path / "out" / "001.pfm"), second)
    with pytest.raises(gs.GuidedStereoError, match="log-odds"):
        gs.Sequence(kitti, temporal_logit=0.0)
