//! Sparse disparity hints: a full-resolution map where 0 means "no hint".

use std::path::Path;

use crate::error::{Error, Result};
use crate::io::disparity::Disparity;
use crate::rng::SplitMix64;

/// Sparse disparity hints for the left view, row-major `H x W`, 0 = no hint.
#[derive(Debug, Clone, PartialEq)]
pub struct SparseHints {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Hint disparity per pixel in pixels, 0 where there is none.
    pub data: Vec<f32>,
}

/// One hint: pixel and disparity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hint {
    /// Column.
    pub x: usize,
    /// Row.
    pub y: usize,
    /// Disparity in pixels.
    pub d: f32,
}

impl SparseHints {
    /// An empty hint map.
    pub fn empty(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            data: vec![0.0; width * height],
        }
    }

    /// The hints in row-major order (smaller y first, then smaller x): the order that breaks
    /// exact ties in sparsity expansion.
    pub fn list(&self) -> Vec<Hint> {
        use rayon::prelude::*;
        // Blocks of 32 rows scanned sequentially (an element-wise parallel filter spent more
        // time in rayon's plumbing than in the scan); concatenated in order, so the list
        // stays row-major.
        let w = self.width.max(1);
        let blocks: Vec<Vec<Hint>> = self
            .data
            .par_chunks(32 * w)
            .enumerate()
            .map(|(b, block)| {
                let mut out = Vec::new();
                for (i, &d) in block.iter().enumerate() {
                    if d > 0.0 {
                        let i = b * 32 * w + i;
                        out.push(Hint {
                            x: i % w,
                            y: i / w,
                            d,
                        });
                    }
                }
                out
            })
            .collect();
        blocks.concat()
    }

    /// Number of hints.
    pub fn count(&self) -> usize {
        self.data.iter().filter(|&&d| d > 0.0).count()
    }

    /// Reads hints: a KITTI-style 16-bit PNG (`d = value / 256`, 0 = none) or a PFM (0, NaN
    /// and inf = none). Values must be finite, > 0 and below `max_disp`: anything else is an
    /// error naming the file and the pixel, never a silent clamp.
    pub fn read(path: &Path, max_disp: usize) -> Result<Self> {
        let is_pfm = path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("pfm"));
        let d = if is_pfm {
            crate::io::disparity::read_pfm_raw(path)?
        } else {
            Disparity::read(path)?
        };
        // PFM: 0, NaN and inf mean "no hint"; negative values stay and fail validation.
        let data = d
            .data
            .iter()
            .map(|&v| {
                if v.is_nan() || v.is_infinite() {
                    0.0
                } else {
                    v
                }
            })
            .collect();
        let hints = Self {
            width: d.width,
            height: d.height,
            data,
        };
        hints
            .validate(max_disp)
            .map_err(|e| Error::bad_file(path, e.to_string()))?;
        Ok(hints)
    }

    /// Reads a depth map (16-bit PNG, `depth = value / depth_scale`, 0 = none) and converts
    /// it to disparity `d = focal * baseline / depth - doffs` (depth and baseline in the same
    /// unit).
    pub fn read_depth_png(
        path: &Path,
        depth_scale: f32,
        focal_px: f32,
        baseline: f32,
        doffs: f32,
        max_disp: usize,
    ) -> Result<Self> {
        if !(depth_scale > 0.0 && focal_px > 0.0 && baseline > 0.0) {
            return Err(Error::invalid(
                "depth conversion",
                "depth scale, focal length and baseline must be > 0",
            ));
        }
        let (w, h, raw) = crate::io::image::read_u16_png(path, "a depth PNG")?;
        let data = raw
            .into_iter()
            .map(|v| {
                if v == 0 {
                    0.0
                } else {
                    focal_px * baseline / (v as f32 / depth_scale) - doffs
                }
            })
            .collect();
        let hints = Self {
            width: w,
            height: h,
            data,
        };
        hints
            .validate(max_disp)
            .map_err(|e| Error::bad_file(path, e.to_string()))?;
        Ok(hints)
    }

    /// Checks every hint: finite, > 0 (0 = none) and below `max_disp`.
    pub fn validate(&self, max_disp: usize) -> Result<()> {
        for (i, &d) in self.data.iter().enumerate() {
            if d == 0.0 {
                continue;
            }
            let (x, y) = (i % self.width, i / self.width);
            if !d.is_finite() || d < 0.0 || d >= max_disp as f32 {
                return Err(Error::invalid(
                    "hints",
                    format!("hint {d} at pixel ({x}, {y}) is not a disparity in (0, {max_disp})"),
                ));
            }
        }
        Ok(())
    }

    /// Checks that the hints have the size of the image.
    pub fn check_size(&self, width: usize, height: usize) -> Result<()> {
        if (self.width, self.height) != (width, height) {
            return Err(Error::invalid(
                "hints",
                format!(
                    "size {}x{} differs from the image {width}x{height}",
                    self.width, self.height
                ),
            ));
        }
        Ok(())
    }

    /// Samples hints from ground truth: a uniformly random subset of `round(density * n)` of
    /// the `n` valid pixels (finite, > 0). For one seed the subsets are nested: a higher
    /// density keeps every hint of a lower one (one shuffle, then a prefix).
    pub fn sample_from_gt(gt: &Disparity, density: f64, seed: u64) -> Result<Self> {
        if !(0.0..=1.0).contains(&density) {
            return Err(Error::invalid(
                "hint density",
                format!("{density} is not in [0, 1]"),
            ));
        }
        let mut valid: Vec<usize> = (0..gt.data.len())
            .filter(|&i| Disparity::is_valid(gt.data[i]))
            .collect();
        let take = (density * valid.len() as f64).round() as usize;
        let mut rng = SplitMix64(seed);
        // Partial Fisher-Yates: the first `take` entries are a uniform sample, and the
        // permutation prefix does not depend on `take`, so densities nest.
        for i in 0..take {
            let j = i + (rng.next_u64() % (valid.len() - i) as u64) as usize;
            valid.swap(i, j);
        }
        let mut hints = Self::empty(gt.width, gt.height);
        for &i in &valid[..take] {
            hints.data[i] = gt.data[i];
        }
        Ok(hints)
    }

    /// The hints as a KITTI 16-bit PNG (`round(d * 256)`, 0 = none).
    pub fn write_png(&self, path: &Path) -> Result<()> {
        let data = self
            .data
            .iter()
            .map(|&d| if d > 0.0 { d } else { f32::NAN })
            .collect();
        Disparity::new(self.width, self.height, data)?.write_kitti_png(path)
    }

    /// Mask of pixels that carry a hint.
    pub fn mask(&self) -> Vec<bool> {
        self.data.iter().map(|&d| d > 0.0).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sampling_is_uniform_over_valid_pixels_and_nested() {
        let data: Vec<f32> = (0..10_000)
            .map(|i| {
                if i % 3 == 0 {
                    f32::NAN
                } else {
                    1.0 + (i % 50) as f32
                }
            })
            .collect();
        let gt = Disparity::new(100, 100, data).unwrap();
        let valid = gt.data.iter().filter(|v| !v.is_nan()).count();
        let a = SparseHints::sample_from_gt(&gt, 0.01, 7).unwrap();
        let b = SparseHints::sample_from_gt(&gt, 0.05, 7).unwrap();
        assert_eq!(a.count(), (0.01 * valid as f64).round() as usize);
        assert_eq!(b.count(), (0.05 * valid as f64).round() as usize);
        for i in 0..a.data.len() {
            if a.data[i] > 0.0 {
                assert_eq!(b.data[i], a.data[i], "not nested at {i}");
                assert!(i % 3 != 0, "hint on an invalid pixel");
            }
        }
        let c = SparseHints::sample_from_gt(&gt, 0.05, 8).unwrap();
        assert_ne!(b, c, "the seed must matter");
        assert_eq!(b, SparseHints::sample_from_gt(&gt, 0.05, 7).unwrap());
    }

    #[test]
    fn out_of_range_hints_are_errors_not_clamps() {
        let mut h = SparseHints::empty(4, 2);
        h.data[5] = 200.0;
        let e = h.validate(192).unwrap_err().to_string();
        assert!(e.contains("(1, 1)") && e.contains("200"), "{e}");
        h.data[5] = f32::INFINITY;
        assert!(h.validate(192).is_err());
        h.data[5] = -3.0;
        assert!(h.validate(192).is_err());
        h.data[5] = 191.5;
        assert!(h.validate(192).is_ok());
    }
}
