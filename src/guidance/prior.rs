//! The hint prior on the matching cost before the soft-argmin (beyond the paper): guidance at
//! a second place in the network.
//!
//! The concatenation-volume modulation (`enhancement`) only *suggests* a level to the 3-D
//! aggregation, and a network trained that way reads a small part of what the hints carry
//! (Motorcycle, 5 % hints: the expanded hints alone have EPE 0.19 px over the region, the
//! guided network 1.09). Pasting the expanded hints over the output uses all of it but has
//! no defence against a wrong hint. The prior does both, per output pixel, as a Bayesian
//! fusion of the network's disparity distribution `p(l)` (softmax of the upsampled cost)
//! with a robust likelihood of the hint `μ` that the expansion assigns to the pixel:
//!
//! `p'(l) ∝ p(l)^(1/T) · (1 + A · exp(-(l - μ)² / (2 σ²)))`, `ln A = λ - dist² / (2 v²)`,
//!
//! i.e. a Gaussian hint of width `σ` mixed with an outlier floor (the `1`): the logit of
//! level `l` becomes `cost(l) / T + softplus(ln A - (l - μ)² / (2 σ²))` (unchanged outside
//! every region). `λ` is the log-odds of "the hint is right" against the floor: where the
//! network's logit gap between its own mode and the hint's level is below `T · λ` the output
//! moves to the hint, sharpened by the network's own distribution; where the network is surer
//! than that (an outlier hint, a region that leaked across a depth edge) it keeps its answer.
//! The temperature `T` is there because PSMNet's distributions are far from calibrated: on
//! weakly textured generated scenes a network that is wrong by pixels still puts its mode tens
//! of logits above the true level. Measured there (`examples/tune_prior.rs --stage 1`, 4
//! scenes, clean 5 % hints, EPE inside the expanded region; paste 0.079): `T = 1` 0.79 / 0.24 /
//! 0.21 at log-odds 20 / 40 / 80, `T = 3` 0.12, `T = 10` 0.09. `dist` is the pixel's distance
//! to its hint (the expansion's), so confidence falls off away from the anchor. `σ`, `v` and
//! `dist` are full-resolution px; the output levels are full-resolution disparities, so `μ`
//! is the hint itself. Softplus keeps the term finite for any `λ`.
//!
//! The term is added to the logits inside the fused regression
//! ([`crate::net::regression::regress_with_prior`]) and in the differentiable composition
//! (other backends); gradients reach the cost volume through the posterior.

use crate::error::{check_number, Bound, Result};
use crate::guidance::fields::GuidanceFields;

/// `ln` of the largest term the kernels leave out (softplus(x) < 1e-8 for x below this):
/// levels farther than the radius where the term falls below it are skipped.
const NEGLIGIBLE_LN: f32 = -18.42;

/// `ln(1 + e^x)`, without overflow for large `x`.
#[inline]
pub(crate) fn softplus(x: f32) -> f32 {
    if x > 15.0 {
        x + (-x).exp()
    } else {
        x.exp().ln_1p()
    }
}

/// Resolved prior parameters (full-resolution px).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct PriorParams {
    /// Log-odds `λ` of a level at the hint against the outlier floor; 0 turns the prior off.
    pub logit: f64,
    /// Width `σ` of the hint's Gaussian in px.
    pub width: f64,
    /// Distance scale `v` in px: the log-odds fall by `dist² / (2 v²)`.
    pub dist: f64,
    /// Temperature `T` of the network's distribution at pixels with a prior.
    pub temp: f64,
}

impl PriorParams {
    /// Checks the parameters: log-odds finite and >= 0; width, distance scale and
    /// temperature finite and > 0.
    pub fn validate(&self) -> Result<()> {
        check_number(
            "guidance parameter prior_logit",
            self.logit,
            Bound::NonNegative,
        )?;
        for (name, v) in [
            ("prior_width", self.width),
            ("prior_dist", self.dist),
            ("prior_temp", self.temp),
        ] {
            check_number(&format!("guidance parameter {name}"), v, Bound::Positive)?;
        }
        Ok(())
    }

