//! Paper-style evaluation of guidance modes on a pair with ground truth: one record per
//! mode (and the simple alternatives a feature must beat: the unguided network, `paste`,
//! `complete`) with metrics over all valid pixels, inside and outside the expanded region,
//! over pixels without a hint and, with a hint region, inside and outside it; each row's EPE
//! and bad-3 against the best simple alternative's.

use std::time::Instant;

use serde::Serialize;

use super::metrics::{evaluate, Metrics};
use super::sparsification::{sparsification, Sparsification};
use crate::error::Result;
use crate::guidance::patterns::HintRegion;
use crate::guidance::{pipeline, CheckedGuidance};
use crate::guidance::{
    GuidanceConfig, GuidanceFields, GuidanceMode, GuidanceParams, PriorParams, SparseHints,
};
use crate::inference::{HintGuidance, Prediction, StereoModel};
use crate::io::confidence::Confidence;
use crate::io::disparity::Disparity;
use crate::io::image::RgbImage;

/// What one row of an evaluation runs: a guidance mode inside the network, or `paste`, the
/// simplest thing a user could do instead (the expanded hints, tau and L of the guidance
/// settings, where they cover, the same checkpoint's unguided disparity elsewhere).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EvalMode {
    /// The network with this guidance (and the hint prior when the configuration has one).
    Net(GuidanceMode),
    /// Expanded hints pasted over the unguided output.
    Paste,
    /// The hints completed alone, no stereo ([`super::completion`], IP-Basic).
    Complete,
    /// The guidance the weights recorded (mode and every parameter, the hint prior
    /// included): what `infer --hints` runs by default.
    Guided,
}

impl EvalMode {
    /// The name on the command line and in tables.
    pub fn name(self) -> &'static str {
        match self {
            Self::Net(m) => m.name(),
            Self::Paste => "paste",
            Self::Complete => "complete",
            Self::Guided => "guided",
        }
    }

    /// Whether the row is one of the simple alternatives guidance is measured against: the
    /// unguided network, paste and complete.
    pub fn is_simple(self) -> bool {
        matches!(
            self,
            Self::Net(GuidanceMode::None) | Self::Paste | Self::Complete
        )
    }

    /// `eval`'s rows when none are named: without hints the unguided network; with hints the
    /// simple alternatives (unguided, paste, complete), the weights' recommended guidance
    /// (`StereoModel::default_guidance`), then every other mode of [`GuidanceMode::ALL`].
    pub fn defaults(with_hints: bool) -> Vec<Self> {
        let mut all = vec![Self::Net(GuidanceMode::None)];
        if with_hints {
            all.extend([Self::Paste, Self::Complete, Self::Guided]);
            all.extend(
                GuidanceMode::ALL
                    .into_iter()
                    .filter(|&m| m != GuidanceMode::None)
                    .map(Self::Net),
            );
        }
        all
    }

    /// Whether the row needs the unguided prediction (`none` is it, `paste` builds on it).
    pub fn needs_unguided(self) -> bool {
        matches!(self, Self::Paste | Self::Net(GuidanceMode::None))
    }
}

impl std::str::FromStr for EvalMode {
    type Err = crate::error::Error;
    fn from_str(s: &str) -> Result<Self> {
        if s.eq_ignore_ascii_case("paste") {
            Ok(Self::Paste)
        } else if s.eq_ignore_ascii_case("complete") {
            Ok(Self::Complete)
        } else if s.eq_ignore_ascii_case("guided") {
            Ok(Self::Guided)
        } else {
            s.parse().map(Self::Net).map_err(|_| {
                crate::error::Error::invalid(
                    "mode",
                    format!("'{s}' (expected none, paste, complete, guided, gsm, expand, f or fs)"),
                )
            })
        }
    }
}

fn serialize_name<S: serde::Serializer>(
    m: &EvalMode,
    s: S,
) -> std::result::Result<S::Ok, S::Error> {
    s.serialize_str(m.name())
}

