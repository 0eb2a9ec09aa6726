//! How sure the network is of each pixel's disparity, and the filter on it.
//!
//! PSMNet's output at a pixel is a probability distribution over the disparity levels (the
//! softmax of the matching cost); the disparity is its mean (soft-argmin). The mean is right
//! where the distribution is one narrow peak. It is wrong where the distribution is flat
//! (texture-less surfaces) or has several peaks (occlusions, repeated patterns, depth edges),
//! and the mean then falls between them, where little probability lies.
//!
//! **Decision** (SPEC is silent): the confidence of a pixel is the probability mass of the
//! levels within 4 px of its estimate `d`, `Σ_{|l - d| <= 4} p(l)`, in [0, 1]
//! ([`DEFAULT_MEASURE`]). It comes from the same softmax as the disparity, in the same pass
//! ([`crate::net::regression::regress_confidence`]), so it costs no second forward, and it
//! includes the hint prior where guidance put one. The measure and its radius were chosen on
//! synthetic scenes, then measured on Motorcycle (`docs/results/confidence/`).

use super::{HintGuidance, StereoModel};
use crate::error::{Error, Result};
use crate::io::confidence::Confidence;
use crate::io::disparity::Disparity;
use crate::io::image::RgbImage;
pub use crate::net::regression::ConfidenceMeasure;

/// The confidence of the product: the mass within 4 px of the estimate (see the module
/// documentation for how it was chosen).
pub const DEFAULT_MEASURE: ConfidenceMeasure = ConfidenceMeasure::Mass { radius: 4.0 };

/// A disparity map and the network's confidence in each of its pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct Prediction {
    /// Disparity of the left view (px).
    pub disparity: Disparity,
    /// Confidence in [0, 1], same size.
    pub confidence: Confidence,
}

impl StereoModel {
    /// [`StereoModel::predict_with_confidence`] with [`DEFAULT_MEASURE`].
    pub fn predict_confident(
        &self,
        left: &RgbImage,
        right: &RgbImage,
        guided: Option<HintGuidance<'_>>,
    ) -> Result<Prediction> {
        self.predict_with_confidence(left, right, guided, DEFAULT_MEASURE)
    }
}

/// Checks a confidence measure: a [`ConfidenceMeasure::Mass`] radius finite and >= 0 px.
pub fn check_measure(measure: ConfidenceMeasure) -> Result<()> {
    match measure {
        ConfidenceMeasure::Mass { radius } if !(radius.is_finite() && radius >= 0.0) => {
            Err(Error::invalid(
                "confidence radius",
                format!("{radius} (must be finite and >= 0 px)"),
            ))
        }
        _ => Ok(()),
    }
}

/// Checks a confidence threshold: in [0, 1].
pub fn check_min_confidence(min: f32) -> Result<()> {
    if (0.0..=1.0).contains(&min) {
        Ok(())
    } else {
        Err(Error::invalid(
            "minimum confidence",
            format!("{min} (must be in [0, 1])"),
        ))
    }
}

/// `disp` with every pixel whose confidence is below `min` invalid (NaN, as the left-right
/// check marks them: 0 in the KITTI PNG, inf in the PFM, no point in the PLY); returns it and
/// the number of pixels it invalidated (pixels already invalid are not counted).
pub fn confidence_filter(
    disp: &Disparity,
    confidence: &Confidence,
    min: f32,
) -> Result<(Disparity, usize)> {
    if (disp.width, disp.height) != (confidence.width, confidence.height) {
        return Err(Error::sizes(
            "confidence filter",
            ("disparity", disp.width, disp.height),
            ("confidence", confidence.width, confidence.height),
        ));
    }
    check_min_confidence(min)?;
    let mut out = disp.clone();
    let mut dropped = 0;
    for (d, &c) in out.data.iter_mut().zip(&confidence.data) {
        if Disparity::is_valid(*d) && c < min {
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
    fn the_filter_drops_pixels_below_the_threshold_and_checks_its_inputs() {
        let d = Disparity::new(2, 2, vec![1.0, 2.0, f32::NAN, 4.0]).unwrap();
        let c = Confidence::new(2, 2, vec![0.9, 0.2, 0.1, 0.5]).unwrap();
        let (kept, dropped) = confidence_filter(&d, &c, 0.5).unwrap();
        assert_eq!(dropped, 1, "the NaN pixel was invalid already");
        assert_eq!(kept.data[0], 1.0);
        assert!(kept.data[1].is_nan() && kept.data[2].is_nan());
        assert_eq!(kept.data[3], 4.0, "0.5 is not below 0.5");
        assert_eq!(confidence_filter(&d, &c, 0.0).unwrap().1, 0);
        let e = confidence_filter(&d, &c, 1.5).unwrap_err().to_string();
        assert!(e.contains("1.5") && e.contains("[0, 1]"), "{e}");
        let small = Confidence::new(1, 1, vec![1.0]).unwrap();
        let e = confidence_filter(&d, &small, 0.5).unwrap_err().to_string();
        assert!(e.contains("2x2") && e.contains("1x1"), "{e}");
        let mass = |radius| ConfidenceMeasure::Mass { radius };
        let e = check_measure(mass(-1.0)).unwrap_err().to_string();
        assert!(e.contains("-1") && e.contains(">= 0"), "{e}");
        assert!(check_measure(mass(f32::NAN)).is_err());
        assert!(check_measure(mass(0.0)).is_ok() && check_measure(ConfidenceMeasure::Peak).is_ok());
    }
}
