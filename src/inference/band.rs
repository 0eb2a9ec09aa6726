//! Choosing a prediction's disparity search band ([`crate::band`]) and checking that it did
//! not cut the scene off.
//!
//! - [`BandChoice::Full`]: every level, the official search (bit-identical to the network
//!   without a band); the library's default.
//! - [`BandChoice::Range`]: the levels holding a range the user knows (`--disp-range
//!   MIN:MAX`).
//! - [`BandChoice::Auto`]: from the hints that pass the consistency check, when there are at
//!   least [`MIN_BAND_HINTS`]: their [`HINT_QUANTILE`] and `1 - HINT_QUANTILE` quantiles,
//!   widened by [`band_margin`] on each side (so the check's outliers, and the few real
//!   hints beyond the quantiles, do not widen it); without enough hints, the same from the
//!   disparities of sparse, distinctive, left-right consistent patch matches (the cheap
//!   first pass: [`from_matches`], the matches of the rectification check); without enough
//!   of those either, every level.
//!
//! **Edge check** (every band that cuts the range): a pixel whose true disparity lies outside
//! the band gets its probability mass on the band's edge levels, so its estimate lands within
//! [`EDGE_PX`] of the edge. When more than [`EDGE_FRACTION`] of the pixels do on a side that
//! the band cuts, that side is widened by the band's width (at least [`band_margin`]) and the
//! frame is run again, up to [`MAX_WIDENINGS`] times, then with every level. The report says
//! which band was used, why, and how many pixels sat at its edges.

use serde::Serialize;

use crate::band::DisparityBand;
use crate::error::{Error, Result};
use crate::guidance::SparseHints;
use crate::io::disparity::Disparity;

/// Fewest kept hints an automatic band is drawn from.
pub const MIN_BAND_HINTS: usize = 20;
/// Lower quantile of the kept hints' disparities the automatic band starts from (the upper
/// one is `1 - HINT_QUANTILE`).
pub const HINT_QUANTILE: f64 = 0.01;
/// Margin beyond the hints' quantiles, px: at least this. Measured on Motorcycle (guided
/// weights, 5 % hints, scene 7-60 px): a band edge 20 px above the scene cost +0.037 px EPE,
/// 36 px +0.011, 52 px +0.011, 68 px +0.007, 84 px +0.002 against every level: the 3-D
/// aggregation's reach along the levels is wide, and the weights were trained on the full
/// volume (README "Disparity band").
pub const MIN_MARGIN_PX: f32 = 64.0;
/// Margin beyond the hints' quantiles: at least this fraction of the quantiles' span.
pub const MARGIN_FRACTION: f32 = 0.25;
/// A pixel is at a band edge when its estimate lies within this many px of the edge level.
pub const EDGE_PX: f32 = 2.0;
/// More than this fraction of the valid pixels at one cut edge widens the band.
pub const EDGE_FRACTION: f64 = 0.005;
/// Re-runs with a widened band before falling back to every level.
pub const MAX_WIDENINGS: usize = 2;

/// How the disparity band of a prediction is chosen (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum BandChoice {
    /// Every level of the network.
    #[default]
    Full,
    /// The levels that hold full-resolution disparities `min..=max`.
    Range {
        /// Smallest disparity of the scene, px.
        min: f32,
        /// Largest disparity of the scene, px.
        max: f32,
    },
    /// From the kept hints, every level without enough of them.
    Auto,
}

impl std::str::FromStr for BandChoice {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "full" => Ok(Self::Full),
            "auto" => Ok(Self::Auto),
            _ => {
                let bad = || {
                    Error::invalid(
                        "disparity range",
                        format!("'{s}' (expected 'auto', 'full' or MIN:MAX in px, e.g. 0:96)"),
                    )
                };
                let (a, b) = s.split_once(':').ok_or_else(bad)?;
                let min: f32 = a.trim().parse().map_err(|_| bad())?;
                let max: f32 = b.trim().parse().map_err(|_| bad())?;
                if !(min.is_finite() && max.is_finite()) || min < 0.0 || max < min {
                    return Err(bad());
                }
                Ok(Self::Range { min, max })
            }
        }
    }
}

/// Why a band was chosen.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum BandSource {
    /// Every level was asked for.
    Full,
    /// The user's range.
    Range,
    /// The kept hints' quantiles and margin.
    Hints,
    /// `auto` without enough kept hints: the quantiles and margin of sparse patch matches'
    /// disparities ([`from_matches`]).
    Matches,
    /// `auto` without enough kept hints or matches: every level.
    NoHints,
    /// `auto` in a sequence without sensor hints: the quantiles and margin of the previous
    /// frame's confident disparities (`inference::temporal::Stream`).
    PreviousFrame,
    /// `auto` on the first frame of a sequence without sensor hints, with the temporal
    /// prior's warm start: the quantiles and margin of the first pass's confident
    /// disparities (`inference::temporal::TemporalPrior::warm_start`).
    FirstPass,
}

