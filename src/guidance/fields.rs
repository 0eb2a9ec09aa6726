//! Per-pixel guidance fields and their passage to the 1/4 grid of the cost volume
//! (SPEC §2.1 "Padding" and "Downsampling to 1/4").

use rayon::prelude::*;

use crate::error::{Error, Result};

/// Marker for "no guidance" in [`GuidanceFields::dist2`].
pub const NO_DIST2: u32 = u32::MAX;

/// Full-resolution guidance: for each pixel the disparity of the hint it takes and the
/// squared distance to that hint (`NO_DIST2` outside every region).
#[derive(Debug, Clone, PartialEq)]
pub struct GuidanceFields {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Assigned hint disparity (full-resolution px), 0 outside every region.
    pub disp: Vec<f32>,
    /// Squared distance to the assigned hint in px², `NO_DIST2` outside every region.
    pub dist2: Vec<u32>,
}

impl GuidanceFields {
    /// Fields with no guidance anywhere.
    pub fn empty(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            disp: vec![0.0; width * height],
            dist2: vec![NO_DIST2; width * height],
        }
    }

    /// Whether pixel `i` is inside a region.
    pub fn in_region(&self, i: usize) -> bool {
        self.dist2[i] != NO_DIST2
    }

    /// One flag per pixel (row-major): whether it is inside a region.
    pub fn region_mask(&self) -> Vec<bool> {
        self.dist2.iter().map(|&d| d != NO_DIST2).collect()
    }

    /// Number of pixels inside a region.
    pub fn region_px(&self) -> usize {
        self.dist2.iter().filter(|&&d| d != NO_DIST2).count()
    }

    /// Pads like the images: `top` rows above, `right` columns on the right, no guidance there.
    pub fn pad(&self, top: usize, right: usize) -> Self {
        let (w, h) = (self.width + right, self.height + top);
        let mut out = Self::empty(w, h);
        for y in 0..self.height {
            let src = y * self.width;
            let dst = (y + top) * w;
            out.disp[dst..dst + self.width].copy_from_slice(&self.disp[src..src + self.width]);
            out.dist2[dst..dst + self.width].copy_from_slice(&self.dist2[src..src + self.width]);
        }
        out
    }

    /// Brings the (padded) fields to the 1/4 grid. Width and height must be multiples of 4.
    pub fn downsample(&self, mode: Downsample) -> Result<QuarterFields> {
        let (w4, h4) = quarter_size(self.width, self.height)?;
        let mut q = QuarterFields::empty(w4, h4);
        if w4 == 0 {
            return Ok(q);
        }
        q.region
            .par_chunks_mut(w4)
            .zip(q.disp.par_chunks_mut(w4))
            .zip(q.dist.par_chunks_mut(w4))
            .enumerate()
            .for_each(|(y4, ((region, disp), dist))| {
                for x4 in 0..w4 {
                    if let Some(i) = self.pick(mode, x4, y4) {
                        region[x4] = true;
                        disp[x4] = self.disp[i];
                        dist[x4] = (self.dist2[i] as f64).sqrt() as f32;
                    }
                }
            });
        Ok(q)
    }

    /// The full-resolution pixel that 1/4 cell (`x4`, `y4`) takes, if any.
    fn pick(&self, mode: Downsample, x4: usize, y4: usize) -> Option<usize> {
        let index = |dx: usize, dy: usize| (4 * y4 + dy) * self.width + 4 * x4 + dx;
        let (dx, dy) = mode.pick(|dx, dy| {
            let i = index(dx, dy);
            self.in_region(i).then(|| self.dist2[i])
        })?;
        Some(index(dx, dy))
    }
}

impl Downsample {
    /// The pixel `(dx, dy)` of a 4x4 cell that the cell takes, given each pixel's squared
    /// distance to its hint (`None` outside every region). The one definition of the rule,
    /// shared by [`GuidanceFields::downsample`] and the fused expansion.
    pub(crate) fn pick(
        self,
        dist2: impl Fn(usize, usize) -> Option<u32>,
    ) -> Option<(usize, usize)> {
        match self {
            // What nearest interpolation by 1/4 does: drops hints off the grid.
            Downsample::Nearest => dist2(0, 0).map(|_| (0, 0)),
            // The block pixel nearest to its own hint; ties: first in row-major order.
            // Branch-free: the smallest `dist² << 4 | raster position`.
            Downsample::Closest => {
                let mut order = u64::MAX;
                for dy in 0..4 {
                    for dx in 0..4 {
                        let o = dist2(dx, dy)
                            .map_or(u64::MAX, |d| ((d as u64) << 4) | (4 * dy + dx) as u64);
                        order = order.min(o);
                    }
                }
                (order != u64::MAX).then_some(((order & 3) as usize, ((order >> 2) & 3) as usize))
            }
        }
    }
}

/// The 1/4 grid of a padded `width x height` field, or an error unless both are multiples
/// of 4.
pub(crate) fn quarter_size(width: usize, height: usize) -> Result<(usize, usize)> {
    if !width.is_multiple_of(4) || !height.is_multiple_of(4) {
        return Err(Error::invalid(
            "guidance fields",
            format!("{width}x{height} is not a multiple of 4"),
        ));
    }
    Ok((width / 4, height / 4))
}

/// How full-resolution fields reach the 1/4 grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Downsample {
    /// Pixel (4·y, 4·x) of each block (Poggi et al.'s choice; a faithful GSM baseline).
    Nearest,
    /// **Decision** (SPEC §2): the block pixel with the smallest distance to its hint, so
    /// that dense expanded maps survive the 1/4 grid.
    Closest,
}

impl std::str::FromStr for Downsample {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "nearest" => Ok(Self::Nearest),
            "closest" => Ok(Self::Closest),
            o => Err(Error::invalid(
                "downsample",
                format!("'{o}' (expected nearest or closest)"),
            )),
        }
    }
}

/// Guidance on the 1/4 grid of the cost volume: per cell whether it is guided, the hint
/// disparity (full-resolution px) and the distance to the hint (full-resolution px).
#[derive(Debug, Clone, PartialEq)]
pub struct QuarterFields {
    /// Width of the 1/4 grid.
    pub width: usize,
    /// Height of the 1/4 grid.
    pub height: usize,
    /// Hint disparity in full-resolution pixels, 0 without guidance.
    pub disp: Vec<f32>,
    /// Distance to the hint in full-resolution pixels, 0 without guidance.
    pub dist: Vec<f32>,
    /// Whether the cell is guided.
    pub region: Vec<bool>,
}

impl QuarterFields {
    /// A grid without guidance.
    pub fn empty(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            disp: vec![0.0; width * height],
            dist: vec![0.0; width * height],
            region: vec![false; width * height],
        }
    }

    /// Number of guided cells.
    pub fn guided_cells(&self) -> usize {
        self.region.iter().filter(|&&r| r).count()
    }
}
