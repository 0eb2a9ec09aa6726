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
//! Decision (ours): hints at the pixels of a `stride`-px grid, each taking the previous
//! disparity where its 5 x 5 patch was in the previous left image (block matching within
//! `track_radius` px, `track`; flat patches stay put), when the confidence there is at
//! least `min_confidence`; at depth edges the check and the confidence filter keep the
//! wrong ones out. With the user's hints: those are kept as they
//! are, and previous-frame hints are added only farther than `stride` px from every one of
//! them; the prior is then the user's hints' (one prior per forward); without user hints the
//! prior's log-odds are set to `logit` (weak). The values are measured in
//! `examples/temporal.rs` on generated sequences.
//!
//! [`Stream`] is the sequence loop every caller runs (`infer --sequence`, `bench --stream`,
//! the example): one model, the previous frame kept, its hints made for the next frame (the
//! first frame's from its own first pass: [`TemporalPrior::warm_start`]); with
//! [`BandChoice::Auto`] the band then comes from them too (source `previous_frame`), so a
//! sequence without sensor hints searches a band from its second frame on.

use crate::error::{Error, Result};
use crate::guidance::{Guidance, GuidanceConfig, GuidanceMode, SparseHints};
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
    /// Grid step of the previous-frame hints, px. Decision: 4. Every 2nd pixel halves the
    /// flicker on 8 of 9 generated sequences instead of 5 (the pan of seeds 9000-9001 0.44x
    /// frame by frame against 0.52x) at an EPE 0.06-0.11 px higher (still below frame by
    /// frame), but its 4x hints made a 384x1248 stream frame slower than frame by frame
    /// (8.2-9.8 s against 6.9-7.7; `docs/results/temporal/smoothing.txt`,
    /// `docs/results/stream/`): `--temporal-stride 2` where steadiness matters more.
    pub stride: usize,
    /// Log-odds `λ` of the prior from previous-frame hints alone (weaker than a sensor's:
    /// the guided checkpoint's prior has 40). Decision: 12, measured with tracking on the
    /// generated sequences of two seeds (`docs/results/temporal/seeds2.txt`): EPE, moving
    /// objects' EPE and flicker lower than with 4 on all three kinds; 20 was no better on
    /// one seed. On two further scenes (`heldout.txt`) EPE and flicker lower again, but the
    /// moving objects' EPE of the sequence with both motions higher than frame by frame.
    pub logit: f64,
    /// Motion compensation: each grid pixel takes the previous disparity where its patch
    /// was in the previous left image, searched within this many px (`track`); 0: the
    /// pixel's own previous disparity. Decision: 6 px, measured on the generated sequences
    /// of `examples/temporal.rs` (camera pan up to 2.4 px a frame, objects 3 px, so up to
    /// 5.4 px together): 4 px (EPE, moving objects' EPE and flicker lower on all three kinds
    /// than without, `docs/results/temporal/guided_track4.txt`) let the moving objects of the
    /// sequence with both motions outrun it (their EPE 2.77 against 2.47 frame by frame on
    /// seeds 9002-9003; 2.28 with 6).
    pub track_radius: usize,
    /// Output smoothing: where a frame's disparity agrees within [`TemporalPrior::gate`] px
    /// with the previous frame's output where the pixel's patch was (`track`, as for the
    /// hints; confident there), the output is `smoothing * previous + (1 - smoothing) *
    /// this frame's`, a recursive average over the frames a surface point stays put in;
    /// elsewhere (a moving object's new disparity, an occlusion, a new surface) the frame's
    /// own. 0: off. The prior only decides where the cost is flat; this also steadies the
    /// sub-pixel wobble of confident pixels.
    pub smoothing: f32,
    /// Largest difference (px) between a frame's disparity and the tracked previous output
    /// that [`TemporalPrior::smoothing`] averages.
    pub gate: f32,
    /// Warm start: the first frame of a sequence (and the first after
    /// [`Stream::forget`]) runs twice, the second time with the first pass's confident
    /// disparities as its hints, as every later frame gets its predecessor's. Without it
    /// the first frame is the only one without the prior, and the change from it to the
    /// second frame was the largest of a sequence: on the generated sequences of
    /// `examples/temporal.rs` (seeds 9000-9005, 5 frames, three pairs of scenes) the first
    /// transition's flicker was 0.70-2.81x frame by frame's while later ones were
    /// 0.10-0.46x; with the warm start 0.17-0.54x and 0.04-0.26x, flicker over the
    /// sequences 0.11-0.28x instead of 0.34-0.74x, EPE lower on all nine
    /// (`docs/results/temporal/warm_start.txt`). Decision: on by default; costs one
    /// forward per sequence.
    pub warm_start: bool,
}