/// The result of one mode.
#[derive(Debug, Clone, Serialize)]
pub struct ModeRecord {
    /// The mode (written by its name: `none`, `paste`, `complete`, `guided`, `gsm`, `expand`,
    /// `f`, `fs`).
    #[serde(serialize_with = "serialize_name")]
    pub mode: EvalMode,
    /// Hint density the hints were sampled at (None for hints from a file).
    pub density: Option<f64>,
    /// Number of hints used.
    pub hints: usize,
    /// Metrics over every pixel with valid ground truth.
    pub all: Metrics,
    /// Metrics over valid pixels that carry no hint.
    pub nohint: Metrics,
    /// Metrics over valid pixels inside the expanded region of the hints (tau, L of the
    /// guidance settings; where paste uses the hints), None when it is empty.
    pub region: Option<Metrics>,
    /// Metrics over valid pixels outside it, None when it is empty.
    pub outside: Option<Metrics>,
    /// Share of the valid pixels inside the expanded region.
    pub region_share: f64,
    /// With a region to score by (`--score-region`, else `--hint-region`): metrics over the
    /// valid pixels inside it (where the sensor sees) and outside it; None without one or
    /// where a part is empty.
    pub covered: Option<Metrics>,
    /// See `covered`.
    pub uncovered: Option<Metrics>,
    /// This row's EPE over the best (lowest) EPE among the simple rows of the same hints
    /// (`none`, `paste`, `complete`, those that ran): below 1 the row beats all of them.
    /// None when no simple row ran.
    pub epe_vs_best_simple: Option<f64>,
    /// The same for bad-3 (None also when the best simple bad-3 is 0).
    pub bad3_vs_best_simple: Option<f64>,
    /// The guidance parameters used (None for `none` and `paste`).
    pub params: Option<GuidanceParams>,
    /// The hint prior's parameters, when it was on.
    pub prior: Option<PriorParams>,
    /// Inference time in seconds (the confidence included).
    pub seconds: f64,
    /// The sparsification curve of the network's confidence (None for `paste`, which has
    /// none of its own).
    pub sparsification: Option<Sparsification>,
    /// The disparity band a guided row searched and why ([`crate::inference::band`], as
    /// `infer --json` writes it); None for `none` and `paste`.
    pub band: Option<serde_json::Value>,
    /// How many pixels clean hints pinned in a guided row ([`crate::inference::pin`]); None
    /// for the rows that do not run the network with hints.
    pub pinned_px: Option<usize>,
    /// What the consistency check made of the hints of a guided row (given, kept, noise
    /// estimate); None for the other rows.
    pub checked: Option<crate::guidance::HintReport>,
    /// The consistency check against the ground truth in a guided row (None for the others
    /// and where the check is off).
    pub check_vs_truth: Option<CheckAudit>,
}

/// What the consistency check did against the ground truth: a hint is wrong when it is more
/// than [`WRONG_HINT_PX`] off the truth at its pixel (hints on invalid truth are not counted).
/// What a user with ground truth for a sensor wants to know: how many wrong hints went
/// through, how many right ones were lost.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct CheckAudit {
    /// Hints given on valid ground truth.
    pub given: usize,
    /// Of those, the wrong ones.
    pub wrong_given: usize,
    /// Wrong hints the check kept.
    pub wrong_kept: usize,
    /// Right hints the check dropped.
    pub right_dropped: usize,
}

/// How far (px) off the truth a hint is wrong for [`CheckAudit`]: bad-3's threshold.
pub const WRONG_HINT_PX: f32 = 3.0;

impl CheckAudit {
    /// `given` hints, `kept` those the check passed (of the same size), against `gt`.
    pub fn of(given: &SparseHints, kept: &SparseHints, gt: &Disparity) -> Self {
        let mut a = Self {
            given: 0,
            wrong_given: 0,
            wrong_kept: 0,
            right_dropped: 0,
        };
        for (i, (&d, &k)) in given.data.iter().zip(&kept.data).enumerate() {
            let g = gt.data[i];
            if d <= 0.0 || !Disparity::is_valid(g) {
                continue;
            }
            let wrong = (d - g).abs() > WRONG_HINT_PX;
            a.given += 1;
            a.wrong_given += usize::from(wrong);
            a.wrong_kept += usize::from(wrong && k > 0.0);
            a.right_dropped += usize::from(!wrong && k <= 0.0);
        }
        a
    }
}

