//! Paper-style evaluation of guidance modes on a pair with ground truth: one record per
//! mode (and `paste`, the baseline a feature must beat) with metrics over all valid pixels,
//! inside and outside the expanded region and over pixels without a hint, and density sweeps.

use std::time::Instant;

use serde::Serialize;

use super::metrics::{evaluate, Metrics};
use super::sparsification::{sparsification, Sparsification};
use crate::error::Result;
use crate::guidance::{
    cross_expand, GuidanceConfig, GuidanceFields, GuidanceMode, GuidanceParams, PriorParams,
    SparseHints,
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
            Self::Guided => "guided",
        }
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
        } else if s.eq_ignore_ascii_case("guided") {
            Ok(Self::Guided)
        } else {
            s.parse().map(Self::Net).map_err(|_| {
                crate::error::Error::invalid(
                    "mode",
                    format!("'{s}' (expected none, paste, guided, gsm, expand, f or fs)"),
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
    /// The mode (written by its name: `none`, `paste`, `guided`, `gsm`, `expand`, `f`, `fs`).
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
}

impl<'a> Split<'a> {
    fn new(gt: &'a Disparity, hints: &SparseHints, fields: &GuidanceFields) -> Self {
        let region: Vec<bool> = (0..gt.data.len()).map(|i| fields.in_region(i)).collect();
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
            params,
            prior,
            seconds,
            sparsification: confidence
                .map(|c| sparsification(disp, c, self.gt, SPARSIFICATION_STEPS))
                .transpose()?,
            band: None,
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
pub fn evaluate_modes(
    model: &StereoModel,
    (left, right, gt): (&RgbImage, &RgbImage, &Disparity),
    hints: &SparseHints,
    modes: &[EvalMode],
    base: &GuidanceConfig,
    density: Option<f64>,
    unguided: Option<&(Prediction, f64)>,
) -> Result<Vec<ModeRecord>> {
    hints.check_size(left.width, left.height)?;
    let fields = cross_expand(&left.to_rgb8(), hints, base.tau as f32, base.length)?;
    let split = Split::new(gt, hints, &fields);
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
            (EvalMode::Guided, _) if !model.has_guidance() => {
                return Err(crate::error::Error::invalid(
                    "mode guided",
                    "these weights recorded no guidance (use --weights guided or name a mode)",
                ))
            }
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
                rec
            }
            (EvalMode::Paste, None) => {
                unreachable!("the unguided prediction is computed for paste")
            }
        };
        out.push(rec);
    }
    Ok(out)
}

/// The records as a Markdown table: EPE, bad-2, bad-3, D1 over all pixels, EPE and bad-3
/// inside and outside the expanded region, and over pixels without a hint.
pub fn table(records: &[ModeRecord]) -> String {
    let mut s = String::from(
        "| mode | density | EPE | bad-2 | bad-3 | D1 | region | EPE in region | bad-3 in region | EPE outside | bad-3 outside | EPE (no hint) | bad-3 (no hint) | s |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in records {
        let d = r
            .density
            .map(|d| format!("{} %", d * 100.0))
            .unwrap_or_else(|| format!("{} hints", r.hints));
        let part = |m: &Option<Metrics>| match m {
            Some(m) => format!("{:.3} | {:.4}", m.epe, m.bad3),
            None => "- | -".into(),
        };
        s.push_str(&format!(
            "| {} | {} | {:.3} | {:.4} | {:.4} | {:.4} | {:.1} % | {} | {} | {:.3} | {:.4} | {:.1} |\n",
            r.mode.name(),
            d,
            r.all.epe,
            r.all.bad2,
            r.all.bad3,
            r.all.d1,
            100.0 * r.region_share,
            part(&r.region),
            part(&r.outside),
            r.nohint.epe,
            r.nohint.bad3,
            r.seconds
        ));
    }
    s.push_str("(region: share of the valid pixels inside the hints' expansion, tau and L of the guidance settings)\n");
    s
}
