//! Steady video: the previous frame's confident disparities as weak hints for the next frame
//! of a sequence, through the hint prior (`guidance::prior`) and its consistency check.
//!
//! Frame-by-frame inference flickers where the matching cost is flat (weak texture,
//! repetition): nothing ties one frame's guess to the next. A weak prior at the previous
//! frame's answer decides exactly there and nowhere else: the prior moves the output only
//! where the network's own logit gap is below `T λ` (module `guidance::prior`), so where the
//! images are clear, and on moving objects whose disparity changed, the network keeps its own
//! answer; the consistency check also drops previous-frame hints that disagree with the
//! hints around them (an object that moved into the background's place).
//!
//! Decision (ours): hints at the pixels of a `stride`-px grid whose previous confidence is at
//! least `min_confidence`, without motion compensation (the pixel's own previous disparity;
//! on a surface a small motion leaves it nearly unchanged, at depth edges the check and the
//! confidence filter keep the wrong ones out). With the user's hints: those are kept as they
//! are, and previous-frame hints are added only farther than `stride` px from every one of
//! them; the prior is then the user's hints' (one prior per forward); without user hints the
//! prior's log-odds are set to `logit` (weak). The values are measured in
//! `examples/temporal.rs` on generated sequences.
//!
//! [`Stream`] is the sequence loop every caller runs (`infer --sequence`, `bench --stream`,
//! the example): one model, the previous frame kept, its hints made for the next frame; with
//! [`BandChoice::Auto`] the band then comes from them too (source `previous_frame`), so a
//! sequence without sensor hints searches a band from its second frame on.

use crate::error::{Error, Result};
use crate::guidance::{Guidance, GuidanceConfig, SparseHints};
use crate::inference::band::{BandChoice, BandSource};
use crate::inference::confidence::DEFAULT_MEASURE;
use crate::inference::{Estimate, HintGuidance, StereoModel};
use crate::io::confidence::Confidence;
use crate::io::disparity::Disparity;
use crate::io::image::RgbImage;
use crate::net::regression::ConfidenceMeasure;

/// The settings of the temporal prior.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct TemporalPrior {
    /// Previous-frame pixels below this confidence give no hint.
    pub min_confidence: f32,
    /// Grid step of the previous-frame hints, px.
    pub stride: usize,
    /// Log-odds `λ` of the prior from previous-frame hints alone (weaker than a sensor's).
    pub logit: f64,
}

impl Default for TemporalPrior {
    fn default() -> Self {
        Self {
            min_confidence: 0.5,
            stride: 4,
            logit: 4.0,
        }
    }
}

impl TemporalPrior {
    /// Checks the settings: a confidence in [0, 1], a stride >= 1, log-odds > 0.
    pub fn validate(&self) -> Result<()> {
        if !(0.0..=1.0).contains(&self.min_confidence) {
            return Err(Error::invalid(
                "temporal prior",
                format!("min confidence {} is not in [0, 1]", self.min_confidence),
            ));
        }
        if self.stride == 0 {
            return Err(Error::invalid("temporal prior", "stride 0"));
        }
        if !(self.logit.is_finite() && self.logit > 0.0) {
            return Err(Error::invalid(
                "temporal prior",
                format!("log-odds {} must be > 0", self.logit),
            ));
        }
        Ok(())
    }

    /// The hints of the next frame: `user` hints (if any) as they are, plus the previous
    /// frame's disparity at the grid pixels with enough confidence, valid (finite, > 0) and
    /// farther than `stride` px from every user hint.
    pub fn hints(
        &self,
        previous: &Disparity,
        confidence: &Confidence,
        user: Option<&SparseHints>,
    ) -> Result<SparseHints> {
        let (w, h) = (previous.width, previous.height);
        if (confidence.width, confidence.height) != (w, h) {
            return Err(Error::sizes(
                "temporal prior",
                ("previous disparity", w, h),
                ("its confidence", confidence.width, confidence.height),
            ));
        }
        let mut out = match user {
            Some(u) => {
                u.check_size(w, h)?;
                u.clone()
            }
            None => SparseHints::empty(w, h),
        };
        // Pixels within `stride` px (Chebyshev) of a user hint.
        let near_user = user.map(|u| {
            let r = self.stride;
            let mut near = vec![false; w * h];
            for hint in u.list() {
                for y in hint.y.saturating_sub(r)..(hint.y + r + 1).min(h) {
                    near[y * w + hint.x.saturating_sub(r)..y * w + (hint.x + r + 1).min(w)]
                        .fill(true);
                }
            }
            near
        });
        for y in (0..h).step_by(self.stride) {
            for x in (0..w).step_by(self.stride) {
                let i = y * w + x;
                let d = previous.data[i];
                if d.is_finite()
                    && d > 0.0
                    && confidence.data[i] >= self.min_confidence
                    && near_user.as_ref().is_none_or(|n| !n[i])
                    && out.data[i] == 0.0
                {
                    out.data[i] = d;
                }
            }
        }
        Ok(out)
    }

    /// The guidance for a frame: `base` (the user's hints' guidance) when there are user
    /// hints, else `base` with the prior's log-odds set to [`TemporalPrior::logit`].
    pub fn guidance(&self, base: &GuidanceConfig, user_hints: bool) -> GuidanceConfig {
        if user_hints {
            base.clone()
        } else {
            GuidanceConfig {
                prior_logit: Some(self.logit),
                ..base.clone()
            }
        }
    }
}

/// Frames of one sequence through one model (module documentation): with a
/// [`TemporalPrior`] each frame's confident disparities become weak hints of the next.
pub struct Stream {
    /// The prior and the guidance its hints get when there are no user hints.
    prior: Option<(TemporalPrior, Guidance)>,
    previous: Option<(Disparity, Confidence)>,
}

