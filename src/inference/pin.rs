//! Clean hints pin the output (beyond the paper): where the consistency check finds the
//! hints clean, the pixels of their expansion region take the expanded hint's disparity
//! (along the hint's slope where `expand_slope` is on: `CheckedGuidance::expand`) instead of
//! the network's.
//!
//! Why: the hint prior before the soft-argmin pulls the network's distribution towards the
//! hint, but it is a soft pull: where the network is sure of another level, the output lands
//! between the two. With clean hints the expanded value is the better one there. On
//! generated scenes (`SyntheticConfig::VALIDATION`, 8 scenes, slant 0.2, the guided
//! checkpoint of 2026-12-24 step 400, clean hints), EPE inside the expansion region (tau 15, L 30), paste against
//! guided: 0.294 / 0.327 at 0.5 % hints, 0.150 / 0.164 at 2 %, 0.104 / 0.125 at 5 %, 0.079 /
//! 0.107 at 10 %. With noise the order turns: N(0, 0.2 px) 0.202 / 0.202 at 5 % and 0.187 /
//! 0.188 at 10 %, N(0, 0.3 px) 0.271 / 0.261 and 0.259 / 0.250, since the prior averages the
//! hint's noise with the network's estimate and paste copies it.
//!
//! Decision: only pixels within [`PIN_RADIUS_PX`] (6 px) of the hint whose value they take
//! are pinned. With the whole region pinned, sparse hints lost (generated scenes, the
//! checkpoint of 2026-12-24 step 600, EPE without / with pinning: 0.7600 / 0.7612 at 0.5 %,
//! 0.5000 / 0.4955 at 1 %, 0.3236 / 0.3142 at 2 %, 0.1828 / 0.1656 at 5 %, 0.1282 / 0.1037 at
//! 10 %), and on Motorcycle it cost 1.4 % at 0.5 % (1.100 -> 1.115): a region reaches up
//! to 30 px from its hint along a colour. Of 3, 6, 10 and 15 px, 6 was best or level at every
//! density on the generated scenes: 0.7568 / 0.4940 / 0.3135 / 0.1653 / 0.1035.
//!
//! What pinning cannot mend: the check drops 0.8-4.3 % of clean hints (one generated scene at
//! 0.5 %: 5 of 655; Motorcycle: 73 of 1716 at 0.5 %, 320 of 34,327 at 10 %). The pixels only a
//! dropped hint reaches keep the network's output; on that generated scene they held the gap
//! between guided and paste inside the region (whole regions pinned: 0.512 against 0.389; on
//! every pinned pixel the kept hints' expanded value equalled all the hints').
//!
//! Decision: hints count as clean when the check's noise estimate is below
//! [`CLEAN_NOISE_PX`] (the check estimates 0.03 px on clean generated hints, 0.09 on clean
//! Motorcycle hints, 0.56 with N(0, 0.5 px) noise); only the kept hints are expanded (the
//! outliers the check rejects pin nothing), with the tau and arm length of the guidance
//! config, the region the prior's first layer covers; nothing is pinned when the prior is
//! off (the paper's volume modes) or no hint is kept. The colour-weighted median filter
//! ([`super::median`]) leaves the same pixels as they are.

use crate::error::Result;
use crate::guidance::{CheckedGuidance, GuidanceFields};
use crate::io::disparity::Disparity;
use crate::io::image::RgbImage;

/// Hints whose estimated noise (px) is below this count as clean: their expansion region
/// pins the output ([`clean_region`]). One definition with the consistency check's.
pub use crate::guidance::consistency::CLEAN_NOISE_PX;

/// Pixels farther than this (px) from the hint whose value they take keep the network's
/// output ([`pin`]; module docs).
pub const PIN_RADIUS_PX: u32 = 6;

/// The expansion fields of the kept hints of `checked` over `left` when they pin the output:
/// the hint prior is on, at least one hint is kept and the noise estimate is below
/// [`CLEAN_NOISE_PX`]; `None` otherwise.
pub fn clean_region(
    left: &RgbImage,
    checked: &CheckedGuidance<'_>,
) -> Result<Option<GuidanceFields>> {
    let cfg = &checked.config;
    let clean = checked.noise_px.unwrap_or(0.0) < CLEAN_NOISE_PX;
    if !clean || !cfg.prior_params().active() || checked.hints.count() == 0 {
        return Ok(None);
    }
    Ok(Some(checked.expand(
        &left.to_rgb8(),
        cfg.tau,
        cfg.length,
    )?))
}

