//! The disparity search band: which disparity levels one forward builds, aggregates and
//! regresses (beyond the paper; issue "fewer FLOPs").
//!
//! The official network searches every level `0..max_disp` for every image. Most scenes use a
//! fraction of that range, and the 3-D aggregation (most of a frame's arithmetic) is linear in
//! the number of levels, so a band that holds the scene's disparities costs proportionally
//! less. The band is the quarter-resolution levels `first..first + levels` of the full volume
//! (`total = max_disp / 4` levels); its full-resolution outputs are `4 first..4 (first +
//! levels)`.
//!
//! **Decisions** (measured against the full volume, see `tests/band.rs`):
//! - `first` and `levels` are multiples of [`BAND_ALIGN`] quarter levels (16 px): the
//!   hourglass halves the level axis twice, so `levels` must divide by 4, and with `first`
//!   aligned the band's 1/8 and 1/16 grids are sub-grids of the full volume's, so a scene
//!   inside the band gets the full volume's result up to what the zero padding at the band's
//!   edges changes.
//! - Upsampling along the levels uses the full volume's mapping from output level to quarter
//!   coordinate (it depends on `total` when `align_corners`), clamped into the band: the
//!   full band is then bit-identical to the unbanded network, and an inner band interpolates
//!   exactly as the full volume does away from its edges.

use crate::error::{Error, Result};

/// Quarter levels a band's start and width are multiples of (16 full-resolution px).
pub const BAND_ALIGN: usize = 4;

/// The disparity levels a forward searches (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DisparityBand {
    /// First quarter level (a multiple of [`BAND_ALIGN`]).
    pub first: usize,
    /// Number of quarter levels (a positive multiple of [`BAND_ALIGN`]).
    pub levels: usize,
    /// Quarter levels of the full volume (`max_disp / 4`).
    pub total: usize,
}

impl DisparityBand {
    /// Every level of a `max_disp` network: the official search.
    pub fn full(max_disp: usize) -> Self {
        Self {
            first: 0,
            levels: max_disp / 4,
            total: max_disp / 4,
        }
    }

    /// The smallest aligned band of a `max_disp` network that holds full-resolution
    /// disparities `lo..=hi` (clamped to the network's range). Errors on a range that is empty
    /// or not finite.
    pub fn covering(lo: f32, hi: f32, max_disp: usize) -> Result<Self> {
        if !(lo.is_finite() && hi.is_finite()) || hi < lo {
            return Err(Error::invalid(
                "disparity range",
                format!("{lo}:{hi} (expected finite MIN:MAX with MIN <= MAX)"),
            ));
        }
        let total = max_disp / 4;
        let unit = 4 * BAND_ALIGN;
        let last = (max_disp - 1) as f32;
        let lo = lo.clamp(0.0, last);
        let hi = hi.clamp(0.0, last);
        let start = (lo as usize / unit) * unit;
        // The level holding `hi` plus one, rounded up to the unit.
        let end = (hi.floor() as usize + 1).div_ceil(unit) * unit;
        let band = Self {
            first: start / 4,
            levels: (end - start) / 4,
            total,
        };
        // A network whose max_disp is not a multiple of 16: the last unit is cut to the volume.
        if band.first + band.levels > total {
            return Ok(Self::full(max_disp));
        }
        Ok(band)
    }

    /// Full-resolution levels of the output, `start()..end()`.
    pub fn start(&self) -> usize {
        4 * self.first
    }

    /// One past the last full-resolution level.
    pub fn end(&self) -> usize {
        4 * (self.first + self.levels)
    }

    /// Number of full-resolution output levels.
    pub fn out_levels(&self) -> usize {
        4 * self.levels
    }

    /// Whether this is every level of the network.
    pub fn is_full(&self) -> bool {
        self.first == 0 && self.levels == self.total
    }

    /// Whether the band's lower edge lies inside the network's range (so a pixel piled up
    /// there may have been cut off).
    pub fn cuts_low(&self) -> bool {
        self.first > 0
    }

    /// Whether the band's upper edge lies inside the network's range.
    pub fn cuts_high(&self) -> bool {
        self.first + self.levels < self.total
    }

    /// The fraction of the full volume's 3-D work this band does.
    pub fn work_fraction(&self) -> f64 {
        self.levels as f64 / self.total as f64
    }

    /// Checks that the band fits the volume and the network's alignment rules.
    pub fn validate(&self) -> Result<()> {
        let full = self.is_full();
        let aligned = self.first.is_multiple_of(BAND_ALIGN)
            && self.levels.is_multiple_of(BAND_ALIGN)
            && self.levels > 0;
        if self.first + self.levels > self.total || !(aligned || full) {
            return Err(Error::invalid(
                "disparity band",
                format!(
                    "quarter levels {}..{} of {} (start and width must be multiples of {} \
                     inside the volume)",
                    self.first,
                    self.first + self.levels,
                    self.total,
                    BAND_ALIGN
                ),
            ));
        }
        Ok(())
    }

    /// The band widened by `low` and `high` full-resolution px on each side (aligned
    /// outwards, clamped to the network's range).
    pub fn widened(&self, low: usize, high: usize) -> Self {
        let max_disp = 4 * self.total;
        let lo = self.start().saturating_sub(low) as f32;
        let hi = (self.end() - 1 + high).min(max_disp - 1) as f32;
        Self::covering(lo, hi, max_disp).unwrap_or(*self)
    }

