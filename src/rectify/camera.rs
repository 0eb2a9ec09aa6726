//! The lens models: a normalised camera coordinate to its distorted image position and
//! back, as OpenCV computes them (`initUndistortRectifyMap`, `undistortPoints`, and their
//! `cv::fisheye` versions), so that our maps and rectified calibrations are OpenCV's.

use crate::io::rig::{Distortion, Intrinsics, Mat3};

/// `a b`.
pub(crate) fn mul(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut m = [[0.0; 3]; 3];
    for (i, row) in m.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    m
}

/// `a^T`.
pub(crate) fn transpose(a: &Mat3) -> Mat3 {
    let mut m = [[0.0; 3]; 3];
    for (i, row) in m.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = a[j][i];
        }
    }
    m
}

/// `a v`.
pub(crate) fn apply(a: &Mat3, v: [f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|i| a[i][0] * v[0] + a[i][1] * v[1] + a[i][2] * v[2])
}

/// `a^-1` by the adjugate, `None` when `a` is singular.
pub(crate) fn inverse(a: &Mat3) -> Option<Mat3> {
    let c = |i: usize, j: usize| {
        let (r0, r1) = ((i + 1) % 3, (i + 2) % 3);
        let (c0, c1) = ((j + 1) % 3, (j + 2) % 3);
        a[r0][c0] * a[r1][c1] - a[r0][c1] * a[r1][c0]
    };
    let det = a[0][0] * c(0, 0) + a[0][1] * c(0, 1) + a[0][2] * c(0, 2);
    if det == 0.0 || !det.is_finite() {
        return None;
    }
    let mut m = [[0.0; 3]; 3];
    for (i, row) in m.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = c(j, i) / det;
        }
    }
    Some(m)
}

/// The left 3x3 block of a 3x4 projection matrix.
pub(crate) fn left3(p: &[[f64; 4]; 3]) -> Mat3 {
    [0, 1, 2].map(|i| [p[i][0], p[i][1], p[i][2]])
}

/// Where the ray through normalised coordinates `(x, y)` lands on the sensor, in pixels
/// (OpenCV's `initUndistortRectifyMap` per pixel; `cv::fisheye::initUndistortRectifyMap`
/// for the equidistant model).
pub(crate) fn distort(cam: &Intrinsics, x: f64, y: f64) -> (f64, f64) {
    let k = &cam.k;
    let (fx, fy, u0, v0) = (k[0][0], k[1][1], k[0][2], k[1][2]);
    match cam.distortion {
        Distortion::Radial(d) => {
            let [k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4] = d;
            let (x2, y2) = (x * x, y * y);
            let (r2, xy2) = (x2 + y2, 2.0 * x * y);
            let kr =
                (1.0 + ((k3 * r2 + k2) * r2 + k1) * r2) / (1.0 + ((k6 * r2 + k5) * r2 + k4) * r2);
            let xd = x * kr + p1 * xy2 + p2 * (r2 + 2.0 * x2) + s1 * r2 + s2 * r2 * r2;
            let yd = y * kr + p1 * (r2 + 2.0 * y2) + p2 * xy2 + s3 * r2 + s4 * r2 * r2;
            (fx * xd + u0, fy * yd + v0)
        }
        Distortion::Equidistant([k1, k2, k3, k4]) => {
            let r = (x * x + y * y).sqrt();
            let theta = r.atan();
            let t2 = theta * theta;
            let t4 = t2 * t2;
            let theta_d = theta * (1.0 + k1 * t2 + k2 * t4 + k3 * t4 * t2 + k4 * t4 * t4);
            let scale = if r == 0.0 { 1.0 } else { theta_d / r };
            (fx * x * scale + u0, fy * y * scale + v0)
        }
    }
}

/// The normalised coordinates of pixel `(u, v)` with the distortion removed, as OpenCV's
/// `undistortPoints` computes them: for the pinhole model a fixed-point iteration with
/// OpenCV's default of 5 steps (not converged for strong distortion at the image corners:
/// OpenCV's rectification uses these values, so ours does too), for the equidistant model
/// Newton's method on `theta` (`cv::fisheye::undistortPoints`: 10 steps, 1e-8).
pub(crate) fn undistort(cam: &Intrinsics, u: f64, v: f64) -> (f64, f64) {
    undistort_steps(cam, u, v, 5)
}

