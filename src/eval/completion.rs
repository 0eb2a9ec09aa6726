//! The hints completed alone, with no stereo at all: the classical depth-completion recipe of
//! Ku, Harakeh and Waslander ("In Defense of Classical Image Processing: Fast Depth
//! Completion on the CPU", CRV 2018, IP-Basic), the `complete` row of `eval`. A user with a
//! LiDAR and no stereo network could run it instead of us; guidance has to beat it.
//!
//! The published "fast" version's steps and kernel sizes, in order ([`complete`]):
//! 1. dilation with the 5x5 diamond kernel (every sparse point grows into a diamond);
//! 2. hole closing: dilation then erosion with the full 5x5 kernel;
//! 3. the pixels still empty take the full 7x7 dilation's value;
//! 4. extrapolation: above each column's top-most value that value is repeated up to the top
//!    row, then the pixels still empty take the full 31x31 dilation's value;
//! 5. a 5x5 median blur;
//! 6. a bilateral filter, diameter 5, sigma 1.5 in value and 2.0 px in space.
//!
//! **Decisions** where the paper works in depth and we in disparity:
//! - IP-Basic inverts depth (`100 m - depth`) so that a dilation, a maximum, keeps the nearer
//!   surface where two meet; disparity is already larger where nearer, so it runs on the
//!   hints' disparities directly, 0 meaning empty as in IP-Basic.
//! - The bilateral filter's sigma of 1.5 (metres of inverted depth there) is taken as 1.5 px
//!   of disparity; kernel sizes are pixels in both.
//! - Step 4 is IP-Basic's `extrapolate` option, on here: every pixel of `eval` needs a value,
//!   and without it the rows above the hints (a LiDAR's blind sky) stay empty. Pixels still
//!   empty after it (gaps wider than 31 px) take the 31x31 dilation again until none is.
//! - Borders: the morphology ignores pixels outside the image (as OpenCV's default), the
//!   median repeats the edge pixel, the bilateral filter mirrors (OpenCV's defaults for
//!   `medianBlur` and `bilateralFilter`).

use crate::error::{Error, Result};
use crate::guidance::SparseHints;
use crate::io::disparity::Disparity;

/// The dense disparity IP-Basic makes of `hints` alone (the module's steps). Errors when there
/// is no hint to complete.
pub fn complete(hints: &SparseHints) -> Result<Disparity> {
    let (w, h) = (hints.width, hints.height);
    if hints.count() == 0 {
        return Err(Error::invalid(
            "complete",
            "no hint to complete (the completion baseline needs hints)",
        ));
    }
    let img = Plane {
        w,
        h,
        v: hints.data.iter().map(|&d| d.max(0.0)).collect(),
    };
    // 1. Diamond dilation.
    let mut d = img.dilate_diamond5();
    // 2. Hole closing with the full 5x5 kernel.
    d = d.dilate(2).erode(2);
    // 3. Empty pixels from the 7x7 dilation.
    d.fill_empty_from(&d.dilate(3));
    // 4. Extrapolation: columns up to the top, then the 31x31 dilation until nothing is empty.
    d.extend_to_top();
    let empty = |d: &Plane| d.v.iter().filter(|&&v| v == 0.0).count();
    let mut left = empty(&d);
    while left > 0 {
        d.fill_empty_from(&d.dilate(15));
        let now = empty(&d);
        if now == left {
            break;
        }
        left = now;
    }
    // 5. and 6.: median, then bilateral.
    let d = d.median5().bilateral(2, 1.5, 2.0);
    Disparity::new(w, h, d.v)
}

/// One channel of `w x h` values, row-major.
#[derive(Clone)]
struct Plane {
    w: usize,
    h: usize,
    v: Vec<f32>,
}

