//! Left-right consistency: the disparity of the right view, and the pixels of the left view
//! whose match disagrees with it dropped (occlusions, flying pixels at depth edges,
//! mismatches).
//!
//! The right view's disparity is the network run on the mirrored pair with the views
//! swapped: mirrored left to right, the right image is a left image whose partner is the
//! mirrored left one, so `d_R = mirror(f(mirror(R), mirror(L)))`.
//!
//! **Decision**: `d_R` is read at `x - d_L(x)` with linear interpolation between its two
//! neighbouring pixels; a match that falls outside the right image, or next to an invalid
//! right pixel, has no evidence for it and is dropped too.

use super::StereoModel;
use crate::error::{Error, Result};
use crate::io::disparity::Disparity;
use crate::io::image::RgbImage;

impl StereoModel {
    /// The disparity of the right view (`x_L = x_R + d_R`), unguided: hints belong to the
    /// left view.
    pub fn predict_right(&self, left: &RgbImage, right: &RgbImage) -> Result<Disparity> {
        self.predict_right_band(left, right, crate::BandChoice::Full)
    }

    /// [`StereoModel::predict_right`] over a disparity band (the left view's, so that both
    /// views search the same levels; see [`crate::inference::band`]).
    pub fn predict_right_band(
        &self,
        left: &RgbImage,
        right: &RgbImage,
        band: crate::BandChoice,
    ) -> Result<Disparity> {
        let e = self.estimate(&right.mirrored(), &left.mirrored(), None, None, band)?;
        Ok(e.disparity.mirrored())
    }
}

/// Checks a left-right threshold: finite and > 0 px.
pub fn check_threshold(threshold: f32) -> Result<()> {
    if threshold.is_finite() && threshold > 0.0 {
        Ok(())
    } else {
        Err(Error::invalid(
            "left-right check",
            format!("threshold {threshold} (must be finite and > 0 px)"),
        ))
    }
}

/// `left` with every pixel invalid (NaN) where `|d_L(x) - d_R(x - d_L(x))| > threshold` px or
/// the match has no valid right pixel; returns it and the number of pixels it invalidated.
pub fn left_right_check(
    left: &Disparity,
    right: &Disparity,
    threshold: f32,
) -> Result<(Disparity, usize)> {
    if (left.width, left.height) != (right.width, right.height) {
        return Err(Error::sizes(
            "left-right check",
            ("left disparity", left.width, left.height),
            ("right", right.width, right.height),
        ));
    }
    check_threshold(threshold)?;
    let w = left.width;
    let mut out = left.clone();
    let mut dropped = 0;
    for (i, d) in out.data.iter_mut().enumerate() {
        if !Disparity::is_valid(*d) {
            continue;
        }
        let row = &right.data[i - i % w..i - i % w + w];
        let xr = (i % w) as f32 - *d;
        let (x0, t) = (xr.floor(), xr - xr.floor());
        let (a, b) = (x0 as isize, x0 as isize + 1);
        let at = |x: isize| (0..w as isize).contains(&x).then(|| row[x as usize]);
        let dr = match (at(a), at(b)) {
            (Some(p), Some(q)) if Disparity::is_valid(p) && Disparity::is_valid(q) => {
                Some(p * (1.0 - t) + q * t)
            }
            // On the last column, or exactly on a pixel: that pixel alone.
            (Some(p), _) if t == 0.0 && Disparity::is_valid(p) => Some(p),
            _ => None,
        };
        if !dr.is_some_and(|dr| (*d - dr).abs() <= threshold) {
            *d = f32::NAN;
            dropped += 1;
        }
    }
    Ok((out, dropped))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn consistent_matches_stay_and_the_others_go() {
        // One row of 8 px: the left view sees a constant 2 px; the right view agrees except
        // at x_R = 3 (the match of x_L = 5), and x_L = 0, 1 fall outside the right image.
        let left = Disparity::new(8, 1, vec![2.0; 8]).unwrap();
        let mut r = vec![2.0; 8];
        r[3] = 5.0;
        let right = Disparity::new(8, 1, r).unwrap();
        let (kept, dropped) = left_right_check(&left, &right, 1.0).unwrap();
        let valid: Vec<bool> = kept.data.iter().map(|d| d.is_finite()).collect();
        assert_eq!(valid, [false, false, true, true, true, false, true, true]);
        assert_eq!(dropped, 3);
        // A fractional match interpolates: x_L = 4 with d 1.5 reads 0.5 * d_R(2) + 0.5 * d_R(3).
        let left = Disparity::new(
            8,
            1,
            vec![
                f32::NAN,
                f32::NAN,
                f32::NAN,
                f32::NAN,
                1.5,
                f32::NAN,
                f32::NAN,
                f32::NAN,
            ],
        )
        .unwrap();
        let (_, dropped) = left_right_check(&left, &right, 1.9).unwrap();
        assert_eq!(dropped, 1, "|1.5 - 3.5| = 2 > 1.9");
        let (_, dropped) = left_right_check(&left, &right, 2.1).unwrap();
        assert_eq!(dropped, 0);
        let e = left_right_check(&left, &right, 0.0)
            .unwrap_err()
            .to_string();
        assert!(e.contains("threshold"), "{e}");
    }

    #[test]
    fn mirroring_twice_is_the_identity() {
        let d = Disparity::new(3, 2, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]).unwrap();
        assert_eq!(d.mirrored().data, [3.0, 2.0, 1.0, 6.0, 5.0, 4.0]);
        assert_eq!(d.mirrored().mirrored(), d);
        let img = RgbImage::from_rgb8(2, 1, &[1, 2, 3, 4, 5, 6]).unwrap();
        assert_eq!(img.mirrored().to_rgb8(), [4, 5, 6, 1, 2, 3]);
    }
}