    /// The taps `(i0, i1, lambda)` of each full-resolution output level along the level axis,
    /// indices into the band's quarter levels: the full volume's source coordinate with
    /// PyTorch's `align_corners` convention, shifted by `first` and clamped into the band.
    pub(crate) fn level_taps(&self, align_corners: bool) -> Vec<(usize, usize, f32)> {
        let (n_in, n_out) = (self.total, 4 * self.total);
        (self.start()..self.end())
            .map(|d| {
                let src = linear_source(d, n_in, n_out, align_corners);
                let last = self.levels - 1;
                let local = (src - self.first as f64).max(0.0);
                let i0 = (local.floor() as usize).min(last);
                let i1 = (i0 + 1).min(last);
                let lambda = if local.floor() as usize > last {
                    0.0
                } else {
                    (local - i0 as f64) as f32
                };
                (i0, i1, lambda)
            })
            .collect()
    }
}

/// Source coordinate of output index `dst` for 1-D linear resizing `n_in -> n_out`, with
/// PyTorch's conventions for `align_corners`: the one definition behind the levels' taps here
/// and the regression's upsampling along H and W (`net/regression.rs`).
pub(crate) fn linear_source(dst: usize, n_in: usize, n_out: usize, align_corners: bool) -> f64 {
    if align_corners {
        if n_out <= 1 {
            0.0
        } else {
            dst as f64 * (n_in as f64 - 1.0) / (n_out as f64 - 1.0)
        }
    } else {
        let scale = n_in as f64 / n_out as f64;
        ((dst as f64 + 0.5) * scale - 0.5).max(0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_full_band_has_the_networks_taps() {
        for ac in [true, false] {
            let full = DisparityBand::full(192);
            assert_eq!(
                full.level_taps(ac),
                crate::net::regression::linear_taps(48, 192, ac),
                "align_corners {ac}"
            );
            assert!(full.is_full() && !full.cuts_low() && !full.cuts_high());
        }
    }

    #[test]
    fn covering_bands_are_aligned_and_hold_the_range() {
        let b = DisparityBand::covering(8.2, 58.2, 192).unwrap();
        assert_eq!((b.start(), b.end(), b.levels), (0, 64, 16));
        assert!(!b.cuts_low() && b.cuts_high());
        let b = DisparityBand::covering(40.0, 100.0, 192).unwrap();
        assert_eq!((b.start(), b.end()), (32, 112));
        b.validate().unwrap();
        // Exactly on a unit boundary the level itself must be inside.
        let b = DisparityBand::covering(16.0, 47.0, 192).unwrap();
        assert_eq!((b.start(), b.end()), (16, 48));
        let b = DisparityBand::covering(0.0, 48.0, 192).unwrap();
        assert_eq!((b.start(), b.end()), (0, 64));
        // Clamped to the network.
        let b = DisparityBand::covering(-5.0, 400.0, 192).unwrap();
        assert!(b.is_full());
        assert_eq!(b.widened(16, 16), b);
        let w = DisparityBand::covering(40.0, 100.0, 192)
            .unwrap()
            .widened(20, 0);
        assert_eq!((w.start(), w.end()), (0, 112));
        assert!(
            (DisparityBand::covering(0.0, 63.0, 192)
                .unwrap()
                .work_fraction()
                - 1.0 / 3.0)
                .abs()
                < 1e-12
        );
    }

    #[test]
    fn bad_ranges_and_bands_are_refused() {
        let e = DisparityBand::covering(10.0, 5.0, 192)
            .unwrap_err()
            .to_string();
        assert!(e.contains("10:5") && e.contains("MIN <= MAX"), "{e}");
        assert!(DisparityBand::covering(f32::NAN, 5.0, 192).is_err());
        let bad = DisparityBand {
            first: 2,
            levels: 8,
            total: 48,
        };
        let e = bad.validate().unwrap_err().to_string();
        assert!(
            e.contains("2..10 of 48") && e.contains("multiples of 4"),
            "{e}"
        );
        let past = DisparityBand {
            first: 44,
            levels: 8,
            total: 48,
        };
        assert!(past.validate().is_err());
    }

    #[test]
    fn inner_band_taps_are_the_full_taps_shifted_inside_the_band() {
        for ac in [true, false] {
            let full = DisparityBand::full(192).level_taps(ac);
            let band = DisparityBand {
                first: 8,
                levels: 16,
                total: 48,
            };
            let taps = band.level_taps(ac);
            assert_eq!(taps.len(), 64);
            for (j, &(i0, i1, l)) in taps.iter().enumerate() {
                let (f0, f1, fl) = full[band.start() + j];
                assert!(i0 < 16 && i1 < 16);
                // Away from the edges the taps are the full volume's, shifted.
                if f0 >= 8 && f1 < 24 && f1 > f0 {
                    assert_eq!((i0 + 8, i1 + 8), (f0, f1), "level {j}, ac {ac}");
                    assert!((l - fl).abs() < 1e-6);
                }
            }
        }
    }
}