impl Default for TemporalPrior {
    fn default() -> Self {
        Self {
            min_confidence: 0.5,
            stride: 4,
            logit: 12.0,
            track_radius: 6,
            smoothing: 0.8,
            gate: 3.0,
            warm_start: true,
        }
    }
}

/// The consistency check's threshold (px) for the previous frame's hints when the
/// guidance sets none (the guided checkpoint records 3 too, and weights without a guidance
/// take its settings; the f^s checkpoint records no check): a hint farther than this from
/// its same-colour neighbours' robust plane is dropped. Decision, measured with the KITTI
/// weights and the prior's plain settings (before they took the guided checkpoint's) on
/// the generated sequences of seeds 9000-9001 (`examples/temporal.rs --weights
/// kitti2015`): without the check flicker 0.20-0.24x frame by frame but EPE 0.1-0.46 px
/// higher; with it 0.30-0.39x and EPE within -0.18..+0.18 px.
pub(crate) const TEMPORAL_REJECT: f64 = 3.0;

/// Half the side of the patches [`track`] compares (5 x 5 px).
const TRACK_PATCH: usize = 2;
/// A displacement wins over staying put only with a patch difference below this fraction
/// of staying put's: flat patches (weak texture), where every displacement matches about
/// as well, keep their own pixel.
const TRACK_GAIN: f32 = 0.8;

/// Grey values (mean of R, G and B) of `img`, row-major.
fn grey(img: &RgbImage) -> Vec<f32> {
    img.data
        .chunks_exact(3)
        .map(|p| (p[0] + p[1] + p[2]) / 3.0)
        .collect()
}