/// One frame of a [`Stream`].
pub struct StreamFrame {
    /// The prediction, its confidence and its band.
    pub estimate: Estimate,
    /// How many hints the previous frame gave this one (user hints included), when it did.
    pub temporal_hints: Option<usize>,
}

impl Stream {
    /// A stream through `model`; `prior`: the temporal prior and the guidance settings its
    /// hints use on frames without hints of their own (`base` with the prior's weak
    /// log-odds, [`TemporalPrior::guidance`]; a frame with user hints takes theirs).
    /// `None`: frame by frame.
    pub fn new(
        model: &StereoModel,
        prior: Option<(TemporalPrior, &GuidanceConfig)>,
    ) -> Result<Self> {
        let prior = match prior {
            Some((t, base)) => {
                t.validate()?;
                Some((t, model.guidance(t.guidance(base, false))?))
            }
            None => None,
        };
        Ok(Self {
            prior,
            previous: None,
        })
    }

    /// The next frame through `model` (the one the stream was made with: its guidance
    /// layer): `user` hints (if any) and, with a prior, the previous frame's, over the band
    /// `choice` picks. With a prior the confidence is always measured (`measure`,
    /// else [`DEFAULT_MEASURE`]): the next frame's hints need it. The prediction is kept
    /// for the next frame ([`Stream::remember`] replaces it, e.g. once filtered).
    pub fn next(
        &mut self,
        model: &StereoModel,
        left: &RgbImage,
        right: &RgbImage,
        user: Option<HintGuidance<'_>>,
        measure: Option<ConfidenceMeasure>,
        choice: BandChoice,
    ) -> Result<StreamFrame> {
        let temporal_hints = match (&self.prior, &self.previous) {
            (Some((t, _)), Some((d, c))) if (d.width, d.height) == (left.width, left.height) => {
                Some(t.hints(d, c, user.map(|u| u.hints))?)
            }
            _ => None,
        };
        let guided = match (&temporal_hints, &self.prior) {
            (Some(hints), Some((_, own))) => Some(HintGuidance {
                hints,
                guidance: user.map_or(own, |u| u.guidance),
            }),
            _ => user,
        };
        let measure = match self.prior {
            Some(_) => Some(measure.unwrap_or(DEFAULT_MEASURE)),
            None => measure,
        };
        let mut estimate = model.estimate(left, right, guided, measure, choice)?;
        if temporal_hints.is_some() && user.is_none() && estimate.band.source == BandSource::Hints {
            estimate.band.source = BandSource::PreviousFrame;
        }
        if self.prior.is_some() {
            let confidence = estimate.confidence.clone().ok_or_else(|| {
                Error::invalid("temporal prior", "the frame's confidence was not computed")
            })?;
            self.previous = Some((estimate.disparity.clone(), confidence));
        }
        Ok(StreamFrame {
            estimate,
            temporal_hints: temporal_hints.map(|h| h.count()),
        })
    }

    /// Keeps `disparity` (e.g. after a confidence filter or a left-right check: the pixels
    /// it dropped give no hint) as the previous frame, with a prior; without one, nothing.
    pub fn remember(&mut self, disparity: Disparity, confidence: Confidence) {
        if self.prior.is_some() {
            self.previous = Some((disparity, confidence));
        }
    }

    /// Forgets the previous frame (a frame skipped or not computed gives the next no prior).
    pub fn forget(&mut self) {
        self.previous = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hints_come_from_confident_grid_pixels_away_from_the_users() {
        let (w, h) = (12, 8);
        let prev = Disparity::new(w, h, (0..w * h).map(|i| 10.0 + i as f32).collect()).unwrap();
        let mut conf = Confidence {
            width: w,
            height: h,
            data: vec![0.9; w * h],
        };
        conf.data[4] = 0.1; // (4, 0): not confident
        let t = TemporalPrior {
            min_confidence: 0.5,
            stride: 4,
            logit: 3.0,
        };
        let alone = t.hints(&prev, &conf, None).unwrap();
        let kept: Vec<usize> = (0..w * h).filter(|&i| alone.data[i] > 0.0).collect();
        // Grid (0|4|8, 0|4): six pixels, (4, 0) not confident.
        assert_eq!(kept, vec![0, 8, 48, 52, 56]);
        assert_eq!(alone.data[52], prev.data[52]);
        let mut user = SparseHints::empty(w, h);
        user.data[5 * w + 9] = 3.0; // (9, 5): within 4 px of (8, 4)
        let both = t.hints(&prev, &conf, Some(&user)).unwrap();
        let kept: Vec<usize> = (0..w * h).filter(|&i| both.data[i] > 0.0).collect();
        assert_eq!(kept, vec![0, 8, 48, 52, 5 * w + 9]);
        assert_eq!(both.data[5 * w + 9], 3.0);
        // Guidance: weak log-odds only without user hints.
        let base = GuidanceConfig::new().with_prior_logit(Some(20.0));
        assert_eq!(t.guidance(&base, false).prior_logit, Some(3.0));
        assert_eq!(t.guidance(&base, true).prior_logit, Some(20.0));
        assert!(TemporalPrior { stride: 0, ..t }.validate().is_err());
        assert!(TemporalPrior { logit: 0.0, ..t }.validate().is_err());
        let small = Confidence {
            width: 3,
            height: 3,
            data: vec![1.0; 9],
        };
        let e = t.hints(&prev, &small, None).unwrap_err().to_string();
        assert!(e.contains("12x8") && e.contains("3x3"), "{e}");
    }
}