/// Sets every pixel of `disp` inside the region of `fields` (same size) and within
/// [`PIN_RADIUS_PX`] of its hint to its expanded hint disparity; returns how many pixels it
/// set.
pub fn pin(disp: &mut Disparity, fields: &GuidanceFields) -> usize {
    let mut n = 0;
    let max_dist2 = PIN_RADIUS_PX * PIN_RADIUS_PX;
    for (i, d) in disp.data.iter_mut().enumerate() {
        if fields.in_region(i) && fields.dist2[i] <= max_dist2 {
            *d = fields.disp[i];
            n += 1;
        }
    }
    n
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::guidance::SparseHints;

    fn flat(w: usize, h: usize) -> RgbImage {
        RgbImage {
            width: w,
            height: h,
            data: vec![0.5; w * h * 3],
        }
    }

    /// Clean hints pin their region to the hint's value; noisy hints, no prior or no kept
    /// hint pin nothing.
    #[test]
    fn clean_hints_pin_their_region_and_only_clean_ones() {
        let (w, h) = (9, 9);
        let left = flat(w, h);
        let mut hints = SparseHints::empty(w, h);
        hints.data[4 * w + 4] = 5.0;
        let mut cfg = crate::GuidanceConfig::new().with_prior_logit(Some(40.0));
        cfg.prior_noise = Some(0.05);
        let checked = CheckedGuidance {
            hints: std::borrow::Cow::Borrowed(&hints),
            config: cfg.clone(),
            given: 1,
            noise_px: Some(0.05),
            wide_reach: None,
            slopes: Vec::new(),
            slope_radius: None,
            area: None,
        };
        let fields = clean_region(&left, &checked)
            .unwrap()
            .expect("clean hints pin");
        let mut disp = Disparity::new(w, h, vec![2.0; w * h]).unwrap();
        // One colour and tau 15, arm 30: the whole 9x9 image is the hint's region.
        assert_eq!(pin(&mut disp, &fields), w * h);
        assert!(disp.data.iter().all(|&d| d == 5.0));
        assert!(fields.region_mask().iter().all(|&m| m));

        // The hints' own noise decides, not the prior's (less where the check drew them).
        let noisy = CheckedGuidance {
            noise_px: Some(0.3),
            ..checked.clone()
        };
        assert!(clean_region(&left, &noisy).unwrap().is_none(), "noisy");
        let off = CheckedGuidance {
            config: cfg.clone().with_prior_logit(Some(0.0)),
            ..checked.clone()
        };
        assert!(clean_region(&left, &off).unwrap().is_none(), "no prior");
        let none = SparseHints::empty(w, h);
        let empty = CheckedGuidance {
            hints: std::borrow::Cow::Borrowed(&none),
            ..checked
        };
        assert!(clean_region(&left, &empty).unwrap().is_none(), "no hints");
    }

    /// A hint's region stops at a colour edge, and only pixels within 6 px of the hint are
    /// pinned: the others keep the network's value.
    #[test]
    fn only_pixels_near_the_hint_and_of_its_colour_are_pinned() {
        let (w, h) = (20, 6);
        let mut left = flat(w, h);
        for y in 0..h {
            for x in 10..w {
                left.data[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&[0.95; 3]);
            }
        }
        let mut hints = SparseHints::empty(w, h);
        hints.data[3 * w + 2] = 7.5;
        let mut cfg = crate::GuidanceConfig::new().with_prior_logit(Some(40.0));
        cfg.prior_noise = Some(0.0);
        let checked = CheckedGuidance {
            hints: std::borrow::Cow::Borrowed(&hints),
            config: cfg,
            given: 1,
            noise_px: Some(0.0),
            wide_reach: None,
            slopes: Vec::new(),
            slope_radius: None,
            area: None,
        };
        let fields = clean_region(&left, &checked).unwrap().unwrap();
        let region = fields.region_mask();
        let mut disp = Disparity::new(w, h, vec![1.0; w * h]).unwrap();
        let n = pin(&mut disp, &fields);
        let mut want_n = 0;
        for y in 0..h {
            for x in 0..w {
                let near = (x as i64 - 2).pow(2) + (y as i64 - 3).pow(2) <= 36;
                assert_eq!(region[y * w + x], x < 10, "region ({x}, {y})");
                let pinned = x < 10 && near;
                want_n += usize::from(pinned);
                let want = if pinned { 7.5 } else { 1.0 };
                assert_eq!(disp.data[y * w + x], want, "({x}, {y})");
            }
        }
        assert_eq!(n, want_n);
        assert!(n > 20 && n < 10 * h, "{n}");
    }
}
