//! Hint-consistency check before expansion (beyond the paper): a hint that disagrees with
//! the hints around it on the same surface is dropped before it can be expanded over a whole
//! region.
//!
//! **Decision**: the neighbours of hint `i` are the hints within `radius` px (Chebyshev; by
//! default three mean hint spacings, see `GuidanceConfig::consistent_hints`)
//! whose pixel colour is within the expansion's `tau` of `i`'s (max over R, G, B on 0..255,
//! as the expansion compares colours: the same surface, most likely). With at least
//! [`MIN_NEIGHBOURS`] of them, `i` is dropped when `|d_i - median_j d_j| > threshold`. Fewer
//! neighbours: kept (nothing to compare with). The median, not the mean, so that one outlier
//! does not make its neighbours look wrong; the decision for each hint uses the original
//! hints, so the order does not matter. On a slanted surface the neighbours lie on both
//! sides, so their median stays close to the hint's own value.

use rayon::prelude::*;

use crate::error::Result;
use crate::guidance::hints::SparseHints;
use crate::io::image::RgbImage;

/// Fewest same-colour neighbours a hint needs to be judged.
pub(crate) const MIN_NEIGHBOURS: usize = 3;

/// The hints that pass the check, and how many were dropped. `threshold` in px, `radius` in
/// px, `tau` on 0..255.
pub fn reject_inconsistent(
    left: &RgbImage,
    hints: &SparseHints,
    threshold: f32,
    radius: usize,
    tau: f32,
) -> Result<(SparseHints, usize)> {
    hints.check_size(left.width, left.height)?;
    let rgb = left.to_rgb8();
    let list = hints.list();
    let (w, h) = (hints.width, hints.height);
    let cell = radius.max(1);
    let (gw, gh) = (w.div_ceil(cell), h.div_ceil(cell));
    // Hints bucketed in cells of `radius` px: the neighbours lie in the 3x3 cells around.
    let mut grid: Vec<Vec<u32>> = vec![Vec::new(); gw * gh];
    for (k, p) in list.iter().enumerate() {
        grid[(p.y / cell) * gw + p.x / cell].push(k as u32);
    }
    let colour = |x: usize, y: usize| {
        let i = 3 * (y * w + x);
        [rgb[i] as f32, rgb[i + 1] as f32, rgb[i + 2] as f32]
    };
    let drop: Vec<bool> = list
        .par_iter()
        .map_init(Vec::new, |near: &mut Vec<f32>, p| {
            near.clear();
            let c = colour(p.x, p.y);
            let (cx, cy) = (p.x / cell, p.y / cell);
            for gy in cy.saturating_sub(1)..(cy + 2).min(gh) {
                for gx in cx.saturating_sub(1)..(cx + 2).min(gw) {
                    for &k in &grid[gy * gw + gx] {
                        let q = list[k as usize];
                        if (q.x, q.y) == (p.x, p.y)
                            || q.x.abs_diff(p.x) > radius
                            || q.y.abs_diff(p.y) > radius
                        {
                            continue;
                        }
                        let cq = colour(q.x, q.y);
                        let diff = (0..3).map(|i| (cq[i] - c[i]).abs()).fold(0f32, f32::max);
                        if diff <= tau {
                            near.push(q.d);
                        }
                    }
                }
            }
            if near.len() < MIN_NEIGHBOURS {
                return false;
            }
            let mid = near.len() / 2;
            let (_, median, _) = near.select_nth_unstable_by(mid, f32::total_cmp);
            (p.d - *median).abs() > threshold
        })
        .collect();
    let mut out = hints.clone();
    let mut dropped = 0;
    for (p, &d) in list.iter().zip(&drop) {
        if d {
            out.data[p.y * w + p.x] = 0.0;
            dropped += 1;
        }
    }
    Ok((out, dropped))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two surfaces side by side (grey 60 at 20 px, grey 200 at 50 px, a slant on the
    /// left one), hints every 3 px.
    fn scene() -> (RgbImage, SparseHints) {
        let (w, h) = (60, 30);
        let mut data = Vec::with_capacity(3 * w * h);
        let mut hints = SparseHints::empty(w, h);
        for y in 0..h {
            for x in 0..w {
                let v: u8 = if x < 30 { 60 } else { 200 };
                data.extend([v, v, v]);
                if x % 3 == 0 && y % 3 == 0 {
                    hints.data[y * w + x] = if x < 30 { 20.0 + 0.2 * x as f32 } else { 50.0 };
                }
            }
        }
        (RgbImage::from_rgb8(w, h, &data).unwrap(), hints)
    }

    #[test]
    fn outliers_go_edges_and_slants_stay() {
        let (img, mut hints) = scene();
        // A gross outlier on each surface, and a left-surface hint next to the edge with the
        // right surface's value (what LiDAR parallax does).
        hints.data[9 * 60 + 9] = 80.0;
        hints.data[12 * 60 + 45] = 5.0;
        hints.data[15 * 60 + 27] = 50.0;
        let (kept, dropped) = reject_inconsistent(&img, &hints, 3.0, 8, 15.0).unwrap();
        assert_eq!(dropped, 3, "exactly the three wrong hints");
        for i in [9 * 60 + 9, 12 * 60 + 45, 15 * 60 + 27] {
            assert_eq!(kept.data[i], 0.0, "hint {i} kept");
        }
        // Everything else stays, the slant (0.2 px a pixel, 1.6 px over the radius) and the
        // hints on both sides of the edge included.
        assert_eq!(kept.count(), hints.count() - 3);
    }

    #[test]
    fn lonely_hints_are_kept() {
        let (img, _) = scene();
        let mut hints = SparseHints::empty(60, 30);
        hints.data[5 * 60 + 5] = 20.0;
        hints.data[5 * 60 + 8] = 90.0;
        let (kept, dropped) = reject_inconsistent(&img, &hints, 3.0, 8, 15.0).unwrap();
        assert_eq!((dropped, kept), (0, hints));
    }
}
