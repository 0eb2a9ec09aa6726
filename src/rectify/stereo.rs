//! Bouguet's stereo rectification, as OpenCV's `stereoRectify` computes it (with its default
//! `CALIB_ZERO_DISPARITY`: both principal points equal, so disparity 0 is at infinity), so
//! that a rig calibrated with OpenCV gives the same `R1 R2 P1 P2 Q` here as there.
//!
//! Each camera is turned by half the relative rotation (the two then look the same way),
//! then both by the rotation that brings the baseline onto the x axis. The new focal length
//! is the mean of the two `fy`; the principal points centre the undistorted image corners.
//! `alpha` scales between 0 (every output pixel comes from inside both images: no black
//! borders, some of the field of view lost) and 1 (every input pixel is kept: black borders),
//! OpenCV's meaning; a negative `alpha` keeps the mean focal length (OpenCV's -1).
//!
//! Decision: we follow OpenCV 4.10 step by step (the version the tests compare with): the
//! four image corners that centre the principal points in `float`, the 9 x 9 grid of
//! `getUndistortRectangles` over `0..=w-1` in double, both undistorted with OpenCV's 5-step
//! iteration, so that `P1`/`P2` agree with OpenCV's to about 1e-9 relative even for lenses
//! whose corners the iteration has not converged on. Later OpenCV versions leave the grid's
//! corners out of `getUndistortRectangles`, which changes the focal length for `alpha >= 0`
//! by a fraction of a percent on strongly distorted lenses. With the equidistant (fisheye) model the same steps
//! run with that model's undistortion: OpenCV has a different recipe for fisheye rigs
//! (`cv::fisheye::stereoRectify`, `balance`), which we do not follow.

use super::camera::{apply, mul, transpose, undistort, undistort_rectify};
use crate::io::rig::{rodrigues, Intrinsics, Mat3, RectifiedCamera, RectifiedRig, StereoRig};

/// The rotation vector of a rotation matrix (OpenCV's `Rodrigues`, the matrix first made
/// exactly orthogonal: the polar factor `U V^T`, which OpenCV takes from an SVD).
pub(crate) fn rotation_vector(r: &Mat3) -> [f64; 3] {
    // Newton's iteration for the polar factor: X <- (X + X^-T) / 2 converges to U V^T.
    let mut x = *r;
    for _ in 0..20 {
        let Some(inv) = super::camera::inverse(&x) else {
            break;
        };
        let it = transpose(&inv);
        let mut next = x;
        let mut change: f64 = 0.0;
        for i in 0..3 {
            for j in 0..3 {
                next[i][j] = 0.5 * (x[i][j] + it[i][j]);
                change = change.max((next[i][j] - x[i][j]).abs());
            }
        }
        x = next;
        if change < 1e-16 {
            break;
        }
    }
    let r = x;
    let (rx, ry, rz) = (r[2][1] - r[1][2], r[0][2] - r[2][0], r[1][0] - r[0][1]);
    let s = ((rx * rx + ry * ry + rz * rz) * 0.25).sqrt();
    let c = ((r[0][0] + r[1][1] + r[2][2] - 1.0) * 0.5).clamp(-1.0, 1.0);
    let theta = c.acos();
    if s < 1e-5 {
        if c > 0.0 {
            return [0.0; 3];
        }
        // theta near pi: the axis from the diagonal, signs from the off-diagonal terms.
        let t = |i: usize| ((r[i][i] + 1.0) * 0.5).max(0.0).sqrt();
        let (mut ax, mut ay, mut az) = (t(0), t(1), t(2));
        if r[0][1] < 0.0 {
            ay = -ay;
        }
        if r[0][2] < 0.0 {
            az = -az;
        }
        if ay.abs() < 1e-6 && (r[1][2] > 0.0) != (ay * az > 0.0) {
            az = -az;
        }
        let n = (ax * ax + ay * ay + az * az).sqrt();
        ax *= theta / n;
        ay *= theta / n;
        az *= theta / n;
        return [ax, ay, az];
    }
    let k = theta / (2.0 * s);
    [rx * k, ry * k, rz * k]
}

/// Why a rig cannot be rectified for this tool.
fn refuse(rig: &StereoRig, why: &str) -> String {
    format!("{}: {why}", rig.format)
}