/// Which band a prediction used, why, and what its edge check found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BandReport {
    /// The band of the prediction returned.
    pub band: DisparityBand,
    /// The band chosen first (before any widening).
    pub initial: DisparityBand,
    /// Why the first band was chosen.
    pub source: BandSource,
    /// The kept hints' quantiles (px) the first band came from, when it did.
    pub hint_quantiles: Option<(f32, f32)>,
    /// Fraction of the valid pixels within [`EDGE_PX`] of the returned band's cut edges
    /// (low, high); 0 for an edge that is the network's own.
    pub edge_fraction: (f64, f64),
    /// How many times the band was widened and the frame run again.
    pub widenings: usize,
    /// Milliseconds of the first pass that chose the band (the sparse matches), when one ran.
    pub first_pass_ms: Option<f64>,
}

impl BandReport {
    /// The report as `--json` prints it.
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "min": self.band.start(),
            "max": self.band.end(),
            "source": self.source,
            "initial": [self.initial.start(), self.initial.end()],
            "hint_quantiles": self.hint_quantiles.map(|(a, b)| [a, b]),
            "work_fraction": self.band.work_fraction(),
            "edge_fraction": [self.edge_fraction.0, self.edge_fraction.1],
            "widenings": self.widenings,
            "first_pass_ms": self.first_pass_ms,
        })
    }
}

/// The margin beyond hint quantiles `lo..hi`, px.
pub fn band_margin(lo: f32, hi: f32) -> f32 {
    MIN_MARGIN_PX.max(MARGIN_FRACTION * (hi - lo))
}

