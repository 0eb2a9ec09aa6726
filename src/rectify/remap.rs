//! The per-pixel maps from a rectified image to its raw one, and bilinear resampling through
//! them: OpenCV's `initUndistortRectifyMap` (float maps) and `remap(INTER_LINEAR,
//! BORDER_CONSTANT 0)`.
//!
//! Decision: OpenCV's `remap` rounds each source position to 1/32 px (`INTER_BITS` = 5)
//! before it weighs the four neighbours; we round the same way and weigh in `f32`, so the
//! two agree to well within one grey level (OpenCV's weights are 15-bit fixed point).

use rayon::prelude::*;

use super::camera::{apply, distort, inverse, left3, mul, undistort_rectify};
use crate::io::image::RgbImage;
use crate::io::rig::{Distortion, RectifiedCamera};

/// Where each pixel of a `w x h` rectified image comes from in the raw image: `x` and `y`
/// source coordinates, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct RemapTable {
    /// Width of the rectified image.
    pub width: usize,
    /// Height of the rectified image.
    pub height: usize,
    /// Source column of each pixel (raw image pixels).
    pub x: Vec<f32>,
    /// Source row of each pixel.
    pub y: Vec<f32>,
}

impl RemapTable {
    /// The table of `width x height` pixels whose source is `at(column, row)`.
    fn from_fn(
        width: usize,
        height: usize,
        at: impl Fn(usize, usize) -> (f64, f64) + Sync,
    ) -> Self {
        let mut x = vec![0f32; width * height];
        let mut y = vec![0f32; width * height];
        x.par_chunks_mut(width)
            .zip(y.par_chunks_mut(width))
            .enumerate()
            .for_each(|(i, (xr, yr))| {
                for j in 0..width {
                    let (u, v) = at(j, i);
                    xr[j] = u as f32;
                    yr[j] = v as f32;
                }
            });
        Self {
            width,
            height,
            x,
            y,
        }
    }

    /// The map of one camera: each rectified pixel back through `P^-1`, the rectifying
    /// rotation's inverse and the lens model (`initUndistortRectifyMap`). `None` when
    /// `P R` is singular.
    pub fn new(cam: &RectifiedCamera, width: usize, height: usize) -> Option<Self> {
        let ir = inverse(&mul(&left3(&cam.projection), &cam.rotation))?;
        let radial = matches!(cam.intrinsics.distortion, Distortion::Radial(_));
        Some(Self::from_fn(width, height, |j, i| {
            let q = apply(&ir, [j as f64, i as f64, 1.0]);
            if q[2] > 0.0 || radial {
                distort(&cam.intrinsics, q[0] / q[2], q[1] / q[2])
            } else {
                // Behind an equidistant camera: nothing to sample.
                (-1e6, -1e6)
            }
        }))
    }

    /// The inverse map: where each pixel of the raw `width x height` image lands in the
    /// rectified one (OpenCV's `initInverseRectificationMap`), so that [`RemapTable::apply`]
    /// turns a rectified image into what the raw camera saw: rectified results shown on the
    /// raw image, or raw pairs made from rectified ones (the tests do). The pinhole model's
    /// undistortion runs 20 steps here (converged for ordinary lenses), not OpenCV's 5.
    pub fn inverse(cam: &RectifiedCamera, width: usize, height: usize) -> Self {
        let p = left3(&cam.projection);
        Self::from_fn(width, height, |j, i| {
            undistort_rectify(&cam.intrinsics, &cam.rotation, &p, j as f64, i as f64, 20)
        })
    }

    /// `image` resampled through the map: bilinear, 0 (black) outside the raw image.
    pub fn apply(&self, image: &RgbImage) -> RgbImage {
        let (sw, sh) = (image.width as i64, image.height as i64);
        let src = &image.data;
        let mut data = vec![0f32; self.width * self.height * 3];
        data.par_chunks_mut(self.width * 3)
            .enumerate()
            .for_each(|(i, row)| {
                for j in 0..self.width {
                    let k = i * self.width + j;
                    let (fx, fy) = (self.x[k], self.y[k]);
                    if !(fx.is_finite() && fy.is_finite()) {
                        continue;
                    }
                    // 1/32 px steps, rounded half to even as OpenCV's cvRound.
                    let (qx, qy) = (
                        (fx * 32.0).round_ties_even().clamp(-1e9, 1e9) as i64,
                        (fy * 32.0).round_ties_even().clamp(-1e9, 1e9) as i64,
                    );
                    let (sx, sy) = (qx >> 5, qy >> 5);
                    if sx >= sw || sx + 1 < 0 || sy >= sh || sy + 1 < 0 {
                        continue;
                    }
                    let (ax, ay) = ((qx & 31) as f32 / 32.0, (qy & 31) as f32 / 32.0);
                    let w = [
                        (1.0 - ax) * (1.0 - ay),
                        ax * (1.0 - ay),
                        (1.0 - ax) * ay,
                        ax * ay,
                    ];
                    let mut acc = [0f32; 3];
                    for (n, (dx, dy)) in [(0, 0), (1, 0), (0, 1), (1, 1)].into_iter().enumerate() {
                        let (x, y) = (sx + dx, sy + dy);
                        if x < 0 || y < 0 || x >= sw || y >= sh {
                            continue;
                        }
                        let at = ((y * sw + x) * 3) as usize;
                        for c in 0..3 {
                            acc[c] += w[n] * src[at + c];
                        }
                    }
                    row[j * 3..j * 3 + 3].copy_from_slice(&acc);
                }
            });
        RgbImage {
            width: self.width,
            height: self.height,
            data,
        }
    }
}
