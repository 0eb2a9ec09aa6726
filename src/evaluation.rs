//! Paper-style evaluation of guidance modes on a pair with ground truth: one record per
//! mode with metrics over all valid pixels and over pixels without a hint, and density
//! sweeps.

use std::time::Instant;

use serde::Serialize;

use crate::disparity::Disparity;
use crate::error::Result;
use crate::guidance::{GuidanceConfig, GuidanceMode, GuidanceParams, SparseHints};
use crate::image_io::RgbImage;
use crate::inference::StereoModel;
use crate::metrics::{evaluate, Metrics};

/// The result of one guidance mode.
#[derive(Debug, Clone, Serialize)]
pub struct ModeRecord {
    /// The mode (`none`, `gsm`, `expand`, `f`, `fs`).
    pub mode: String,
    /// Hint density the hints were sampled at (None for hints from a file).
    pub density: Option<f64>,
    /// Number of hints used.
    pub hints: usize,
    /// Metrics over every pixel with valid ground truth.
    pub all: Metrics,
    /// Metrics over valid pixels that carry no hint.
    pub nohint: Metrics,
    /// The guidance parameters used (None for `none`).
    pub params: Option<GuidanceParams>,
    /// Inference time in seconds.
    pub seconds: f64,
}

/// Runs each mode of `modes` (with the parameters of `base`, the mode replaced) on the pair
/// `(left, right, gt)` and scores the predictions against `gt`.
pub fn evaluate_modes(
    model: &StereoModel,
    (left, right, gt): (&RgbImage, &RgbImage, &Disparity),
    hints: &SparseHints,
    modes: &[GuidanceMode],
    base: &GuidanceConfig,
    density: Option<f64>,
) -> Result<Vec<ModeRecord>> {
    let nohint: Vec<bool> = hints.data.iter().map(|&d| d <= 0.0).collect();
    let mut out = Vec::with_capacity(modes.len());
    for &mode in modes {
        let cfg = model.resolve_guidance(base.clone().with_mode(mode));
        let layer = cfg.init(&model.device)?;
        let t = Instant::now();
        let disp = model.predict_guided(left, right, hints, &layer, &cfg)?;
        let seconds = t.elapsed().as_secs_f64();
        out.push(ModeRecord {
            mode: mode.name().into(),
            density,
            hints: hints.count(),
            all: evaluate(&disp, gt, None)?,
            nohint: evaluate(&disp, gt, Some(&nohint))?,
            params: (mode != GuidanceMode::None).then(|| cfg.resolved()),
            seconds,
        });
    }
    Ok(out)
}

/// The records as a Markdown table: EPE, bad-2, bad-3, D1 over all pixels and over pixels
/// without a hint.
pub fn table(records: &[ModeRecord]) -> String {
    let mut s = String::from(
        "| mode | density | EPE | bad-2 | bad-3 | D1 | EPE (no hint) | bad-2 (no hint) | bad-3 (no hint) | D1 (no hint) | s |\n\
         |---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in records {
        let d = r
            .density
            .map(|d| format!("{:.0} %", d * 100.0))
            .unwrap_or_else(|| format!("{} hints", r.hints));
        s.push_str(&format!(
            "| {} | {} | {:.3} | {:.4} | {:.4} | {:.4} | {:.3} | {:.4} | {:.4} | {:.4} | {:.1} |\n",
            r.mode,
            d,
            r.all.epe,
            r.all.bad2,
            r.all.bad3,
            r.all.d1,
            r.nohint.epe,
            r.nohint.bad2,
            r.nohint.bad3,
            r.nohint.d1,
            r.seconds
        ));
    }
    s
}