/// Fractions kept at which the sparsification curves of an evaluation are read (5 % steps).
pub const SPARSIFICATION_STEPS: usize = 20;

/// Scores of `disp` over all valid pixels, those without a hint, inside and outside the
/// expanded region.
struct Split<'a> {
    gt: &'a Disparity,
    nohint: Vec<bool>,
    region: Vec<bool>,
    outside: Vec<bool>,
    share: f64,
    /// Inside and outside the hint region, when there is one.
    coverage: Option<(Vec<bool>, Vec<bool>)>,
}

impl<'a> Split<'a> {
    fn new(
        gt: &'a Disparity,
        hints: &SparseHints,
        fields: &GuidanceFields,
        coverage: Option<&HintRegion>,
    ) -> Self {
        let region = fields.region_mask();
        let valid = gt.data.iter().filter(|&&g| Disparity::is_valid(g)).count();
        let inside = gt
            .data
            .iter()
            .zip(&region)
            .filter(|(&g, &r)| r && Disparity::is_valid(g))
            .count();
        Self {
            gt,
            nohint: hints.data.iter().map(|&d| d <= 0.0).collect(),
            outside: region.iter().map(|r| !r).collect(),
            region,
            share: inside as f64 / valid.max(1) as f64,
            coverage: coverage.map(|c| {
                let inside = c.mask(gt.width, gt.height);
                let outside = inside.iter().map(|v| !v).collect();
                (inside, outside)
            }),
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn record(
        &self,
        mode: EvalMode,
        disp: &Disparity,
        confidence: Option<&Confidence>,
        hints: usize,
        density: Option<f64>,
        params: Option<GuidanceParams>,
        prior: Option<PriorParams>,
        seconds: f64,
    ) -> Result<ModeRecord> {
        Ok(ModeRecord {
            mode,
            density,
            hints,
            all: evaluate(disp, self.gt, None)?,
            nohint: evaluate(disp, self.gt, Some(&self.nohint))?,
            region: evaluate(disp, self.gt, Some(&self.region)).ok(),
            outside: evaluate(disp, self.gt, Some(&self.outside)).ok(),
            region_share: self.share,
            covered: self
                .coverage
                .as_ref()
                .and_then(|(c, _)| evaluate(disp, self.gt, Some(c)).ok()),
            uncovered: self
                .coverage
                .as_ref()
                .and_then(|(_, u)| evaluate(disp, self.gt, Some(u)).ok()),
            epe_vs_best_simple: None,
            bad3_vs_best_simple: None,
            params,
            prior,
            seconds,
            sparsification: confidence
                .map(|c| sparsification(disp, c, self.gt, SPARSIFICATION_STEPS))
                .transpose()?,
            band: None,
            pinned_px: None,
            checked: None,
            check_vs_truth: None,
        })
    }
}

/// `unguided` with the expanded hints pasted where `fields` cover.
pub fn paste(unguided: &Disparity, fields: &GuidanceFields) -> Result<Disparity> {
    let data = unguided
        .data
        .iter()
        .enumerate()
        .map(|(i, &d)| {
            if fields.in_region(i) {
                fields.disp[i]
            } else {
                d
            }
        })
        .collect();
    Disparity::new(unguided.width, unguided.height, data)
}

/// Runs each mode of `modes` (with the parameters of `base`, the mode replaced, and what
/// the checkpoint recorded for that mode) on the pair `(left, right, gt)` and scores the
/// predictions against `gt`. `unguided`: the model's unguided prediction with its time, if
/// already computed (it does not depend on the hints). Every network row is predicted with
/// its confidence ([`StereoModel::predict_confident`]) and carries its sparsification curve.
/// `coverage`: the region the records are also split by, if any (the one the hints were
/// restricted to, or one to compare full coverage on the same pixels). Each
/// record's EPE and bad-3 are then set against the best simple row's
/// ([`ModeRecord::epe_vs_best_simple`]).
#[allow(clippy::too_many_arguments)]
pub fn evaluate_modes(
    model: &StereoModel,
    (left, right, gt): (&RgbImage, &RgbImage, &Disparity),
    hints: &SparseHints,
    modes: &[EvalMode],
    base: &GuidanceConfig,
    density: Option<f64>,
    unguided: Option<&(Prediction, f64)>,
    coverage: Option<&HintRegion>,
) -> Result<Vec<ModeRecord>> {
    hints.check_size(left.width, left.height)?;
    // The paper's expansion (paste's, and the region the split scores), of the hints inside
    // the declared area only and stopping at its border, as the guided pipeline's.
    let (area, pasted) = pipeline::within_area(base, hints);
    let (tau, length) = (base.tau as f32, base.length);
    let rgb = left.to_rgb8();
    let fields = pipeline::expand_within(&rgb, &pasted, &[], tau, length, area.as_deref())?;
    let split = Split::new(gt, hints, &fields, coverage);
    let needs_plain = modes.iter().any(|m| m.needs_unguided());
    let computed;
    let plain = match (unguided, needs_plain) {
        (Some(u), _) => Some(u),
        (None, true) => {
            let t = Instant::now();
            let d = model.predict_confident(left, right, None)?;
            computed = (d, t.elapsed().as_secs_f64());
            Some(&computed)
        }
        (None, false) => None,
    };
    let mut out = Vec::with_capacity(modes.len());
    for &mode in modes {
        let rec = match (mode, plain) {
            (EvalMode::Complete, _) => {
                let t = Instant::now();
                let completed = super::completion::complete(hints)?;
                let s = t.elapsed().as_secs_f64();
                split.record(
                    mode,
                    &completed,
                    None,
                    hints.count(),
                    density,
                    None,
                    None,
                    s,
                )?
            }
            (EvalMode::Paste, Some((pred, secs))) => {
                let t = Instant::now();
                let pasted = paste(&pred.disparity, &fields)?;
                let s = secs + t.elapsed().as_secs_f64();
                split.record(mode, &pasted, None, hints.count(), density, None, None, s)?
            }
            // `none` is the unguided network, whatever the weights recorded.
            (EvalMode::Net(GuidanceMode::None), Some((pred, secs))) => split.record(
                mode,
                &pred.disparity,
                Some(&pred.confidence),
                hints.count(),
                density,
                None,
                None,
                *secs,
            )?,
            (EvalMode::Net(_) | EvalMode::Guided, _) => {
                let cfg = match mode {
                    EvalMode::Net(m) => base.clone().with_mode(m),
                    _ => model.default_guidance(base.clone()),
                };
                let guidance = model.guidance(cfg)?;
                let cfg = &guidance.config;
                let m = cfg.mode;
                let t = Instant::now();
                let guided = HintGuidance {
                    hints,
                    guidance: &guidance,
                };
                let measure = Some(crate::inference::confidence::DEFAULT_MEASURE);
                let est = model.estimate(left, right, Some(guided), measure, model.band)?;
                let seconds = t.elapsed().as_secs_f64();
                let pred = Prediction {
                    disparity: est.disparity,
                    confidence: est.confidence.expect("asked for"),
                };
                let prior = cfg.prior_params();
                let mut rec = split.record(
                    mode,
                    &pred.disparity,
                    Some(&pred.confidence),
                    hints.count(),
                    density,
                    (m != GuidanceMode::None).then(|| cfg.resolved()),
                    prior.active().then_some(prior),
                    seconds,
                )?;
                rec.band = Some(est.band.to_json());
                rec.pinned_px = Some(est.pinned_px);
                rec.checked = est.hints;
                if cfg.reject.is_some_and(|t| t > 0.0) {
                    let checked = CheckedGuidance::check(left, hints, cfg, model.net.max_disp)?;
                    rec.check_vs_truth = Some(CheckAudit::of(hints, &checked.hints, gt));
                }
                rec
            }
            (EvalMode::Paste, None) => {
                unreachable!("the unguided prediction is computed for paste")
            }
        };
        out.push(rec);
    }
    against_best_simple(&mut out);
    Ok(out)
}

/// Sets each record's EPE and bad-3 over the best among the simple rows of `records` (one
/// hint set).
fn against_best_simple(records: &mut [ModeRecord]) {
    let simple = || records.iter().filter(|r| r.mode.is_simple());
    let best_epe = simple().map(|r| r.all.epe).reduce(f64::min);
    let best_bad3 = simple().map(|r| r.all.bad3).reduce(f64::min);
    for r in records.iter_mut() {
        r.epe_vs_best_simple = best_epe.map(|b| r.all.epe / b);
        r.bad3_vs_best_simple = best_bad3.filter(|&b| b > 0.0).map(|b| r.all.bad3 / b);
    }
}

/// The records as a Markdown table: EPE, bad-2, bad-3, D1 over all pixels, EPE and bad-3
/// against the best simple row's, inside and outside the expanded region, over pixels
/// without a hint and, when the hints had a region, inside and outside it.
pub fn table(records: &[ModeRecord]) -> String {
    let coverage = records
        .iter()
        .any(|r| r.covered.is_some() || r.uncovered.is_some());
    let mut s = String::from(
        "| mode | density | EPE | bad-2 | bad-3 | D1 | EPE / best simple | bad-3 / best simple | region | EPE in region | bad-3 in region | EPE outside | bad-3 outside | EPE (no hint) | bad-3 (no hint) |",
    );
    if coverage {
        s.push_str(" EPE covered | bad-3 covered | EPE uncovered | bad-3 uncovered |");
    }
    s.push_str(" s |\n");
    let columns = 16 + if coverage { 4 } else { 0 };
    s.push_str(&"|---".repeat(columns));
    s.push_str("|\n");
    let part = |m: &Option<Metrics>| match m {
        Some(m) => format!("{:.3} | {:.4}", m.epe, m.bad3),
        None => "- | -".into(),
    };
    let ratio = |v: Option<f64>| v.map_or_else(|| "-".into(), |v| format!("{v:.2}"));
    for r in records {
        let d = r
            .density
            .map(|d| format!("{} %", d * 100.0))
            .unwrap_or_else(|| format!("{} hints", r.hints));
        s.push_str(&format!(
            "| {} | {} | {:.3} | {:.4} | {:.4} | {:.4} | {} | {} | {:.1} % | {} | {} | {:.3} | {:.4} |",
            r.mode.name(),
            d,
            r.all.epe,
            r.all.bad2,
            r.all.bad3,
            r.all.d1,
            ratio(r.epe_vs_best_simple),
            ratio(r.bad3_vs_best_simple),
            100.0 * r.region_share,
            part(&r.region),
            part(&r.outside),
            r.nohint.epe,
            r.nohint.bad3,
        ));
        if coverage {
            s.push_str(&format!(" {} | {} |", part(&r.covered), part(&r.uncovered)));
        }
        s.push_str(&format!(" {:.1} |\n", r.seconds));
    }
    s.push_str("(best simple: the lowest of none, paste and complete for the same hints; region: share of the valid pixels inside the hints' expansion, tau and L of the guidance settings");
    if coverage {
        s.push_str("; covered: inside --hint-region");
    }
    s.push_str(")\n");
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Wrong hints (more than 3 px off) and right ones, kept and dropped, against the truth;
    /// hints on invalid truth are not counted.
    #[test]
    fn the_audit_counts_the_checks_mistakes_against_the_truth() {
        let gt = Disparity {
            width: 6,
            height: 1,
            data: vec![10.0, 10.0, 10.0, 10.0, f32::INFINITY, 10.0],
        };
        let hints = |d: [f32; 6]| SparseHints {
            width: 6,
            height: 1,
            data: d.to_vec(),
        };
        // Right, wrong (4 px off), right at 3 px, wrong, on invalid truth, none.
        let given = hints([10.0, 14.0, 13.0, 2.0, 30.0, 0.0]);
        // The check kept the first wrong one and dropped the right one at 3 px.
        let kept = hints([10.0, 14.0, 0.0, 0.0, 30.0, 0.0]);
        let a = CheckAudit::of(&given, &kept, &gt);
        assert_eq!(
            a,
            CheckAudit {
                given: 4,
                wrong_given: 2,
                wrong_kept: 1,
                right_dropped: 1,
            }
        );
        assert_eq!(CheckAudit::of(&given, &given, &gt).right_dropped, 0);
    }
}