    /// Whether the prior does anything.
    pub fn active(&self) -> bool {
        self.logit > 0.0
    }
}

/// The prior's wide layer of a batch: its expansion (one per image, padded like the first
/// layer's), its log-odds and its distance scale in px.
#[derive(Debug, Clone, Copy)]
pub struct WideLayer<'a> {
    /// The wide expansion of each image of the batch.
    pub fields: &'a [GuidanceFields],
    /// Log-odds of a level at the hint against the outlier floor (below the first layer's).
    pub logit: f64,
    /// Distance scale in px: the log-odds fall by `d² / (2 dist²)`, `d` the pixel's distance
    /// to its hint.
    pub dist: f64,
}

/// The per-pixel prior of a batch on the padded full-resolution grid `[B, H, W]`: the hint
/// disparity `μ` and the log-gain `ln A` of each pixel (`-inf`: no prior), and the common
/// width `σ` and temperature `T`.
#[derive(Debug, Clone, PartialEq)]
pub struct HintPrior {
    /// Batch size.
    pub batch: usize,
    /// Padded height.
    pub height: usize,
    /// Padded width.
    pub width: usize,
    /// Hint disparity per pixel (full-resolution px), `[B, H, W]` row-major.
    pub mu: Vec<f32>,
    /// `ln A` per pixel, `-inf` outside every region.
    pub log_gain: Vec<f32>,
    /// Gaussian width `σ` in px.
    pub sigma: f32,
    /// Per-pixel `σ` (`[B, H, W]`) where some pixels have their own
    /// (weakly textured pixels: `GuidanceConfig::prior_noise_weak`); empty: `sigma` everywhere.
    pub sigma_px: Vec<f32>,
    /// Temperature `T` of the network's logits at pixels with a prior.
    pub temp: f32,
}

impl HintPrior {
    /// The prior of a batch from its full-resolution guidance fields (already padded like
    /// the images), or `None` when the prior is off or no pixel is guided. `wide`: a second,
    /// wider expansion (larger colour threshold and arms: the "wide layer") whose pixels
    /// outside the first expansion get a weaker prior: log-odds `logit` instead of `λ`,
    /// falling with the distance to the pixel's hint on a scale `dist` of its own (px)
    /// instead of `v`. Pixels that neither expansion reaches keep the network's output.
    pub fn from_layers(
        fields: &[GuidanceFields],
        wide: Option<WideLayer<'_>>,
        p: &PriorParams,
    ) -> Option<Self> {
        if !p.active() || fields.is_empty() {
            return None;
        }
        let (h, w) = (fields[0].height, fields[0].width);
        let inv2v2 = 1.0 / (2.0 * p.dist * p.dist);
        let mut mu = Vec::with_capacity(fields.len() * h * w);
        let mut log_gain = Vec::with_capacity(fields.len() * h * w);
        for (b, f) in fields.iter().enumerate() {
            assert_eq!(
                (f.height, f.width),
                (h, w),
                "fields of one batch share a size"
            );
            let wf = wide.map(|l| (&l.fields[b], l.logit, 1.0 / (2.0 * l.dist * l.dist)));
            for (i, (&d, &d2)) in f.disp.iter().zip(&f.dist2).enumerate() {
                let (d, d2, logit, inv2v2) = match wf {
                    _ if f.in_region(i) => (d, d2, p.logit, inv2v2),
                    Some((wf, logit, wide_inv2v2)) if wf.in_region(i) => {
                        (wf.disp[i], wf.dist2[i], logit, wide_inv2v2)
                    }
                    _ => {
                        mu.push(0.0);
                        log_gain.push(f32::NEG_INFINITY);
                        continue;
                    }
                };
                mu.push(d);
                log_gain.push((logit - d2 as f64 * inv2v2) as f32);
            }
        }
        let prior = Self {
            batch: fields.len(),
            height: h,
            width: w,
            mu,
            log_gain,
            sigma: p.width as f32,
            sigma_px: Vec::new(),
            temp: p.temp as f32,
        };
        (prior.guided_px() > 0).then_some(prior)
    }