/// [`undistort`] with `steps` fixed-point steps for the pinhole model (the equidistant model
/// stops when converged).
pub(crate) fn undistort_steps(cam: &Intrinsics, u: f64, v: f64, steps: usize) -> (f64, f64) {
    let k = &cam.k;
    let (fx, fy, cx, cy) = (k[0][0], k[1][1], k[0][2], k[1][2]);
    let (x0, y0) = ((u - cx) / fx, (v - cy) / fy);
    match cam.distortion {
        Distortion::Radial(d) => {
            let (mut x, mut y) = (x0, y0);
            for _ in 0..steps {
                let r2 = x * x + y * y;
                let icdist = (1.0 + ((d[7] * r2 + d[6]) * r2 + d[5]) * r2)
                    / (1.0 + ((d[4] * r2 + d[1]) * r2 + d[0]) * r2);
                if icdist < 0.0 {
                    return (x0, y0);
                }
                let dx =
                    2.0 * d[2] * x * y + d[3] * (r2 + 2.0 * x * x) + d[8] * r2 + d[9] * r2 * r2;
                let dy =
                    d[2] * (r2 + 2.0 * y * y) + 2.0 * d[3] * x * y + d[10] * r2 + d[11] * r2 * r2;
                x = (x0 - dx) * icdist;
                y = (y0 - dy) * icdist;
            }
            (x, y)
        }
        Distortion::Equidistant([k1, k2, k3, k4]) => {
            let theta_d = (x0 * x0 + y0 * y0).sqrt().min(std::f64::consts::FRAC_PI_2);
            if theta_d <= 1e-8 {
                return (x0, y0);
            }
            let mut theta = theta_d;
            for _ in 0..10 {
                let t2 = theta * theta;
                let t4 = t2 * t2;
                let t6 = t4 * t2;
                let t8 = t6 * t2;
                let f = theta * (1.0 + k1 * t2 + k2 * t4 + k3 * t6 + k4 * t8) - theta_d;
                let df = 1.0 + 3.0 * k1 * t2 + 5.0 * k2 * t4 + 7.0 * k3 * t6 + 9.0 * k4 * t8;
                let step = f / df;
                theta -= step;
                if step.abs() < 1e-8 {
                    break;
                }
            }
            let scale = theta.tan() / theta_d;
            (x0 * scale, y0 * scale)
        }
    }
}

/// Pixel `(u, v)` of the raw camera seen through rotation `r` and projection `p` (3x3):
/// `undistortPoints(src, cam, R, P)`.
pub(crate) fn undistort_rectify(
    cam: &Intrinsics,
    r: &Mat3,
    p: &Mat3,
    u: f64,
    v: f64,
    steps: usize,
) -> (f64, f64) {
    let (x, y) = undistort_steps(cam, u, v, steps);
    let q = apply(&mul(p, r), [x, y, 1.0]);
    (q[0] / q[2], q[1] / q[2])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam(distortion: Distortion) -> Intrinsics {
        Intrinsics {
            k: [[500.0, 0.0, 320.0], [0.0, 510.0, 240.0], [0.0, 0.0, 1.0]],
            distortion,
        }
    }

    #[test]
    fn undistort_inverts_distort_where_the_iteration_converges() {
        let mut radial = [0.0; 12];
        radial[..5].copy_from_slice(&[-0.12, 0.03, 1e-3, -5e-4, 0.0]);
        for c in [
            cam(Distortion::Radial(radial)),
            cam(Distortion::Equidistant([-0.02, 0.005, -0.001, 0.0002])),
        ] {
            for (x, y) in [(0.0, 0.0), (0.1, -0.05), (-0.3, 0.2), (0.25, 0.25)] {
                let (u, v) = distort(&c, x, y);
                let (x2, y2) = undistort(&c, u, v);
                assert!(
                    (x2 - x).abs() < 1e-5 && (y2 - y).abs() < 1e-5,
                    "{:?} ({x}, {y}) -> ({u}, {v}) -> ({x2}, {y2})",
                    c.distortion
                );
            }
        }
        // No distortion: the pinhole model exactly.
        let (u, v) = distort(&cam(Distortion::none()), 0.2, -0.1);
        assert_eq!((u, v), (420.0, 189.0));
    }

    #[test]
    fn matrix_helpers() {
        let a = [[2.0, 1.0, 0.0], [0.0, 3.0, 1.0], [1.0, 0.0, 1.0]];
        let i = inverse(&a).unwrap();
        let e = mul(&a, &i);
        for (r, row) in e.iter().enumerate() {
            for (c, v) in row.iter().enumerate() {
                assert!((v - if r == c { 1.0 } else { 0.0 }).abs() < 1e-12, "{e:?}");
            }
        }
        assert_eq!(transpose(&a)[0], [2.0, 0.0, 1.0]);
        assert!(inverse(&[[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 0.0, 1.0]]).is_none());
    }
}
