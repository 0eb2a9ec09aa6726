"""guided-stereo: deep stereo matching (PSMNet) with sparse depth guidance, in Rust.

Images are H x W x 3 uint8 RGB arrays; disparity, confidence and hints are H x W float32
arrays in pixels of the left view (a hint of 0 or NaN is no hint)::

    import guided_stereo as gs
    model = gs.StereoModel.kitti2015()
    disparity = model.predict(left, right)
    disparity, confidence = model.predict_with_confidence(left, right, hints=hints)
    xyz, rgb, conf = gs.point_cloud(disparity, left, gs.Calibration.read("calib.txt"), confidence)

A raw pair from a calibrated rig is rectified first (OpenCV's stereoRectify + remap)::

    left, right, calib, info = gs.rectify(left, right, ["stereo.yml"], alpha=0.0)
    gs.check_alignment(left, right)["vertical_px"]   # < 1 px on a rectified pair

A video: ``seq = gs.Sequence(model)``, then ``seq.predict_with_confidence(left, right)`` per
frame: the previous frame's confident disparities are weak hints, and its band, for the next
(as ``infer --sequence``; the first frame runs twice, its first pass as the previous frame);
``seq.reset()`` at a cut.

``gs.set_precision("bf16")`` runs the convolutions in bf16 where the CPU has AMX or AVX512-BF16
(process-wide, as ``--precision``; fp32 by default); ``gs.set_conv3d("direct")`` keeps the
3x3x3 convolutions off Winograd (as ``--conv3d``; "auto" by default).

Errors raise GuidedStereoError (OSError for files), with the library's message. The GIL is
released while the network runs.
"""

from ._native import (
    Calibration,
    GuidedStereoError,
    Sequence,
    StereoModel,
    check_alignment,
    instruction_set,
    metrics,
    point_cloud,
    precision,
    read_disparity,
    read_rgb,
    rectify,
    set_conv3d,
    set_precision,
    sparsification_curve,
)

__all__ = [
    "Calibration",
    "GuidedStereoError",
    "StereoModel",
    "check_alignment",
    "instruction_set",
    "metrics",
    "point_cloud",
    "precision",
    "read_disparity",
    "read_rgb",
    "rectify",
    "set_conv3d",
    "set_precision",
    "sparsification_curve",
]
