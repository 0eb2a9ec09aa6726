//! The hint prior's temperature chosen per image by the hints themselves (beyond the paper;
//! opt-in `prior_temp_auto`, its rule `docs/results/temp_auto/RULE.md`).
//!
//! The temperature `T` is the prior's one knob of "network against hints"
//! ([`crate::guidance::prior`]: the network's logits are divided by `T` where the prior acts).
//! Where the network is weak (weakly textured or cluttered scenes) a flat network distribution
//! lets correct hints decide; where it is strong a sharper one keeps what it sees well. No
//! fixed value suits both, but every kept hint is a measurement at a pixel the prior would
//! otherwise fill from its neighbours: leave it out, give its pixel the prior its nearest
//! neighbour would ([`held_out`]), and see which candidate `T` brings the posterior closest to
//! it ([`choose`]). The network's logits there are its own (the guided checkpoint's hints act
//! only through the prior), so the test is exact on the network's side.
//!
//! What the neighbour's prior approximates: the first layer's region is a cross-based
//! expansion; here it is the nearest other kept hint within the arm length whose pixel's colour
//! is within the colour threshold (each channel), carried along its slope, with the layer's
//! log-odds falling with the distance. The wide layer's reach limit (`prior_wide_reach`) is not
//! modelled.

use crate::guidance::prior::HintPrior;
use crate::guidance::SparseHints;
use crate::io::image::Padding;

/// The temperatures tried, fixed by the rule and not tuned.
pub(crate) const CANDIDATES: [f32; 5] = [1.0, 1.5, 2.0, 3.0, 5.0];

/// At most this many kept hints are held out (evenly chosen): enough to rank five candidates.
const MAX_HELD_OUT: usize = 2000;

/// Fewer held-out hints than this keep the temperature as it is.
const MIN_HELD_OUT: usize = 20;

/// A candidate replaces the current temperature only when it brings the held-out hints closer
/// by more than this many px each on average (less is a tie, rounding).
const TIE_PX: f64 = 1e-3;

/// A held-out hint's error counts at most this many px: a kept outlier no more than a bad
/// pixel.
const CAP_PX: f32 = 3.0;

/// One expansion layer as the held-out test models it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Layer {
    /// Colour threshold (each channel, 0..255).
    pub tau: u8,
    /// Arm length in px: neighbours farther than this in x or y are not in the region.
    pub length: usize,
    /// Log-odds `λ` at distance 0.
    pub logit: f32,
    /// Distance scale `v` in px: `ln A = λ - dist² / (2 v²)`.
    pub dist: f32,
}

/// A kept hint with the prior its nearest neighbour gives its pixel without it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct HeldOut {
    /// Pixel on the padded grid.
    pub y: usize,
    /// Pixel on the padded grid.
    pub x: usize,
    /// The hint's value.
    pub hint: f32,
    /// The neighbour's value carried to the pixel.
    pub mu: f32,
    /// `ln A` of the neighbour's layer at the pixel.
    pub log_gain: f32,
    /// The prior's width at the pixel.
    pub sigma: f32,
}

/// The held-out set of `hints` (the kept ones, image grid; `slopes` in `hints.list()` order,
/// empty for constant values) on the image `rgb`: each chosen hint with its nearest other
/// hint's prior, from the first of `layers` whose region holds one; hints that none reaches
/// are left out. `prior` gives the width at each pixel of the padded grid (`pad`).
pub(crate) fn held_out(
    rgb: &[u8],
    hints: &SparseHints,
    slopes: &[(f32, f32)],
    layers: &[Layer],
    prior: &HintPrior,
    pad: Padding,
) -> Vec<HeldOut> {
    let list = hints.list();
    let (w, h) = (hints.width, hints.height);
    let Some(reach) = layers.iter().map(|l| l.length).max() else {
        return Vec::new();
    };
    if list.len() < 2 || rgb.len() != 3 * w * h {
        return Vec::new();
    }
    // Hints bucketed on a grid of `cell` px, so each search reads only nearby cells.
    let cell = reach.clamp(8, 64);
    let (cw, ch) = (w.div_ceil(cell), h.div_ceil(cell));
    let mut buckets = vec![Vec::new(); cw * ch];
    for (k, q) in list.iter().enumerate() {
        buckets[(q.y / cell) * cw + q.x / cell].push(k);
    }
    let colour = |x: usize, y: usize| {
        let i = 3 * (y * w + x);
        [rgb[i], rgb[i + 1], rgb[i + 2]]
    };
    let step = list.len().div_ceil(MAX_HELD_OUT).max(1);
    let mut out = Vec::new();
    for (k, q) in list.iter().enumerate().step_by(step) {
        let own = colour(q.x, q.y);
        // Per layer, the nearest neighbour in its region: (distance², index).
        let mut best: Vec<Option<(usize, usize)>> = vec![None; layers.len()];
        let (cx0, cx1) = (
            q.x.saturating_sub(reach) / cell,
            (q.x + reach).min(w - 1) / cell,
        );
        let (cy0, cy1) = (
            q.y.saturating_sub(reach) / cell,
            (q.y + reach).min(h - 1) / cell,
        );
        for cy in cy0..=cy1 {
            for cx in cx0..=cx1 {
                for &j in &buckets[cy * cw + cx] {
                    if j == k {
                        continue;
                    }
                    let p = list[j];
                    let (dx, dy) = (p.x.abs_diff(q.x), p.y.abs_diff(q.y));
                    let d2 = dx * dx + dy * dy;
                    let c = colour(p.x, p.y);
                    let diff = (0..3).map(|ch| c[ch].abs_diff(own[ch])).max().unwrap_or(0);
                    for (layer, slot) in layers.iter().zip(best.iter_mut()) {
                        let inside = dx <= layer.length && dy <= layer.length && diff <= layer.tau;
                        if inside && slot.is_none_or(|(b, _)| d2 < b) {
                            *slot = Some((d2, j));
                        }
                    }
                }
            }
        }
        let Some((layer, (d2, j))) = layers
            .iter()
            .zip(&best)
            .find_map(|(l, b)| b.map(|b| (l, b)))
        else {
            continue;
        };
        let p = list[j];
        let (gx, gy) = slopes.get(j).copied().unwrap_or((0.0, 0.0));
        let mu = (p.d + gx * (q.x as f32 - p.x as f32) + gy * (q.y as f32 - p.y as f32)).max(0.0);
        let (y, x) = (q.y + pad.top, q.x);
        out.push(HeldOut {
            y,
            x,
            hint: q.d,
            mu,
            log_gain: layer.logit - d2 as f32 / (2.0 * layer.dist * layer.dist),
            sigma: prior.sigma_at(y * prior.width + x),
        });
    }
    out
}