    /// One batch from per-image priors of `h x w` pixels (`None`: that image has none), or
    /// `None` when no image has one. Width and temperature are the first prior's (a batch
    /// shares its configuration).
    pub fn stack(items: Vec<Option<HintPrior>>, h: usize, w: usize) -> Option<Self> {
        let first = items.iter().flatten().next()?;
        let (sigma, temp) = (first.sigma, first.temp);
        let batch = items.len();
        let own_sigma = items.iter().flatten().any(|p| !p.sigma_px.is_empty());
        let (mut mu, mut log_gain) = (Vec::with_capacity(batch * h * w), Vec::new());
        let mut sigma_px = Vec::new();
        for p in &items {
            match p {
                Some(p) => {
                    assert_eq!(
                        (p.batch, p.height, p.width),
                        (1, h, w),
                        "one image of h x w"
                    );
                    mu.extend_from_slice(&p.mu);
                    log_gain.extend_from_slice(&p.log_gain);
                    if own_sigma {
                        sigma_px.extend((0..h * w).map(|i| p.sigma_at(i)));
                    }
                }
                None => {
                    mu.extend(std::iter::repeat_n(0.0, h * w));
                    log_gain.extend(std::iter::repeat_n(f32::NEG_INFINITY, h * w));
                    if own_sigma {
                        sigma_px.extend(std::iter::repeat_n(sigma, h * w));
                    }
                }
            }
        }
        Some(Self {
            batch,
            height: h,
            width: w,
            mu,
            log_gain,
            sigma,
            sigma_px,
            temp,
        })
    }

    /// This prior with width `sigma` at the pixels `at` picks (by index into `[B, H, W]`):
    /// weakly textured pixels, where stereo is blind, take a narrower one
    /// (`GuidanceConfig::prior_noise_weak`).
    pub(crate) fn with_sigma_where(mut self, sigma: f32, at: impl Fn(usize) -> bool) -> Self {
        let n = self.mu.len();
        let base = self.sigma;
        self.sigma_px = (0..n).map(|i| if at(i) { sigma } else { base }).collect();
        self
    }

    /// The Gaussian width `σ` at pixel `i`.
    #[inline]
    pub fn sigma_at(&self, i: usize) -> f32 {
        if self.sigma_px.is_empty() {
            self.sigma
        } else {
            self.sigma_px[i]
        }
    }

    /// Whether pixel `i` has a prior (its term is not negligible somewhere).
    #[inline]
    pub fn has_prior(&self, i: usize) -> bool {
        self.log_gain[i] > NEGLIGIBLE_LN
    }

    /// Number of pixels with a prior.
    pub fn guided_px(&self) -> usize {
        (0..self.log_gain.len())
            .filter(|&i| self.has_prior(i))
            .count()
    }

    /// The levels `lo..hi` (clamped to `levels`, the full-resolution levels of the volume or
    /// of a disparity band) where pixel `i`'s term is not negligible, with `μ`, `ln A` and `σ`;
    /// `None` where the pixel has no prior (its logits are then left as they are,
    /// temperature included).
    #[inline]
    pub(crate) fn span(
        &self,
        i: usize,
        levels: std::ops::Range<usize>,
    ) -> Option<(usize, usize, f32, f32, f32)> {
        if !self.has_prior(i) {
            return None;
        }
        let (mu, lg, sigma) = (self.mu[i], self.log_gain[i], self.sigma_at(i));
        // softplus(ln A - z²/2) < 1e-8 beyond z = sqrt(2 (ln A - NEGLIGIBLE_LN)).
        let r = (2.0 * (lg - NEGLIGIBLE_LN)).sqrt() * sigma;
        let (first, end) = (levels.start as f32, levels.end as f32);
        let lo = (mu - r).floor().clamp(first, end) as usize;
        let hi = ((mu + r).ceil() + 1.0).clamp(first, end) as usize;
        Some((lo, hi, mu, lg, sigma))
    }

