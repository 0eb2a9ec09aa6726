//! Inference in horizontal strips of rows: the memory of a strip instead of the whole image.

use crate::error::{Error, Result};
#[cfg(test)]
use crate::io::image::Padding;

/// Horizontal strips for [`crate::StereoModel::predict_tiled`]: `rows` output rows per strip, run
/// with `overlap` rows of the image above and below as context.
///
/// Why strips of rows: the disparity search runs along rows, so a strip keeps every match
/// candidate; only vertical context is cut. What it costs: the 3-D hourglasses see at most
/// `overlap` rows across a strip border, and the SPP branch pools the strip rather than the
/// whole image (its largest pool covers 256x256 px), so the result is close to, not equal to,
/// the whole-image one (measured in the README). Peak memory grows with `rows + 2 * overlap`
/// instead of the image height. For guided inference an overlap of at least the expansion's
/// arm length `L` keeps every region that reaches a strip's own rows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tiling {
    /// Output rows per strip (> 0).
    pub rows: usize,
    /// Rows of context above and below each strip.
    pub overlap: usize,
}

/// One strip of [`Tiling`]: the image rows it runs on and the rows of the result it gives.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Strip {
    /// Image rows fed to the network.
    pub input: std::ops::Range<usize>,
    /// Rows of the result taken from this strip (inside `input`).
    pub output: std::ops::Range<usize>,
}

impl Tiling {
    /// The strips covering an image of `height` rows whose padding adds `pad_top` rows on top
    /// (to a multiple of 16): one strip (the whole image) when it fits `rows + 2 * overlap`;
    /// otherwise consecutive output ranges of about `rows` rows, each with at least `overlap`
    /// rows of context on each side where the image has them, and more where a strip would be
    /// shorter than `min_input` rows (the network's smallest input: first and last strips).
    ///
    /// Every boundary lies on the 16-row grid of the padded whole image, so each strip pads
    /// itself exactly as the whole image is padded (the first one) or not at all, and its 1/4
    /// and 1/16 grids are the whole image's: guidance reaches the same cells as without
    /// tiling.
    pub fn strips(&self, height: usize, min_input: usize, pad_top: usize) -> Result<Vec<Strip>> {
        if self.rows == 0 {
            return Err(Error::invalid(
                "tiling",
                "strips need at least one row (--tile-rows > 0)",
            ));
        }
        if height <= (self.rows + 2 * self.overlap).max(min_input) {
            return Ok(vec![Strip {
                input: 0..height,
                output: 0..height,
            }]);
        }
        // In padded rows, on the 16-row grid.
        let up = |v: usize| v.div_ceil(16) * 16;
        let (total, rows, overlap, min) = (
            height + pad_top,
            up(self.rows),
            up(self.overlap),
            up(min_input),
        );
        let image = |p: usize| p.saturating_sub(pad_top);
        Ok((0..total)
            .step_by(rows)
            .map(|start| {
                let end = (start + rows).min(total);
                let (mut a, mut b) = (start.saturating_sub(overlap), (end + overlap).min(total));
                if b - a < min {
                    // Widen towards whichever side has rows left.
                    b = (a + min).min(total);
                    a = b.saturating_sub(min);
                }
                Strip {
                    input: image(a)..image(b),
                    output: image(start)..image(end),
                }
            })
            .filter(|s| !s.output.is_empty())
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strips_cover_every_row_once_with_context_on_the_16_row_grid() {
        for (height, rows, overlap, min) in [
            (500, 128, 64, 256),
            (1080, 200, 48, 256),
            (300, 64, 32, 256),
            (700, 250, 0, 16),
        ] {
            let pad = Padding::to_multiple(height, 8, 16).top;
            let t = Tiling { rows, overlap };
            let strips = t.strips(height, min, pad).unwrap();
            assert!(strips.len() > 1, "{height} {rows}");
            let mut next = 0;
            for s in &strips {
                assert_eq!(s.output.start, next);
                next = s.output.end;
                assert!(s.input.start <= s.output.start && s.output.end <= s.input.end);
                assert!(s.input.end <= height);
                // The network's minimum, counting the first strip's padding.
                let padded = s.input.len() + if s.input.start == 0 { pad } else { 0 };
                assert!(padded >= min.min(height), "{s:?}");
                // At least `overlap` rows of context where the image has them.
                assert!(s.output.start - s.input.start >= overlap.min(s.output.start));
                assert!(s.input.end - s.output.end >= overlap.min(height - s.output.end));
                // On the padded image's 16-row grid.
                for b in [s.input.start, s.output.start] {
                    assert!(b == 0 || (b + pad).is_multiple_of(16), "{s:?} pad {pad}");
                }
                for b in [s.input.end, s.output.end] {
                    assert!(
                        b == height || (b + pad).is_multiple_of(16),
                        "{s:?} pad {pad}"
                    );
                }
            }
            assert_eq!(next, height);
        }
        // Fits one strip: the whole image.
        let one = Tiling {
            rows: 200,
            overlap: 30,
        }
        .strips(250, 256, 6)
        .unwrap();
        assert_eq!(
            one,
            vec![Strip {
                input: 0..250,
                output: 0..250
            }]
        );
        let e = Tiling {
            rows: 0,
            overlap: 3,
        }
        .strips(500, 256, 12)
        .unwrap_err()
        .to_string();
        assert!(e.contains("--tile-rows"), "{e}");
    }
}