/// The candidate temperature under which the held-out hints' posteriors come closest to them
/// (the sum of their errors, each capped at 3 px), or `None` (keep the temperature as it is)
/// with fewer than 20 of them or where `current` ties the best (within 0.001 px a hint). `logits(y, x, fine)` writes the
/// network's full-resolution logits of a padded-grid pixel to `fine`, whose level 0 is
/// `first`.
pub(crate) fn choose(
    held: &[HeldOut],
    levels: usize,
    first: usize,
    current: f32,
    mut logits: impl FnMut(usize, usize, &mut [f32]),
) -> Option<f32> {
    if held.len() < MIN_HELD_OUT || levels == 0 {
        return None;
    }
    let mut fine = vec![0f32; levels];
    let mut errors = [0f64; CANDIDATES.len()];
    for h in held {
        logits(h.y, h.x, &mut fine);
        for (t, e) in CANDIDATES.iter().zip(errors.iter_mut()) {
            let d = posterior_mean(&fine, first, *t, h.mu, h.log_gain, h.sigma);
            *e += (d - h.hint).abs().min(CAP_PX) as f64;
        }
    }
    let (best, err) = CANDIDATES
        .iter()
        .zip(errors)
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .expect("candidates");
    let kept = CANDIDATES
        .iter()
        .zip(errors)
        .find(|(t, _)| **t == current)
        .map(|(_, e)| e);
    match kept {
        Some(e) if e <= err + TIE_PX * held.len() as f64 => None,
        _ if *best == current => None,
        _ => Some(*best),
    }
}