    /// The logit term `softplus(ln A - (l - μ)² / (2 σ²))` of level `l`.
    #[inline]
    pub(crate) fn term(level: usize, mu: f32, log_gain: f32, sigma: f32) -> f32 {
        let z = level as f32 - mu;
        softplus(log_gain - (z * z) / (2.0 * sigma * sigma))
    }

    /// The dense term `[B, levels.len(), H, W]` over full-resolution levels `levels` and the
    /// per-pixel factor on the cost `[B, 1, H, W]` (`1 / T` with a prior, 1 without), for the
    /// differentiable composition on backends without the fused regression.
    pub fn dense(&self, range: std::ops::Range<usize>) -> (Vec<f32>, Vec<f32>) {
        let (first, levels) = (range.start, range.len());
        let plane = self.height * self.width;
        let mut out = vec![0f32; self.batch * levels * plane];
        let mut scale = vec![1f32; self.batch * plane];
        for b in 0..self.batch {
            for p in 0..plane {
                let i = b * plane + p;
                if let Some((lo, hi, mu, lg, sigma)) = self.span(i, range.clone()) {
                    scale[i] = 1.0 / self.temp;
                    for l in lo..hi {
                        out[(b * levels + l - first) * plane + p] = Self::term(l, mu, lg, sigma);
                    }
                }
            }
        }
        (out, scale)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fields() -> GuidanceFields {
        let mut f = GuidanceFields::empty(4, 2);
        f.disp[1] = 10.0;
        f.dist2[1] = 0;
        f.disp[6] = 20.5;
        f.dist2[6] = 9;
        f
    }

    fn params(logit: f64) -> PriorParams {
        PriorParams {
            logit,
            width: 1.5,
            dist: 3.0,
            temp: 2.0,
        }
    }

    #[test]
    fn log_gain_falls_with_distance_and_is_absent_outside_regions() {
        let prior =
            HintPrior::from_layers(&[fields()], None, &params(40.0)).expect("guided pixels");
        assert_eq!(prior.guided_px(), 2);
        assert_eq!(prior.log_gain[1], 40.0);
        // dist² = 9, v = 3: 40 - 9 / 18.
        assert!((prior.log_gain[6] - 39.5).abs() < 1e-5);
        assert!(!prior.has_prior(0));
        assert!(
            HintPrior::from_layers(&[fields()], None, &params(0.0)).is_none(),
            "off"
        );
    }

    #[test]
    fn the_wide_layer_fills_only_pixels_the_first_expansion_misses() {
        let mut wide = GuidanceFields::empty(4, 2);
        wide.disp[1] = 99.0; // under the first layer's pixel: the first layer wins
        wide.dist2[1] = 0;
        wide.disp[3] = 30.0;
        wide.dist2[3] = 4;
        let p = params(40.0);
        let layer = |dist| WideLayer {
            fields: std::slice::from_ref(&wide),
            logit: 8.0,
            dist,
        };
        let prior = HintPrior::from_layers(&[fields()], Some(layer(3.0)), &p).unwrap();
        assert_eq!(prior.guided_px(), 3);
        assert_eq!((prior.mu[1], prior.log_gain[1]), (10.0, 40.0));
        // dist² = 4, v = 3: 8 - 4 / 18.
        assert_eq!(prior.mu[3], 30.0);
        assert!((prior.log_gain[3] - (8.0 - 4.0 / 18.0)).abs() < 1e-5);
        assert!(!prior.has_prior(0));
        // Its own distance scale acts on its pixels only: dist² = 4, scale 1: 8 - 4 / 2;
        // the first layer's pixel at dist² = 9 keeps v = 3.
        let own = HintPrior::from_layers(&[fields()], Some(layer(1.0)), &p).unwrap();
        assert!((own.log_gain[3] - 6.0).abs() < 1e-5);
        assert_eq!(own.log_gain[6], prior.log_gain[6]);
        assert!((own.log_gain[6] - 39.5).abs() < 1e-5);
    }

    #[test]
    fn a_batch_stacks_images_and_leaves_the_unguided_ones_alone() {
        let one = HintPrior::from_layers(&[fields()], None, &params(40.0)).unwrap();
        let b = HintPrior::stack(vec![None, Some(one.clone())], 2, 4).unwrap();
        assert_eq!((b.batch, b.mu.len()), (2, 16));
        assert!((0..8).all(|i| !b.has_prior(i)));
        assert_eq!(&b.log_gain[8..], &one.log_gain[..]);
        assert!(HintPrior::stack(vec![None, None], 2, 4).is_none());
    }

    /// Pixels given their own width keep it through the span, the term and a batch; the
    /// others keep the prior's.
    #[test]
    fn a_narrower_width_where_picked() {
        let one = HintPrior::from_layers(&[fields()], None, &params(200.0)).unwrap();
        let narrow = one.clone().with_sigma_where(0.5, |i| i == 1);
        assert_eq!((narrow.sigma_at(1), narrow.sigma_at(6)), (0.5, 1.5));
        let (lo, hi, _, _, sigma) = narrow.span(1, 0..192).unwrap();
        let (wide_lo, wide_hi, _, _, _) = one.span(1, 0..192).unwrap();
        assert_eq!(sigma, 0.5);
        assert!(
            lo >= wide_lo && hi < wide_hi,
            "{lo}..{hi} within {wide_lo}..{wide_hi}"
        );
        // One level off the hint: the narrow term is lower by (1/0.5² - 1/1.5²) / 2.
        let (mu, lg) = (narrow.mu[1], narrow.log_gain[1]);
        let drop = HintPrior::term(11, mu, lg, 1.5) - HintPrior::term(11, mu, lg, 0.5);
        assert!((drop - (2.0 - 1.0 / 4.5)).abs() < 1e-3, "{drop}");
        let b = HintPrior::stack(vec![Some(one), Some(narrow)], 2, 4).unwrap();
        assert_eq!(b.sigma_px.len(), 16);
        assert_eq!(
            (b.sigma_at(1), b.sigma_at(8 + 1), b.sigma_at(8 + 6)),
            (1.5, 0.5, 1.5)
        );
    }

    #[test]
    fn span_covers_every_non_negligible_level_and_the_term_is_finite() {
        let prior = HintPrior::from_layers(&[fields()], None, &params(200.0)).unwrap();
        let (lo, hi, mu, lg, sigma) = prior.span(1, 0..192).unwrap();
        assert_eq!((mu, sigma), (10.0, 1.5));
        for l in 0..192 {
            let t = HintPrior::term(l, mu, lg, sigma);
            assert!(t.is_finite() && t >= 0.0, "level {l}: {t}");
            if l < lo || l >= hi {
                assert!(t < 1e-7, "level {l} outside {lo}..{hi} has term {t}");
            }
        }
        // At the hint the term is ln(1 + A) = softplus(200) ~ 200.
        assert!((HintPrior::term(10, mu, lg, sigma) - 200.0).abs() < 1e-3);
        assert!((softplus(0.0) - 2f32.ln()).abs() < 1e-6);
        // Clamped to the levels there are.
        let (_, hi, _, _, _) = prior.span(6, 0..22).unwrap();
        assert_eq!(hi, 22);
        assert!(prior.span(0, 0..192).is_none());
    }

    #[test]
    fn bad_parameters_are_errors_naming_them() {
        let e = params(-1.0).validate().unwrap_err().to_string();
        assert!(e.contains("prior_logit"), "{e}");
        let e = PriorParams {
            width: 0.0,
            ..params(1.0)
        }
        .validate()
        .unwrap_err()
        .to_string();
        assert!(e.contains("prior_width"), "{e}");
        let e = PriorParams {
            temp: f64::NAN,
            ..params(1.0)
        }
        .validate()
        .unwrap_err()
        .to_string();
        assert!(e.contains("prior_temp"), "{e}");
        params(30.0).validate().unwrap();
    }
}
