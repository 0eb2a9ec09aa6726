//! Whether a confidence map means something: the sparsification curve. Pixels are removed
//! from the least confident up, and the EPE of those kept is read at each fraction kept; a
//! useful confidence makes it fall as pixels go. The oracle removes pixels by their true
//! error, the best any confidence could do; the closer the two curves, the better.

use serde::Serialize;

use crate::error::{Error, Result};
use crate::io::confidence::Confidence;
use crate::io::disparity::Disparity;

/// The sparsification curve of one prediction, on the pixels with valid ground truth.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Sparsification {
    /// Fractions of the pixels kept, ascending, ending at 1.
    pub kept: Vec<f64>,
    /// EPE of the most confident pixels at each fraction kept.
    pub epe: Vec<f64>,
    /// EPE of the pixels with the smallest errors at each fraction kept (the oracle).
    pub oracle: Vec<f64>,
    /// Area under `epe` over the fraction kept (trapezoids from the first fraction to 1):
    /// lower is better.
    pub auc: f64,
    /// Area under `oracle`, the lower bound of `auc`.
    pub oracle_auc: f64,
    /// EPE of the most confident half of the pixels divided by the EPE of all of them.
    pub half_ratio: f64,
    /// Pixels with valid ground truth (and a finite prediction) the curve is over.
    pub pixels: usize,
}

/// The curve of `pred` and its `confidence` against `gt` at `steps` fractions kept
/// (`1/steps, 2/steps, .., 1`). Ties of confidence keep the pixel order, so the curve is
/// deterministic.
pub fn sparsification(
    pred: &Disparity,
    confidence: &Confidence,
    gt: &Disparity,
    steps: usize,
) -> Result<Sparsification> {
    for (what, w, h) in [
        ("confidence", confidence.width, confidence.height),
        ("ground truth", gt.width, gt.height),
    ] {
        if (w, h) != (pred.width, pred.height) {
            return Err(Error::sizes(
                "sparsification",
                ("the prediction", pred.width, pred.height),
                (what, w, h),
            ));
        }
    }
    if steps == 0 {
        return Err(Error::invalid("sparsification", "0 steps"));
    }
    // (error, confidence) of every scored pixel.
    let px: Vec<(f64, f32)> = pred
        .data
        .iter()
        .zip(&gt.data)
        .zip(&confidence.data)
        .filter(|((p, g), _)| Disparity::is_valid(**g) && p.is_finite())
        .map(|((&p, &g), &c)| ((p as f64 - g as f64).abs(), c))
        .collect();
    if px.is_empty() {
        return Err(Error::invalid(
            "sparsification",
            "no pixel with valid ground truth",
        ));
    }
    let by_conf: Vec<f64> = {
        let mut order: Vec<usize> = (0..px.len()).collect();
        order.sort_by(|&a, &b| px[b].1.total_cmp(&px[a].1));
        order.into_iter().map(|i| px[i].0).collect()
    };
    let mut by_err: Vec<f64> = px.iter().map(|p| p.0).collect();
    by_err.sort_by(f64::total_cmp);
    // The mean error of the first k of `errors`, for every k, from one pass of prefix sums.
    let means = |errors: Vec<f64>| -> Vec<f64> {
        let mut sum = 0.0;
        let prefix = errors.into_iter().map(|e| {
            sum += e;
            sum
        });
        prefix
            .enumerate()
            .map(|(i, s)| s / (i + 1) as f64)
            .collect()
    };
    let n = px.len();
    let at = |s: usize| ((s * n) as f64 / steps as f64).round().max(1.0) as usize - 1;
    let (conf_means, err_means) = (means(by_conf), means(by_err));
    let kept: Vec<f64> = (1..=steps).map(|s| s as f64 / steps as f64).collect();
    let epe: Vec<f64> = (1..=steps).map(|s| conf_means[at(s)]).collect();
    let oracle: Vec<f64> = (1..=steps).map(|s| err_means[at(s)]).collect();
    let (epe_half, epe_all) = (conf_means[n.div_ceil(2) - 1], conf_means[n - 1]);
    let area = |y: &[f64]| -> f64 {
        y.windows(2)
            .zip(kept.windows(2))
            .map(|(y, x)| 0.5 * (y[0] + y[1]) * (x[1] - x[0]))
            .sum()
    };
    Ok(Sparsification {
        auc: area(&epe),
        oracle_auc: area(&oracle),
        half_ratio: if epe_all > 0.0 {
            epe_half / epe_all
        } else {
            1.0
        },
        kept,
        epe,
        oracle,
        pixels: n,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_curve_orders_pixels_by_confidence_and_the_oracle_by_error() {
        // Four pixels, errors 4, 0, 2, 1 (one more without ground truth); the confidence
        // ranks them 2 > 0 > 3 > 1 (error 2, 4, 1, 0): a poor confidence.
        let gt = Disparity::new(5, 1, vec![10.0, 10.0, 10.0, 10.0, f32::NAN]).unwrap();
        let pred = Disparity::new(5, 1, vec![14.0, 10.0, 8.0, 11.0, 3.0]).unwrap();
        let conf = Confidence::new(5, 1, vec![0.8, 0.1, 0.9, 0.5, 1.0]).unwrap();
        let s = sparsification(&pred, &conf, &gt, 4).unwrap();
        assert_eq!(s.pixels, 4);
        assert_eq!(s.kept, vec![0.25, 0.5, 0.75, 1.0]);
        assert_eq!(s.epe, vec![2.0, 3.0, 7.0 / 3.0, 7.0 / 4.0]);
        assert_eq!(s.oracle, vec![0.0, 0.5, 1.0, 7.0 / 4.0]);
        assert!((s.half_ratio - 3.0 / 1.75).abs() < 1e-12);
        let trap = |y: &[f64]| 0.125 * (y[0] + 2.0 * y[1] + 2.0 * y[2] + y[3]);
        assert!((s.auc - trap(&s.epe)).abs() < 1e-12);
        assert!((s.oracle_auc - trap(&s.oracle)).abs() < 1e-12);
        assert!(s.oracle_auc < s.auc);
        // A confidence that ranks by the error is the oracle.
        let perfect = Confidence::new(5, 1, vec![0.0, 1.0, 0.4, 0.6, 0.0]).unwrap();
        let p = sparsification(&pred, &perfect, &gt, 4).unwrap();
        assert_eq!(p.epe, p.oracle);
        assert!(p.half_ratio < 0.3);
        let small = Confidence::new(1, 1, vec![1.0]).unwrap();
        let e = sparsification(&pred, &small, &gt, 4)
            .unwrap_err()
            .to_string();
        assert!(e.contains("5x1") && e.contains("1x1"), "{e}");
    }
}