/// Where the surface point at pixel `(x, y)` of `cur` was in `prev` (both `w x h` grey):
/// the displacement within `radius` px whose 5 x 5 patch in `prev` differs least (sum of
/// absolute differences) from the one around `(x, y)` in `cur`, smaller displacements first
/// on ties, and no displacement unless it beats staying put by [`TRACK_GAIN`]. Pixels whose
/// patch does not fit stay put.
pub(crate) fn track(
    prev: &[f32],
    cur: &[f32],
    (w, h): (usize, usize),
    (x, y): (usize, usize),
    radius: usize,
) -> (usize, usize) {
    let p = TRACK_PATCH;
    if x < p || y < p || x + p >= w || y + p >= h {
        return (x, y);
    }
    let sad = |qx: usize, qy: usize| {
        let mut s = 0f32;
        for dy in 0..=2 * p {
            let (rc, rp) = ((y + dy - p) * w, (qy + dy - p) * w);
            for dx in 0..=2 * p {
                s += (cur[rc + x + dx - p] - prev[rp + qx + dx - p]).abs();
            }
        }
        s
    };
    let still = sad(x, y);
    let (mut best, mut at) = (still * TRACK_GAIN, (x, y));
    let r = radius as isize;
    for ring in 1..=r {
        for dy in -ring..=ring {
            for dx in -ring..=ring {
                if dx.abs().max(dy.abs()) != ring {
                    continue;
                }
                let (qx, qy) = (x as isize + dx, y as isize + dy);
                if qx < p as isize
                    || qy < p as isize
                    || qx as usize + p >= w
                    || qy as usize + p >= h
                {
                    continue;
                }
                let v = sad(qx as usize, qy as usize);
                if v < best {
                    (best, at) = (v, (qx as usize, qy as usize));
                }
            }
        }
    }
    at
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
        if !(0.0..1.0).contains(&self.smoothing) {
            return Err(Error::invalid(
                "temporal prior",
                format!("smoothing {} is not in [0, 1)", self.smoothing),
            ));
        }
        if !(self.gate.is_finite() && self.gate >= 0.0) {
            return Err(Error::invalid(
                "temporal prior",
                format!("smoothing gate {} px must be finite and >= 0", self.gate),
            ));
        }
        Ok(())
    }

    /// [`TemporalPrior::smoothing`] of `now` (this frame's disparity) towards `previous`
    /// (the previous output and its confidence), `(gb, gn)` the previous and this frame's
    /// left images in grey ([`grey`]), all of `now`'s size.
    fn smooth(
        &self,
        now: &mut Disparity,
        (previous, confidence): (&Disparity, &Confidence),
        (gb, gn): (&[f32], &[f32]),
    ) {
        use rayon::prelude::*;
        let (w, h) = (now.width, now.height);
        let a = self.smoothing;
        // Decision: one displacement per 2 x 2 block (tracked at its top-left pixel), a
        // quarter of the block matching; on the generated sequences of seeds 9000-9001 the
        // pan's flicker 0.182 per block against 0.187 per pixel with a sub-pixel refinement
        // (parabola through the patch differences, bilinear read; stride 2, track 6,
        // smoothing 0.8, gate 3), and the refinement alone 0.225 against 0.224 per pixel
        // without it (stride 4, track 4, smoothing 0.7, gate 2): not kept.
        now.data
            .par_chunks_mut(2 * w)
            .enumerate()
            .for_each(|(by, rows)| {
                for bx in 0..w.div_ceil(2) {
                    let (x0, y0) = (2 * bx, 2 * by);
                    let (px, py) = track(gb, gn, (w, h), (x0, y0), self.track_radius);
                    let (dx, dy) = (px as isize - x0 as isize, py as isize - y0 as isize);
                    for (r, row) in rows.chunks_mut(w).enumerate() {
                        let end = (x0 + 2).min(w);
                        for (x, d) in row.iter_mut().enumerate().take(end).skip(x0) {
                            let (qx, qy) = (x as isize + dx, (y0 + r) as isize + dy);
                            if qx < 0 || qy < 0 || qx >= w as isize || qy >= h as isize {
                                continue;
                            }
                            let j = qy as usize * w + qx as usize;
                            let p = previous.data[j];
                            if d.is_finite()
                                && p.is_finite()
                                && p > 0.0
                                && confidence.data[j] >= self.min_confidence
                                && (*d - p).abs() <= self.gate
                            {
                                *d = a * p + (1.0 - a) * *d;
                            }
                        }
                    }
                }
            });
    }

    /// The hints of the next frame: `user` hints (if any) as they are, plus the previous
    /// frame's disparity at the grid pixels with enough confidence, valid (finite, > 0) and
    /// farther than `stride` px from every user hint. With `images` (the previous and the
    /// current left image) and a [`TemporalPrior::track_radius`], each grid pixel reads the
    /// previous disparity and confidence where `track` finds its patch.
    pub fn hints(
        &self,
        previous: &Disparity,
        confidence: &Confidence,
        user: Option<&SparseHints>,
        images: Option<(&RgbImage, &RgbImage)>,
    ) -> Result<SparseHints> {
        let (w, h) = (previous.width, previous.height);
        let greys = match images {
            Some((before, now)) if self.track_radius > 0 => {
                for (what, img) in [("previous left image", before), ("left image", now)] {
                    if (img.width, img.height) != (w, h) {
                        return Err(Error::sizes(
                            "temporal prior",
                            ("previous disparity", w, h),
                            (what, img.width, img.height),
                        ));
                    }
                }
                Some((grey(before), grey(now)))
            }
            _ => None,
        };
        let greys = greys.as_ref().map(|(b, n)| (b.as_slice(), n.as_slice()));
        self.hints_tracked(previous, confidence, user, greys)
    }

    /// [`TemporalPrior::hints`] with the two left images already in grey ([`grey`], of the
    /// disparity's size): what [`Stream`] calls, which also smooths with them.
    fn hints_tracked(
        &self,
        previous: &Disparity,
        confidence: &Confidence,
        user: Option<&SparseHints>,
        greys: Option<(&[f32], &[f32])>,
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
                let (px, py) = match greys {
                    Some((b, n)) if self.track_radius > 0 => {
                        track(b, n, (w, h), (x, y), self.track_radius)
                    }
                    _ => (x, y),
                };
                let j = py * w + px;
                let d = previous.data[j];
                if d.is_finite()
                    && d > 0.0
                    && confidence.data[j] >= self.min_confidence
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
    /// hints, else `base` as the hint prior alone (mode `none`: nothing in the cost volume),
    /// its log-odds set to [`TemporalPrior::logit`], and the consistency check on
    /// (`TEMPORAL_REJECT`) unless `base` sets it.
    ///
    /// Decision: the previous frame's hints never enter the cost volume. With the official
    /// KITTI weights (the command line's default) the weights' recommended guidance is
    /// f^s in the volume, and there the network's own disparities, expanded along colour
    /// regions that cross depth edges, made a still real scene worse with every frame
    /// (Motorcycle twice, the second frame's EPE 2.97 against the first's 1.81, bad-3 22 %
    /// against 8 %) and the generated sequences of `examples/temporal.rs --weights
    /// kitti2015` too (EPE 17.5 against 10.3 frame by frame, flicker 3.0-4.6x); the prior
    /// alone (the guided checkpoint's settings, which these weights now take,
    /// `StereoModel::default_guidance`) improves the still scene, three frames 1.67 / 1.64
    /// / 1.64, and cuts the flicker to 0.19-0.37x (`docs/results/temporal/kitti_weights.txt`,
    /// `benches/still_scene.py`). The guided weights' own guidance is the prior alone
    /// already (their results are unchanged).
    pub fn guidance(&self, base: &GuidanceConfig, user_hints: bool) -> GuidanceConfig {
        if user_hints {
            base.clone()
        } else {
            GuidanceConfig {
                mode: GuidanceMode::None,
                prior_logit: Some(self.logit),
                reject: base.reject.or(Some(TEMPORAL_REJECT)),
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
    /// The previous frame's disparity, confidence and left image.
    previous: Option<(Disparity, Confidence, RgbImage)>,
}

/// One frame of a [`Stream`].
pub struct StreamFrame {
    /// The prediction, its confidence and its band.
    pub estimate: Estimate,
    /// How many hints the previous frame gave this one (user hints included), when it did;
    /// on a warm-started first frame, how many its first pass gave it.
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
    /// for the next frame ([`Stream::remember`] replaces its disparity, e.g. once filtered).
    pub fn next(
        &mut self,
        model: &StereoModel,
        left: &RgbImage,
        right: &RgbImage,
        user: Option<HintGuidance<'_>>,
        measure: Option<ConfidenceMeasure>,
        choice: BandChoice,
    ) -> Result<StreamFrame> {
        // The previous frame, when it can carry over (the same size), with both left images
        // in grey for the hints' and the smoothing's tracking.
        let carried = match (&self.prior, &self.previous) {
            (Some((t, _)), Some((d, c, before)))
                if (d.width, d.height) == (left.width, left.height)
                    && (before.width, before.height) == (left.width, left.height) =>
            {
                Some((t, d, c, grey(before), grey(left)))
            }
            _ => None,
        };
        let temporal_hints = match &carried {
            Some((t, d, c, gb, gn)) => {
                Some(t.hints_tracked(d, c, user.map(|u| u.hints), Some((gb, gn)))?)
            }
            None => None,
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
        // The previous frame's disparities are no sensor's hints, and merged with the user's
        // they cannot be told apart: a frame that carries them pins nothing (`pin`).
        let pin = model.pin && temporal_hints.is_none();
        let mut estimate = model.estimate_pinning(left, right, guided, measure, choice, pin)?;
        let mut temporal_hints = temporal_hints;
        if let (None, Some((t, own))) = (&carried, &self.prior) {
            if t.warm_start {
                // The first frame again, its first pass as its previous frame (the same
                // image: no tracking, no smoothing).
                let confidence = estimate.confidence.as_ref().ok_or_else(|| {
                    Error::invalid("temporal prior", "the frame's confidence was not computed")
                })?;
                let hints =
                    t.hints_tracked(&estimate.disparity, confidence, user.map(|u| u.hints), None)?;
                let guided = HintGuidance {
                    hints: &hints,
                    guidance: user.map_or(own, |u| u.guidance),
                };
                estimate =
                    model.estimate_pinning(left, right, Some(guided), measure, choice, false)?;
                if user.is_none() && estimate.band.source == BandSource::Hints {
                    estimate.band.source = BandSource::FirstPass;
                }
                temporal_hints = Some(hints);
            }
        }
        if let Some((t, d, c, gb, gn)) = &carried {
            if t.smoothing > 0.0 {
                t.smooth(&mut estimate.disparity, (d, c), (gb, gn));
            }
        }
        if carried.is_some() && user.is_none() && estimate.band.source == BandSource::Hints {
            estimate.band.source = BandSource::PreviousFrame;
        }
        if self.prior.is_some() {
            let confidence = estimate.confidence.clone().ok_or_else(|| {
                Error::invalid("temporal prior", "the frame's confidence was not computed")
            })?;
            self.previous = Some((estimate.disparity.clone(), confidence, left.clone()));
        }
        Ok(StreamFrame {
            estimate,
            temporal_hints: temporal_hints.map(|h| h.count()),
        })
    }

    /// Keeps `disparity`, the last frame's after a confidence filter or a left-right check
    /// (the pixels it dropped give no hint), as the previous frame's, with a prior; without
    /// one, nothing.
    pub fn remember(&mut self, disparity: Disparity) {
        if let Some((d, _, _)) = &mut self.previous {
            *d = disparity;
        }
    }

    /// Forgets the previous frame (a frame skipped or not computed gives the next no prior:
    /// the next is a first frame, warm-started when [`TemporalPrior::warm_start`] is on).
    pub fn forget(&mut self) {
        self.previous = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tracking_finds_where_a_textured_patch_was_and_leaves_flat_ones() {
        let (w, h) = (24, 16);
        // A texture that moved by (+2, +1) px from `before` to `now`.
        let tex = |x: usize, y: usize| {
            let v = (x as u64 * 73_856_093) ^ (y as u64 * 19_349_663);
            (v.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 54) as f32 / 1024.0
        };
        let before: Vec<f32> = (0..w * h).map(|i| tex(i % w + 64, i / w + 64)).collect();
        let now: Vec<f32> = (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                tex(x + 64 - 2, y + 64 - 1)
            })
            .collect();
        // Pixel (10, 8) now shows what was at (8, 7).
        assert_eq!(track(&before, &now, (w, h), (10, 8), 4), (8, 7));
        // Radius 0: no search.
        assert_eq!(track(&before, &now, (w, h), (10, 8), 0), (10, 8));
        // A flat image: every displacement matches as well as none.
        let flat = vec![0.5; w * h];
        assert_eq!(track(&flat, &flat, (w, h), (10, 8), 4), (10, 8));
        // A patch that does not fit stays put.
        assert_eq!(track(&before, &now, (w, h), (1, 8), 4), (1, 8));
    }

    #[test]
    fn smoothing_averages_with_the_tracked_previous_output_only_where_they_agree() {
        let (w, h) = (16, 12);
        // A textured still image: tracking keeps every pixel where it is.
        let img = RgbImage {
            width: w,
            height: h,
            data: (0..w * h * 3)
                .map(|i| ((i / 3) as u64 * 2_654_435_761 % 97) as f32 / 97.0)
                .collect(),
        };
        let previous = Disparity::new(w, h, vec![20.0; w * h]).unwrap();
        let mut confidence = Confidence {
            width: w,
            height: h,
            data: vec![0.9; w * h],
        };
        // (0, 0): the previous output is not trusted there.
        confidence.data[0] = 0.1;
        // This frame: 1 px off the previous output on the left half, 10 px (a moving object)
        // on the right half.
        let now: Vec<f32> = (0..w * h)
            .map(|i| if i % w < w / 2 { 21.0 } else { 30.0 })
            .collect();
        let t = TemporalPrior::default();
        assert_eq!((t.smoothing, t.gate), (0.8, 3.0));
        let mut d = Disparity::new(w, h, now.clone()).unwrap();
        let g = grey(&img);
        t.smooth(&mut d, (&previous, &confidence), (&g, &g));
        let smoothed = 0.8 * 20.0 + 0.2 * 21.0;
        for (i, (&got, &was)) in d.data.iter().zip(&now).enumerate() {
            let want = if i == 0 || i % w >= w / 2 {
                was
            } else {
                smoothed
            };
            assert!((got - want).abs() < 1e-5, "pixel {i}: {got} vs {want}");
        }
        // A shifted texture: the pixel reads the previous output where its patch was.
        let moved = RgbImage {
            width: w,
            height: h,
            data: (0..w * h * 3)
                .map(|i| {
                    let (x, y, c) = ((i / 3) % w, (i / 3) / w, i % 3);
                    img.data[(y * w + x.saturating_sub(2)) * 3 + c]
                })
                .collect(),
        };
        let ramp = Disparity::new(
            w,
            h,
            (0..w * h).map(|i| 10.0 + (i % w) as f32 * 0.1).collect(),
        )
        .unwrap();
        let mut d = Disparity::new(w, h, vec![10.6; w * h]).unwrap();
        t.smooth(&mut d, (&ramp, &confidence), (&g, &grey(&moved)));
        // Pixel (8, 6) now shows what was at (6, 6): previous 10.6, so it stays 10.6.
        assert!(
            (d.data[6 * w + 8] - 10.6).abs() < 1e-5,
            "{}",
            d.data[6 * w + 8]
        );
        assert!(TemporalPrior {
            smoothing: 1.0,
            ..t
        }
        .validate()
        .is_err());
        assert!(TemporalPrior { gate: -1.0, ..t }.validate().is_err());
    }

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
            track_radius: 0,
            ..TemporalPrior::default()
        };
        let alone = t.hints(&prev, &conf, None, None).unwrap();
        let kept: Vec<usize> = (0..w * h).filter(|&i| alone.data[i] > 0.0).collect();
        // Grid (0|4|8, 0|4): six pixels, (4, 0) not confident.
        assert_eq!(kept, vec![0, 8, 48, 52, 56]);
        assert_eq!(alone.data[52], prev.data[52]);
        let mut user = SparseHints::empty(w, h);
        user.data[5 * w + 9] = 3.0; // (9, 5): within 4 px of (8, 4)
        let both = t.hints(&prev, &conf, Some(&user), None).unwrap();
        let kept: Vec<usize> = (0..w * h).filter(|&i| both.data[i] > 0.0).collect();
        assert_eq!(kept, vec![0, 8, 48, 52, 5 * w + 9]);
        assert_eq!(both.data[5 * w + 9], 3.0);
        // Guidance: without user hints the prior alone (nothing in the cost volume), weak
        // log-odds and the consistency check; with them the user's as given.
        let base = GuidanceConfig::new()
            .with_mode(GuidanceMode::Fs)
            .with_prior_logit(Some(20.0));
        let own = t.guidance(&base, false);
        assert_eq!(own.mode, GuidanceMode::None);
        assert_eq!(own.prior_logit, Some(3.0));
        assert_eq!(own.reject, Some(TEMPORAL_REJECT));
        let checked = t.guidance(&base.clone().with_reject(Some(5.0)), false);
        assert_eq!(checked.reject, Some(5.0));
        assert_eq!(t.guidance(&base, true), base);
        assert!(TemporalPrior { stride: 0, ..t }.validate().is_err());
        assert!(TemporalPrior { logit: 0.0, ..t }.validate().is_err());
        let small = Confidence {
            width: 3,
            height: 3,
            data: vec![1.0; 9],
        };
        let e = t.hints(&prev, &small, None, None).unwrap_err().to_string();
        assert!(e.contains("12x8") && e.contains("3x3"), "{e}");
        // Tracking needs both left images at the disparity's size.
        let img = RgbImage {
            width: 3,
            height: 3,
            data: vec![0.0; 27],
        };
        let tracked = TemporalPrior {
            track_radius: 4,
            ..t
        };
        let e = tracked
            .hints(&prev, &conf, None, Some((&img, &img)))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("previous left image") && e.contains("3x3"),
            "{e}"
        );
    }
}
