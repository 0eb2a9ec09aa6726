//! Disparity error metrics over pixels with valid ground truth (SPEC §4).

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::io::disparity::Disparity;

/// Errors of a prediction against ground truth.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    /// Mean absolute error in pixels (EPE / "Avg PX").
    pub epe: f64,
    /// Fraction of pixels with |err| >= 1.
    pub bad1: f64,
    /// Fraction of pixels with |err| >= 2.
    pub bad2: f64,
    /// Fraction of pixels with |err| >= 3.
    pub bad3: f64,
    /// Fraction of pixels with |err| >= 4 (the paper's tables report >4 and >5).
    #[serde(default)]
    pub bad4: f64,
    /// Fraction of pixels with |err| >= 5.
    #[serde(default)]
    pub bad5: f64,
    /// KITTI D1: fraction with |err| > 3 and |err| > 5 % of the ground truth.
    pub d1: f64,
    /// Number of pixels with valid ground truth that were evaluated.
    pub valid_px: usize,
}

/// Computes [`Metrics`] of `pred` against `gt` over pixels where `gt` is valid (finite, > 0)
/// and `mask` (when given) is true.
pub fn evaluate(pred: &Disparity, gt: &Disparity, mask: Option<&[bool]>) -> Result<Metrics> {
    if (pred.width, pred.height) != (gt.width, gt.height) {
        return Err(Error::invalid(
            "ground truth",
            format!(
                "size {}x{} differs from the prediction {}x{}",
                gt.width, gt.height, pred.width, pred.height
            ),
        ));
    }
    let (mut n, mut sum, mut d1) = (0usize, 0f64, 0usize);
    let mut bad = [0usize; 5];
    for (i, (&p, &g)) in pred.data.iter().zip(&gt.data).enumerate() {
        if !Disparity::is_valid(g) || mask.is_some_and(|m| !m[i]) {
            continue;
        }
        let e = (p as f64 - g as f64).abs();
        n += 1;
        sum += e;
        for (t, b) in bad.iter_mut().enumerate() {
            *b += (e >= (t + 1) as f64) as usize;
        }
        d1 += (e > 3.0 && e > 0.05 * g as f64) as usize;
    }
    if n == 0 {
        return Err(Error::invalid(
            "ground truth",
            "no pixel with valid ground truth",
        ));
    }
    let f = |c: usize| c as f64 / n as f64;
    Ok(Metrics {
        epe: sum / n as f64,
        bad1: f(bad[0]),
        bad2: f(bad[1]),
        bad3: f(bad[2]),
        bad4: f(bad[3]),
        bad5: f(bad[4]),
        d1: f(d1),
        valid_px: n,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metrics_count_thresholds_and_skip_invalid() {
        let gt = Disparity::new(5, 1, vec![10.0, 10.0, 100.0, f32::NAN, 10.0]).unwrap();
        let pred = Disparity::new(5, 1, vec![10.5, 12.0, 104.0, 0.0, 13.5]).unwrap();
        let m = evaluate(&pred, &gt, None).unwrap();
        assert_eq!(m.valid_px, 4);
        assert!((m.epe - (0.5 + 2.0 + 4.0 + 3.5) / 4.0).abs() < 1e-12);
        assert_eq!(m.bad1, 0.75);
        assert_eq!(m.bad2, 0.75);
        assert_eq!(m.bad3, 0.5);
        // 4.0 counts at >= 4, 3.5 does not; nothing reaches 5.
        assert_eq!(m.bad4, 0.25);
        assert_eq!(m.bad5, 0.0);
        // 4 px at gt 100 is under 5 %, 3.5 px at gt 10 is over: one D1 outlier.
        assert_eq!(m.d1, 0.25);
    }

    #[test]
    fn size_mismatch_is_an_error() {
        let gt = Disparity::new(2, 1, vec![1.0, 1.0]).unwrap();
        let pred = Disparity::new(1, 2, vec![1.0, 1.0]).unwrap();
        assert!(evaluate(&pred, &gt, None)
            .unwrap_err()
            .to_string()
            .contains("differs"));
    }
}