/// The posterior mean of one pixel: softmax of `logits / temp` plus the prior's term
/// ([`HintPrior::term`]) over levels `first..`, then the soft-argmin; the regression's formula.
fn posterior_mean(logits: &[f32], first: usize, temp: f32, mu: f32, lg: f32, sigma: f32) -> f32 {
    let z: Vec<f32> = logits
        .iter()
        .enumerate()
        .map(|(k, &c)| c / temp + HintPrior::term(first + k, mu, lg, sigma))
        .collect();
    let max = z.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let (mut num, mut den) = (0f32, 0f32);
    for (k, v) in z.iter().enumerate() {
        let e = (v - max).exp();
        num += (first + k) as f32 * e;
        den += e;
    }
    num / den
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Logits of a network sure of level `at` (a peak `height` above a flat floor).
    fn peaked(levels: usize, at: usize, height: f32) -> Vec<f32> {
        (0..levels)
            .map(|l| if l == at { height } else { 0.0 })
            .collect()
    }

    fn held(hint: f32, mu: f32) -> HeldOut {
        HeldOut {
            y: 0,
            x: 0,
            hint,
            mu,
            log_gain: 40.0,
            sigma: 1.0,
        }
    }

    /// The posterior is the regression's: at temperature T the network's peak 40 logits high
    /// loses to a hint of log-odds 40 for T = 3, and wins for T = 1.
    #[test]
    fn the_posterior_follows_the_temperature() {
        let l = peaked(64, 10, 40.0);
        let at_hint = posterior_mean(&l, 0, 3.0, 30.0, 40.0, 1.0);
        assert!((at_hint - 30.0).abs() < 0.1, "{at_hint}");
        let at_net = posterior_mean(&l, 0, 1.0, 30.0, 40.0, 1.0);
        assert!((at_net - 10.0).abs() < 0.1, "{at_net}");
        // Levels counted from `first`.
        let shifted = posterior_mean(&l, 16, 1.0, 46.0, 40.0, 1.0);
        assert!((shifted - 26.0).abs() < 0.1, "{shifted}");
    }

    /// A network right where the neighbours' prior is wrong asks for a sharp network (T = 1);
    /// a wrong network and right neighbours for a flat one (T = 5); too few hints, or the
    /// current temperature among the best, keep it.
    #[test]
    fn the_choice_goes_to_what_predicts_the_held_out_hints() {
        // Network at the truth 10, the neighbour's value 2 px off: the sharper the better.
        let set: Vec<HeldOut> = (0..30).map(|_| held(10.0, 12.0)).collect();
        let right = peaked(64, 10, 10.0);
        let t = choose(&set, 64, 0, 3.0, |_, _, f| f.copy_from_slice(&right));
        assert_eq!(t, Some(1.0));
        // Network at 30, hint and neighbour at 10: the flattest.
        let set: Vec<HeldOut> = (0..30).map(|_| held(10.0, 10.0)).collect();
        let wrong = peaked(64, 30, 100.0);
        let t = choose(&set, 64, 0, 3.0, |_, _, f| f.copy_from_slice(&wrong));
        assert_eq!(t, Some(5.0));
        assert_eq!(
            choose(&set[..19], 64, 0, 3.0, |_, _, f| f.copy_from_slice(&wrong)),
            None,
            "19 held out: too few"
        );
        // Network and hints agree: every candidate gives the same error, the current stays.
        let agree = peaked(64, 10, 30.0);
        assert_eq!(
            choose(&set, 64, 0, 3.0, |_, _, f| f.copy_from_slice(&agree)),
            None
        );
    }

    /// Each hint's neighbour is the nearest one of its colour within the arm length, carried
    /// along its slope, with the first layer that holds one; a hint alone is left out.
    #[test]
    fn held_out_hints_take_their_nearest_same_colour_neighbour() {
        let (w, h) = (40, 10);
        let mut rgb = vec![0u8; 3 * w * h];
        for y in 0..h {
            for x in 0..w {
                let v = if x < 20 { 50 } else { 200 };
                rgb[3 * (y * w + x)..][..3].copy_from_slice(&[v, v, v]);
            }
        }
        let mut hints = SparseHints::empty(w, h);
        // Row 5: x 2, 8 and 18 on the dark half; 22 on the bright half; 39 alone far right.
        for (x, d) in [(2, 10.0), (8, 11.0), (18, 30.0), (22, 5.0), (39, 7.0)] {
            hints.data[5 * w + x] = d;
        }
        let slopes = vec![(0.5, 0.0), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0)];
        let first = Layer {
            tau: 15,
            length: 12,
            logit: 40.0,
            dist: 30.0,
        };
        let prior = HintPrior {
            batch: 1,
            height: h + 2,
            width: w,
            mu: vec![0.0; (h + 2) * w],
            log_gain: vec![f32::NEG_INFINITY; (h + 2) * w],
            sigma: 1.25,
            sigma_px: Vec::new(),
            temp: 3.0,
        };
        let pad = Padding { top: 2, right: 0 };
        let out = held_out(&rgb, &hints, &slopes, &[first], &prior, pad);
        // x 2 <- 8 (6 px); x 8 <- 2 along its slope 0.5: 10 + 3; x 18 <- 8 (10 px);
        // x 22: the dark 18 is not its colour, 39 is 17 px away: left out; so is 39.
        let got: Vec<(usize, f32, f32)> = out.iter().map(|o| (o.x, o.hint, o.mu)).collect();
        assert_eq!(
            got,
            vec![(2, 10.0, 11.0), (8, 11.0, 13.0), (18, 30.0, 11.0)]
        );
        assert!(out.iter().all(|o| o.y == 7 && o.sigma == 1.25));
        let lg = 40.0 - 36.0 / (2.0 * 900.0);
        assert!((out[0].log_gain - lg).abs() < 1e-5);
        // A wider second layer reaches 22 from 39 (17 px, any colour).
        let wide = Layer {
            tau: 255,
            length: 20,
            logit: 15.0,
            dist: 20.0,
        };
        let out = held_out(&rgb, &hints, &slopes, &[first, wide], &prior, pad);
        let far: Vec<(usize, f32)> = out
            .iter()
            .filter(|o| o.x >= 20)
            .map(|o| (o.x, o.mu))
            .collect();
        assert_eq!(far, vec![(22, 30.0), (39, 5.0)]);
        let lg = 15.0 - 16.0 / (2.0 * 400.0);
        assert!((out.iter().find(|o| o.x == 22).unwrap().log_gain - lg).abs() < 1e-5);
    }
}