impl Plane {
    /// Maximum over the 5x5 diamond `|dx| + |dy| <= 2` (pixels outside ignored).
    fn dilate_diamond5(&self) -> Self {
        let (w, h) = (self.w, self.h);
        let mut out = vec![0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let mut m = f32::NEG_INFINITY;
                for dy in -2isize..=2 {
                    let r = 2 - dy.abs();
                    let yy = y as isize + dy;
                    if yy < 0 || yy >= h as isize {
                        continue;
                    }
                    let row = &self.v[yy as usize * w..][..w];
                    let (x0, x1) = (x.saturating_sub(r as usize), (x + r as usize).min(w - 1));
                    m = row[x0..=x1].iter().fold(m, |a, &b| a.max(b));
                }
                out[y * w + x] = m;
            }
        }
        Self { v: out, ..*self }
    }

    /// Maximum over the full `(2r+1) x (2r+1)` square (pixels outside ignored), separably.
    fn dilate(&self, r: usize) -> Self {
        self.separable(r, f32::max)
    }

    /// Minimum over the full `(2r+1) x (2r+1)` square (pixels outside ignored), separably.
    fn erode(&self, r: usize) -> Self {
        self.separable(r, f32::min)
    }

    /// `op` over a `(2r+1)`-wide window along rows, then along columns.
    fn separable(&self, r: usize, op: fn(f32, f32) -> f32) -> Self {
        let (w, h) = (self.w, self.h);
        let mut rows = vec![0f32; w * h];
        for y in 0..h {
            let src = &self.v[y * w..][..w];
            for x in 0..w {
                let (x0, x1) = (x.saturating_sub(r), (x + r).min(w - 1));
                rows[y * w + x] = src[x0 + 1..=x1].iter().fold(src[x0], |a, &b| op(a, b));
            }
        }
        let mut out = vec![0f32; w * h];
        for y in 0..h {
            let (y0, y1) = (y.saturating_sub(r), (y + r).min(h - 1));
            for x in 0..w {
                out[y * w + x] =
                    (y0 + 1..=y1).fold(rows[y0 * w + x], |a, yy| op(a, rows[yy * w + x]));
            }
        }
        Self { v: out, ..*self }
    }

    /// Empty pixels (0) take `from`'s value.
    fn fill_empty_from(&mut self, from: &Self) {
        for (d, &f) in self.v.iter_mut().zip(&from.v) {
            if *d == 0.0 {
                *d = f;
            }
        }
    }

    /// Above each column's top-most non-empty pixel, that pixel's value.
    fn extend_to_top(&mut self) {
        let (w, h) = (self.w, self.h);
        for x in 0..w {
            if let Some(top) = (0..h).find(|&y| self.v[y * w + x] > 0.0) {
                let v = self.v[top * w + x];
                for y in 0..top {
                    self.v[y * w + x] = v;
                }
            }
        }
    }

    /// The median of each 5x5 window, the edge pixels repeated outside.
    fn median5(&self) -> Self {
        let (w, h) = (self.w, self.h);
        let at = |x: isize, y: isize| {
            let (x, y) = (x.clamp(0, w as isize - 1), y.clamp(0, h as isize - 1));
            self.v[y as usize * w + x as usize]
        };
        let mut out = vec![0f32; w * h];
        let mut win = [0f32; 25];
        for y in 0..h as isize {
            for x in 0..w as isize {
                for (k, slot) in win.iter_mut().enumerate() {
                    *slot = at(x + k as isize % 5 - 2, y + k as isize / 5 - 2);
                }
                win.sort_unstable_by(f32::total_cmp);
                out[y as usize * w + x as usize] = win[12];
            }
        }
        Self { v: out, ..*self }
    }

    /// A bilateral filter over the offsets within `radius` px (a disc, as OpenCV's
    /// `bilateralFilter` with diameter `2 radius + 1`), weights
    /// `exp(-|Δv|² / 2 sigma_value²) exp(-|Δp|² / 2 sigma_space²)`, mirrored border.
    fn bilateral(&self, radius: isize, sigma_value: f32, sigma_space: f32) -> Self {
        let (w, h) = (self.w as isize, self.h as isize);
        let mirror = |i: isize, n: isize| {
            if n == 1 {
                0
            } else {
                let p = 2 * (n - 1);
                let m = i.rem_euclid(p);
                if m < n {
                    m
                } else {
                    p - m
                }
            }
        };
        let taps: Vec<(isize, isize, f32)> = (-radius..=radius)
            .flat_map(|dy| (-radius..=radius).map(move |dx| (dx, dy)))
            .filter(|(dx, dy)| dx * dx + dy * dy <= radius * radius)
            .map(|(dx, dy)| {
                let r2 = (dx * dx + dy * dy) as f32;
                (dx, dy, (-r2 / (2.0 * sigma_space * sigma_space)).exp())
            })
            .collect();
        let value_scale = -1.0 / (2.0 * sigma_value * sigma_value);
        let mut out = vec![0f32; self.v.len()];
        for y in 0..h {
            for x in 0..w {
                let c = self.v[(y * w + x) as usize];
                let (mut sum, mut norm) = (0f32, 0f32);
                for &(dx, dy, ws) in &taps {
                    let v = self.v[(mirror(y + dy, h) * w + mirror(x + dx, w)) as usize];
                    let wt = ws * ((v - c) * (v - c) * value_scale).exp();
                    sum += wt * v;
                    norm += wt;
                }
                out[(y * w + x) as usize] = sum / norm;
            }
        }
        Self { v: out, ..*self }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Hints every 6 px on a 60 x 40 scene: a background plane at 10 px and a nearer block at
    /// 30 px (columns 20-39, rows 10-29), nothing in the top 8 rows (a LiDAR's blind sky).
    fn scene() -> (SparseHints, Vec<f32>) {
        let (w, h) = (60, 40);
        let truth: Vec<f32> = (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                if (20..40).contains(&x) && (10..30).contains(&y) {
                    30.0
                } else {
                    10.0
                }
            })
            .collect();
        let mut hints = SparseHints::empty(w, h);
        for y in (9..h).step_by(6) {
            for x in (1..w).step_by(6) {
                hints.data[y * w + x] = truth[y * w + x];
            }
        }
        (hints, truth)
    }

    #[test]
    fn completion_fills_every_pixel_and_keeps_both_surfaces() {
        let (hints, truth) = scene();
        let d = complete(&hints).unwrap();
        assert_eq!((d.width, d.height), (60, 40));
        assert!(d.data.iter().all(|&v| v > 0.0 && v.is_finite()));
        // Inside each surface, away from the block's edges (hint spacing 6 px), the value.
        let (w, err) = (60, |x: usize, y: usize| {
            (d.data[y * 60 + x] - truth[y * 60 + x]).abs()
        });
        assert!(err(30, 20) < 0.5, "block {}", d.data[20 * w + 30]);
        assert!(err(5, 35) < 0.5, "background {}", d.data[35 * w + 5]);
        // The blind top rows take the column's top-most value (extrapolation).
        assert!(
            err(5, 0) < 0.5 && err(30, 0) < 0.5,
            "top row {:?}",
            &d.data[..w]
        );
        // Mostly right overall: errors only along the block's edges.
        let wrong = d
            .data
            .iter()
            .zip(&truth)
            .filter(|(a, b)| (*a - *b).abs() > 3.0)
            .count();
        assert!(wrong < 60 * 40 / 6, "{wrong} pixels off by more than 3 px");
    }

    #[test]
    fn dilation_keeps_the_nearer_surface_and_median_drops_a_lone_outlier() {
        // Two hints 2 px apart: the diamond dilation between them takes the larger (nearer).
        let mut p = Plane {
            w: 9,
            h: 9,
            v: vec![0.0; 81],
        };
        p.v[4 * 9 + 3] = 5.0;
        p.v[4 * 9 + 5] = 20.0;
        let d = p.dilate_diamond5();
        assert_eq!(d.v[4 * 9 + 4], 20.0);
        assert_eq!(d.v[2 * 9 + 3], 5.0, "diamond tip above the far hint");
        assert_eq!(d.v[2 * 9 + 2], 0.0, "outside the diamond");
        // Erosion undoes a dilation of a single point; the median removes a lone spike.
        let mut one = Plane {
            w: 9,
            h: 9,
            v: vec![0.0; 81],
        };
        one.v[4 * 9 + 4] = 7.0;
        assert_eq!(one.dilate(1).v.iter().filter(|&&v| v == 7.0).count(), 9);
        assert_eq!(one.dilate(1).erode(1).v, one.v);
        let mut flat = Plane {
            w: 7,
            h: 7,
            v: vec![10.0; 49],
        };
        flat.v[24] = 90.0;
        assert_eq!(flat.median5().v, vec![10.0; 49]);
        // The bilateral filter leaves a constant image alone and keeps a 20 px step sharp.
        let step = Plane {
            w: 8,
            h: 3,
            v: (0..24)
                .map(|i| if i % 8 < 4 { 10.0 } else { 30.0 })
                .collect(),
        };
        let b = step.bilateral(2, 1.5, 2.0);
        for (got, want) in b.v.iter().zip(&step.v) {
            assert!((got - want).abs() < 1e-3, "{got} vs {want}");
        }
    }

    #[test]
    fn completion_needs_hints() {
        let err = complete(&SparseHints::empty(8, 8)).unwrap_err().to_string();
        assert!(err.contains("no hint"), "{err}");
    }
}