/// The `q` quantile of sorted values (nearest rank).
fn quantile(sorted: &[f32], q: f64) -> f32 {
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// The first band of a prediction by `choice`, as a report before any run (no widening, no
/// edge found yet). `hints`: the hints that passed the consistency check (if any). `Auto`
/// without enough of them gives every level here (source [`BandSource::NoHints`]):
/// [`from_matches`] is the next try.
pub fn initial_band(
    choice: BandChoice,
    hints: Option<&SparseHints>,
    max_disp: usize,
) -> Result<BandReport> {
    Ok(match choice {
        BandChoice::Full => report(DisparityBand::full(max_disp), BandSource::Full, None),
        BandChoice::Range { min, max } => report(
            DisparityBand::covering(min, max, max_disp)?,
            BandSource::Range,
            None,
        ),
        BandChoice::Auto => {
            let d: Vec<f32> = hints
                .map(|h| h.data.iter().copied().filter(|&v| v > 0.0).collect())
                .unwrap_or_default();
            match from_values(d, BandSource::Hints, max_disp)? {
                Some(r) => r,
                None => report(DisparityBand::full(max_disp), BandSource::NoHints, None),
            }
        }
    })
}

/// The band of `auto` without hints: from the disparities of the sparse matches the
/// rectification check finds ([`crate::rectify::check_alignment`]: corners matched
/// by normalised cross-correlation, distinctive and consistent both ways), their quantiles
/// and margin as for hints; `None` with fewer than [`MIN_BAND_HINTS`] matches (weak
/// texture). A match at a wrong disparity can only widen the band; a part of the scene
/// without matches is what the edge check is for.
pub fn from_matches(
    left: &crate::RgbImage,
    right: &crate::RgbImage,
    max_disp: usize,
) -> Result<Option<BandReport>> {
    let found = crate::rectify::check_alignment(left, right, max_disp);
    let d: Vec<f32> = found.disparities.into_iter().filter(|&v| v > 0.0).collect();
    Ok(
        from_values(d, BandSource::Matches, max_disp)?.map(|r| BandReport {
            first_pass_ms: Some(found.millis),
            ..r
        }),
    )
}

/// A report of a band before any run.
fn report(
    band: DisparityBand,
    source: BandSource,
    hint_quantiles: Option<(f32, f32)>,
) -> BandReport {
    BandReport {
        band,
        initial: band,
        source,
        hint_quantiles,
        edge_fraction: (0.0, 0.0),
        widenings: 0,
        first_pass_ms: None,
    }
}

/// The band of disparities `d` (px, > 0): their quantiles widened by [`band_margin`];
/// `None` with fewer than [`MIN_BAND_HINTS`].
fn from_values(mut d: Vec<f32>, source: BandSource, max_disp: usize) -> Result<Option<BandReport>> {
    if d.len() < MIN_BAND_HINTS {
        return Ok(None);
    }
    d.sort_by(f32::total_cmp);
    let (lo, hi) = (
        quantile(&d, HINT_QUANTILE),
        quantile(&d, 1.0 - HINT_QUANTILE),
    );
    let m = band_margin(lo, hi);
    Ok(Some(report(
        DisparityBand::covering(lo - m, hi + m, max_disp)?,
        source,
        Some((lo, hi)),
    )))
}

/// Fractions of `disp`'s valid pixels within [`EDGE_PX`] of `band`'s low and high edges
/// (0 for an edge the band does not cut).
pub fn edge_fraction(disp: &Disparity, band: DisparityBand) -> (f64, f64) {
    let (lo, hi) = (band.start() as f32, (band.end() - 1) as f32);
    let (mut n, mut at_lo, mut at_hi) = (0usize, 0usize, 0usize);
    for &d in &disp.data {
        if !d.is_finite() {
            continue;
        }
        n += 1;
        at_lo += (band.cuts_low() && d < lo + EDGE_PX) as usize;
        at_hi += (band.cuts_high() && d > hi - EDGE_PX) as usize;
    }
    let n = n.max(1) as f64;
    (at_lo as f64 / n, at_hi as f64 / n)
}

/// The band to run again with after the edge check found `fractions`, `None` when no side
/// needs it.
pub fn widen(band: DisparityBand, fractions: (f64, f64)) -> Option<DisparityBand> {
    let by = (band.out_levels()).max(MIN_MARGIN_PX as usize);
    let low = if fractions.0 > EDGE_FRACTION { by } else { 0 };
    let high = if fractions.1 > EDGE_FRACTION { by } else { 0 };
    (low + high > 0).then(|| band.widened(low, high))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn choices_parse_and_bad_ones_are_refused() {
        assert_eq!("full".parse::<BandChoice>().unwrap(), BandChoice::Full);
        assert_eq!("auto".parse::<BandChoice>().unwrap(), BandChoice::Auto);
        assert_eq!(
            "0:96".parse::<BandChoice>().unwrap(),
            BandChoice::Range {
                min: 0.0,
                max: 96.0
            }
        );
        for bad in ["96:0", "-1:5", "x:5", "5", "nan:5", ""] {
            let e = bad.parse::<BandChoice>().unwrap_err().to_string();
            assert!(
                e.contains(&format!("'{bad}'")) && e.contains("MIN:MAX"),
                "{e}"
            );
        }
    }

    #[test]
    fn the_auto_band_holds_the_hints_but_not_their_outliers() {
        let (w, h) = (50, 40);
        let mut hints = SparseHints::empty(w, h);
        // 400 hints between 40 and 60 px and 2 outliers at 150 and 2 px.
        for i in 0..400 {
            hints.data[i * 5] = 40.0 + (i % 21) as f32;
        }
        hints.data[3] = 150.0;
        hints.data[8] = 2.0;
        let r = initial_band(BandChoice::Auto, Some(&hints), 192).unwrap();
        let band = r.band;
        assert_eq!(r.source, BandSource::Hints);
        assert_eq!(r.hint_quantiles, Some((40.0, 60.0)));
        // 40 - 64 < 0 -> 0; 60 + 64 = 124 -> 128.
        assert_eq!((band.start(), band.end()), (0, 128));
        assert_eq!(band_margin(40.0, 60.0), 64.0);
        assert_eq!(band_margin(0.0, 400.0), 100.0);
        // Too few hints: every level.
        let few = SparseHints {
            data: hints
                .data
                .iter()
                .map(|&d| if d == 150.0 { d } else { 0.0 })
                .collect(),
            ..hints.clone()
        };
        let r = initial_band(BandChoice::Auto, Some(&few), 192).unwrap();
        assert!(r.band.is_full());
        assert_eq!(r.source, BandSource::NoHints);
        let r = initial_band(
            BandChoice::Range {
                min: 10.0,
                max: 20.0,
            },
            None,
            192,
        )
        .unwrap();
        assert_eq!((r.band.start(), r.band.end()), (0, 32));
        assert_eq!(r.source, BandSource::Range);
    }

    #[test]
    fn piled_up_edges_widen_the_band_on_their_side() {
        let band = DisparityBand::covering(32.0, 79.0, 192).unwrap();
        assert_eq!((band.start(), band.end()), (32, 80));
        let mut d = Disparity::new(10, 10, vec![50.0; 100]).unwrap();
        assert_eq!(edge_fraction(&d, band), (0.0, 0.0));
        assert_eq!(widen(band, (0.0, 0.0)), None);
        // 3 % of the pixels at the top edge (78.5 > 79 - 2), one invalid pixel left out.
        d.data[..3].fill(78.5);
        d.data[99] = f32::NAN;
        let f = edge_fraction(&d, band);
        assert_eq!(f.0, 0.0);
        assert!((f.1 - 3.0 / 99.0).abs() < 1e-12, "{f:?}");
        // Widened by the band's width (48 px), at least the margin (64 px).
        let wider = widen(band, f).unwrap();
        assert_eq!((wider.start(), wider.end()), (32, 144));
        // At the network's own edge nothing is cut.
        let low = DisparityBand::covering(0.0, 63.0, 192).unwrap();
        d.data[..3].fill(0.5);
        assert_eq!(edge_fraction(&d, low).0, 0.0);
    }
}