/// Inner (inscribed) and outer rectangles `(x0, y0, x1, y1)` of the undistorted, rectified
/// image of a `w x h` sensor: a 9 x 9 grid of points from `(0, 0)` to `(w - 1, h - 1)` through
/// `undistortPoints` (OpenCV 4.10's `getUndistortRectangles`, in double).
fn rectangles(cam: &Intrinsics, r: &Mat3, p: &Mat3, w: usize, h: usize) -> ([f64; 4], [f64; 4]) {
    const N: usize = 9;
    let (step_x, step_y) = (
        (w - 1) as f64 / (N - 1) as f64,
        (h - 1) as f64 / (N - 1) as f64,
    );
    let (mut i0, mut i1, mut j0, mut j1) = (f64::MIN, f64::MAX, f64::MIN, f64::MAX);
    let (mut o0, mut o1, mut q0, mut q1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for y in 0..N {
        for x in 0..N {
            let (px, py) = undistort_rectify(cam, r, p, x as f64 * step_x, y as f64 * step_y, 5);
            o0 = o0.min(px);
            o1 = o1.max(px);
            q0 = q0.min(py);
            q1 = q1.max(py);
            if x == 0 {
                i0 = i0.max(px);
            }
            if x == N - 1 {
                i1 = i1.min(px);
            }
            if y == 0 {
                j0 = j0.max(py);
            }
            if y == N - 1 {
                j1 = j1.min(py);
            }
        }
    }
    ([i0, j0, i1, j1], [o0, q0, o1, q1])
}

/// The rectification of `rig` for `w x h` images: `R1 R2 P1 P2` (and through them `Q`) as
/// OpenCV's `stereoRectify(..., flags = CALIB_ZERO_DISPARITY, alpha)` gives them. Errors for
/// rigs this tool cannot use: cameras above each other, the right camera left of the left.
pub fn stereo_rectify(
    rig: &StereoRig,
    w: usize,
    h: usize,
    alpha: f64,
) -> Result<RectifiedRig, String> {
    let om = rotation_vector(&rig.rotation);
    let r_r = rodrigues([-0.5 * om[0], -0.5 * om[1], -0.5 * om[2]]);
    let t = apply(&r_r, rig.translation);
    let idx = if t[0].abs() > t[1].abs() { 0 } else { 1 };
    if idx == 1 {
        return Err(refuse(
            rig,
            "the cameras are above each other (vertical baseline); the network matches along \
             rows: rotate both images by 90 degrees and calibrate them so",
        ));
    }
    let c = t[idx];
    let nt = (t[0] * t[0] + t[1] * t[1] + t[2] * t[2]).sqrt();
    let mut uu = [0.0; 3];
    uu[idx] = if c > 0.0 { 1.0 } else { -1.0 };
    // The rotation that turns the baseline onto the x axis.
    let mut ww = [
        t[1] * uu[2] - t[2] * uu[1],
        t[2] * uu[0] - t[0] * uu[2],
        t[0] * uu[1] - t[1] * uu[0],
    ];
    let nw = (ww[0] * ww[0] + ww[1] * ww[1] + ww[2] * ww[2]).sqrt();
    if nw > 0.0 {
        let s = (c.abs() / nt).acos() / nw;
        ww = ww.map(|v| v * s);
    }
    let wr = rodrigues(ww);
    let r1 = mul(&wr, &transpose(&r_r));
    let r2 = mul(&wr, &r_r);
    let t2 = apply(&r2, rig.translation);
    if t2[0] > 0.0 {
        return Err(refuse(
            rig,
            "the second camera is left of the first (T_x > 0): swap the left and right \
             images and the cameras in the calibration",
        ));
    }

    let ratio = 0.5; // the output has the input's size: OpenCV's newImageSize = 0
    let mut fc = (rig.left.k[1][1] + rig.right.k[1][1]) * ratio;
    let mut cc = [[0.0; 2]; 2];
    for (k, (cam, r)) in [(&rig.left, &r1), (&rig.right, &r2)]
        .into_iter()
        .enumerate()
    {
        // The undistorted image corners, projected with the new focal length about (0, 0).
        let mut avg = [0.0; 2];
        for i in 0..4 {
            let u = ((i % 2) * (w - 1)) as f32 as f64;
            let v = ((i / 2) * (h - 1)) as f32 as f64;
            let (x, y) = undistort(cam, u, v);
            let (x, y) = (x as f32 as f64, y as f32 as f64);
            let q = apply(r, [x, y, 1.0]);
            avg[0] += (fc * q[0] / q[2]) as f32 as f64;
            avg[1] += (fc * q[1] / q[2]) as f32 as f64;
        }
        cc[k][0] = (w as f64 - 1.0) / 2.0 - avg[0] / 4.0;
        cc[k][1] = (h as f64 - 1.0) / 2.0 - avg[1] / 4.0;
    }
    // CALIB_ZERO_DISPARITY: one principal point for both.
    let mean = [(cc[0][0] + cc[1][0]) * 0.5, (cc[0][1] + cc[1][1]) * 0.5];
    cc = [mean, mean];

    let p_of =
        |cc: [f64; 2], fc: f64| -> Mat3 { [[fc, 0.0, cc[0]], [0.0, fc, cc[1]], [0.0, 0.0, 1.0]] };
    let alpha = alpha.min(1.0);
    let s = if alpha >= 0.0 {
        let (inner1, outer1) = rectangles(&rig.left, &r1, &p_of(cc[0], fc), w, h);
        let (inner2, outer2) = rectangles(&rig.right, &r2, &p_of(cc[1], fc), w, h);
        // The last pixel's centre, w - 1 (OpenCV 4.10).
        let (wf, hf) = ((w - 1) as f64, (h - 1) as f64);
        let scale = |inner: [f64; 4], cc: [f64; 2], pick: fn(f64, f64) -> f64, start: f64| {
            let v = [
                cc[0] / (cc[0] - inner[0]),
                cc[1] / (cc[1] - inner[1]),
                (wf - cc[0]) / (inner[2] - cc[0]),
                (hf - cc[1]) / (inner[3] - cc[1]),
            ];
            v.into_iter().fold(start, pick)
        };
        let s0 = scale(
            inner2,
            cc[1],
            f64::max,
            scale(inner1, cc[0], f64::max, f64::MIN),
        );
        let s1 = scale(
            outer2,
            cc[1],
            f64::min,
            scale(outer1, cc[0], f64::min, f64::MAX),
        );
        s0 * (1.0 - alpha) + s1 * alpha
    } else {
        1.0
    };
    fc *= s;
    let tx = t2[0] * fc;
    let p1 = [
        [fc, 0.0, cc[0][0], 0.0],
        [0.0, fc, cc[0][1], 0.0],
        [0.0, 0.0, 1.0, 0.0],
    ];
    let p2 = [
        [fc, 0.0, cc[1][0], tx],
        [0.0, fc, cc[1][1], 0.0],
        [0.0, 0.0, 1.0, 0.0],
    ];
    let out = RectifiedRig {
        left: RectifiedCamera {
            intrinsics: rig.left,
            rotation: r1,
            projection: p1,
        },
        right: RectifiedCamera {
            intrinsics: rig.right,
            rotation: r2,
            projection: p2,
        },
        size: Some((w, h)),
        unit: rig.unit,
        format: rig.format,
    };
    if !(fc.is_finite() && fc > 0.0) {
        return Err(refuse(rig, &format!("the rectified focal length is {fc}")));
    }
    Ok(out)
}

/// OpenCV's `Q` (disparity-to-depth) of a horizontal rectification:
/// `[1 0 0 -cx1; 0 1 0 -cy; 0 0 0 f; 0 0 -1/Tx (cx1 - cx2)/Tx]`, `Tx = P2[0][3] / f`.
pub fn disparity_to_depth(rig: &RectifiedRig) -> [[f64; 4]; 4] {
    let (p1, p2) = (&rig.left.projection, &rig.right.projection);
    let f = p1[0][0];
    let tx = p2[0][3] / f;
    [
        [1.0, 0.0, 0.0, -p1[0][2]],
        [0.0, 1.0, 0.0, -p1[1][2]],
        [0.0, 0.0, 0.0, f],
        [0.0, 0.0, -1.0 / tx, (p1[0][2] - p2[0][2]) / tx],
    ]
}
