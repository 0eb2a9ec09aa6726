//! The hint prior's temperature chosen per image by the hints themselves (beyond the paper;
//! opt-in `prior_temp_auto`, its rule `docs/results/temp_auto/RULE.md`).
//!
//! The temperature `T` is the prior's one knob of "network against hints"
//! ([`crate::guidance::prior`]: the network's logits are divided by `T` where the prior acts).
//! Where the network is weak (weakly textured or cluttered scenes) a flat network distribution
//! lets correct hints decide; where it is strong a sharper one keeps what it sees well. No
//! fixed value suits both, but every kept hint is a measurement at a pixel the prior would
//! otherwise fill from its neighbours: leave it out, give its pixel the prior the other hints
//! give it, and see which candidate `T` brings the posterior closest to it ([`choose`]). The
//! network's logits there are its own (the guided checkpoint's hints act only through the
//! prior), so the test is exact on the network's side. The held-out priors are the
//! pipeline's own, from the other folds of the hints (`CheckedGuidance::held_out`): its
//! regions exactly, at 3/4 of the density. A first variant modelled each region by the
//! held-out hint's nearest same-colour neighbour and chose T = 1 wrongly at sparse hints: that
//! neighbour is often on another surface, which a cross-based region reaches only along a path
//! of its colour (`docs/results/temp_auto/RULE.md`).
//!
//! The folds, the cap, the tie, the minimum count and the choice among candidates
//! ([`better_than_current`]) are shared with the slope fit's radius chosen the same way
//! without the network (`pipeline::choose_slope_radius`, `expand_slope_auto`).

use crate::guidance::prior::HintPrior;

/// The temperatures tried, fixed by the rule and not tuned.
pub(crate) const CANDIDATES: [f32; 5] = [1.0, 1.5, 2.0, 3.0, 5.0];

/// At most this many kept hints are held out (evenly chosen): enough to rank five candidates.
pub(crate) const MAX_HELD_OUT: usize = 2000;

/// Folds of the held-out test: each fold's hints are judged by the prior of the other folds,
/// at 3/4 of the density (1.15x the distance to their judges; halves, 1.41x, leaned to the
/// network at sparse noisy hints: `docs/results/temp_auto/RULE.md`).
pub(crate) const FOLDS: usize = 4;

/// Fewer held-out hints than this keep the temperature as it is.
pub(crate) const MIN_HELD_OUT: usize = 20;

/// A candidate replaces the current temperature only when it brings the held-out hints closer
/// by more than this many px each on average (less is a tie, rounding).
pub(crate) const TIE_PX: f64 = 1e-3;

/// A held-out hint's error counts at most this many px: a kept outlier no more than a bad
/// pixel.
pub(crate) const CAP_PX: f32 = 3.0;

/// A kept hint with the prior the other folds of the hints give its pixel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct HeldOut {
    /// Pixel on the padded grid.
    pub y: usize,
    /// Pixel on the padded grid.
    pub x: usize,
    /// The hint's value.
    pub hint: f32,
    /// The other hints' value carried to the pixel.
    pub mu: f32,
    /// `ln A` of the prior at the pixel.
    pub log_gain: f32,
    /// The prior's width at the pixel.
    pub sigma: f32,
}

/// The candidate temperature under which the held-out hints' posteriors come closest to them
/// (the sum of their errors, each capped at 3 px), or `None` (keep the temperature as it is)
/// with fewer than 20 of them or where `current` ties the best ([`better_than_current`]).
/// `logits(y, x, fine)` writes the network's full-resolution logits of a padded-grid pixel to
/// `fine`, whose level 0 is `first`.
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
    better_than_current(&CANDIDATES, &errors, current, held.len())
}

/// The candidate with the smallest summed error over `held` held-out hints, or `None` where
/// `current` (if among the candidates) is within [`TIE_PX`] a hint of it: the choice of both
/// held-out tests.
pub(crate) fn better_than_current<T: Copy + PartialEq>(
    candidates: &[T],
    errors: &[f64],
    current: T,
    held: usize,
) -> Option<T> {
    let (best, err) = candidates
        .iter()
        .zip(errors)
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let at_current = candidates.iter().zip(errors).find(|(c, _)| **c == current);
    match at_current {
        Some((_, e)) if *e <= err + TIE_PX * held as f64 => None,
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

    /// The posterior is the regression's: the network's peak 50 logits high loses to a hint
    /// of log-odds 40 at T = 3 (50 / 3 against 40) and wins at T = 1.
    #[test]
    fn the_posterior_follows_the_temperature() {
        let l = peaked(64, 10, 50.0);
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
}
