//! How far the hint prior's wide layer reaches into gaps in the hints (beyond the paper).
//!
//! The wide layer (`prior`, a second expansion with 60 px arms) carries a hint along a
//! same-colour arm to pixels the first expansion misses. With hints all over the image those
//! pixels lie between hints; where a sensor leaves a gap (a hole in a LiDAR return, the rows
//! above a forward LiDAR's band) the arms carry the hints on the gap's border deep into it,
//! where nothing checks them and the network, which had those pixels right, is overridden
//! (Motorcycle, 4 holes of 0.2 x the height: guided 1.16-1.19x the unguided network inside
//! them, 0.97-1.01x without the wide layer).
//!
//! What tells a gap from ordinary coverage is `e`, a pixel's distance to its nearest hint (any
//! hint, not the one the expansion assigned): with hints all over, `e` stays below their
//! spacing; inside a gap it grows with the depth into the gap. The option
//! (`prior_wide_reach` K): the wide layer acts only where `e <= K q`, `q` the 25th percentile
//! of `e` over the pixels without a hint. That percentile is the hints' own spacing, whatever
//! their pattern (uniform hints: ~0.3 x their mean spacing; scan lines: ~1/8 of the gap
//! between lines; a grid: ~0.28 x its cell), and gaps that cover less than 3/4 of the image do
//! not move it. `q` comes from the whole image, once, so the strips of a tiled image use the
//! same reach. **Decision** (`docs/results/wide_reach/RULE.md`): off by default; it gains
//! inside the holes of richly textured generated scenes and loses where surfaces are weakly
//! textured, where the far-carried hints are what the network lacks.

use super::fields::{GuidanceFields, NO_DIST2};
use super::SparseHints;

/// Squared Euclidean distance in px² from each pixel to its nearest hint, exact; `NO_DIST2`
/// everywhere in an image without hints. Two passes (Felzenszwalb and Huttenlocher's
/// distance transform of sampled functions): the distance to the nearest hint of each
/// column, then per row the lower envelope of the parabolas `(x - x')² + g(x')²`.
pub(crate) fn nearest_hint_dist2(hints: &SparseHints) -> Vec<u32> {
    let (w, h) = (hints.width, hints.height);
    let has = |i: usize| hints.data[i] > 0.0;
    // Column pass: vertical distance to the nearest hint of the column (u32::MAX: none).
    let mut col = vec![u32::MAX; w * h];
    for x in 0..w {
        let mut last = None;
        for y in 0..h {
            if has(y * w + x) {
                last = Some(y);
            }
            if let Some(l) = last {
                col[y * w + x] = (y - l) as u32;
            }
        }
        let mut next = None;
        for y in (0..h).rev() {
            if has(y * w + x) {
                next = Some(y);
            }
            if let Some(n) = next {
                let i = y * w + x;
                col[i] = col[i].min((n - y) as u32);
            }
        }
    }
    // Row pass over the columns that have a hint: `v` the parabolas of the envelope, `z[k]`
    // where parabola `v[k]` starts to be the lowest.
    let mut out = vec![NO_DIST2; w * h];
    let (mut v, mut z) = (Vec::<usize>::with_capacity(w), Vec::<f64>::with_capacity(w));
    for y in 0..h {
        let g2 = |x: usize| {
            let g = col[y * w + x] as f64;
            g * g
        };
        v.clear();
        z.clear();
        for q in (0..w).filter(|&x| col[y * w + x] != u32::MAX) {
            let fq = g2(q) + (q * q) as f64;
            let mut s = f64::NEG_INFINITY;
            while let Some(&p) = v.last() {
                s = (fq - g2(p) - (p * p) as f64) / (2.0 * (q - p) as f64);
                if s <= z[z.len() - 1] {
                    v.pop();
                    z.pop();
                    s = f64::NEG_INFINITY;
                } else {
                    break;
                }
            }
            v.push(q);
            z.push(s);
        }
        if v.is_empty() {
            continue;
        }
        let mut k = 0;
        for x in 0..w {
            while k + 1 < v.len() && z[k + 1] < x as f64 {
                k += 1;
            }
            let dx = x.abs_diff(v[k]) as u64;
            let g = col[y * w + v[k]] as u64;
            out[y * w + x] = (dx * dx + g * g).min(NO_DIST2 as u64 - 1) as u32;
        }
    }
    out
}

/// The wide layer's reach in px: `k` times the 25th percentile of the distance to the
/// nearest hint over the pixels without one ([`nearest_hint_dist2`]); `None` (no limit) for
/// `k <= 0` or hints that leave no pixel without a hint or have none.
pub(crate) fn wide_reach(hints: &SparseHints, k: f64) -> Option<f64> {
    if k <= 0.0 {
        return None;
    }
    let mut e2: Vec<u32> = nearest_hint_dist2(hints)
        .into_iter()
        .filter(|&d| d > 0 && d != NO_DIST2)
        .collect();
    if e2.is_empty() {
        return None;
    }
    let at = e2.len() / 4;
    let (_, q2, _) = e2.select_nth_unstable(at);
    Some(k * (*q2 as f64).sqrt())
}

/// Takes out of `fields` (the wide layer's expansion of `hints`, of their size) every pixel
/// farther than `reach` px from its nearest hint.
pub(crate) fn limit_reach(fields: &mut GuidanceFields, hints: &SparseHints, reach: f64) {
    assert_eq!(
        (fields.width, fields.height),
        (hints.width, hints.height),
        "the wide layer's fields and their hints share a size"
    );
    let r2 = reach * reach;
    for (i, e2) in nearest_hint_dist2(hints).into_iter().enumerate() {
        if e2 as f64 > r2 {
            fields.disp[i] = 0.0;
            fields.dist2[i] = NO_DIST2;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    fn brute(hints: &SparseHints) -> Vec<u32> {
        let (w, h) = (hints.width, hints.height);
        let pts: Vec<(usize, usize)> = (0..w * h)
            .filter(|&i| hints.data[i] > 0.0)
            .map(|i| (i % w, i / w))
            .collect();
        (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                pts.iter()
                    .map(|&(a, b)| (x.abs_diff(a).pow(2) + y.abs_diff(b).pow(2)) as u32)
                    .min()
                    .unwrap_or(NO_DIST2)
            })
            .collect()
    }

    #[test]
    fn the_distance_transform_is_exact() {
        let mut rng = SplitMix64(7);
        for (w, h, n) in [
            (31, 17, 1),
            (31, 17, 5),
            (40, 23, 60),
            (9, 40, 3),
            (1, 12, 2),
        ] {
            let mut hints = SparseHints::empty(w, h);
            for _ in 0..n {
                let i = (rng.next_u64() % (w * h) as u64) as usize;
                hints.data[i] = 3.0;
            }
            assert_eq!(
                nearest_hint_dist2(&hints),
                brute(&hints),
                "{w}x{h}, {n} hints"
            );
        }
        // No hint: no distance anywhere.
        let none = SparseHints::empty(6, 4);
        assert!(nearest_hint_dist2(&none).iter().all(|&d| d == NO_DIST2));
    }

    #[test]
    fn the_reach_follows_the_hints_spacing_and_cuts_only_far_pixels() {
        // A hint every 4th pixel of every 4th row of a 17x17 image: 80 of the 264 pixels
        // without a hint are next to one, so the 25th percentile (the 67th smallest) is 1.
        let lattice = |n: usize, step: usize| {
            let mut hints = SparseHints::empty(n, n);
            for y in (0..n).step_by(step) {
                for x in (0..n).step_by(step) {
                    hints.data[y * n + x] = 5.0;
                }
            }
            hints
        };
        let grid = lattice(17, 4);
        let r = wide_reach(&grid, 3.0).unwrap();
        assert!((r - 3.0).abs() < 1e-9, "{r}");
        // Twice the spacing: the percentile of the brute-force distances, about twice as far.
        let sparse = lattice(33, 8);
        let mut e2: Vec<u32> = brute(&sparse).into_iter().filter(|&d| d > 0).collect();
        e2.sort_unstable();
        let want = 3.0 * (e2[e2.len() / 4] as f64).sqrt();
        let r2 = wide_reach(&sparse, 3.0).unwrap();
        assert!((r2 - want).abs() < 1e-9 && r2 > 1.9 * r, "{r2} {want}");
        assert_eq!(wide_reach(&grid, 0.0), None, "0: no limit");
        assert_eq!(wide_reach(&SparseHints::empty(4, 4), 3.0), None, "no hints");

        // The cut: a pixel 3 px from its nearest hint stays, one 4 px away goes.
        let mut one = SparseHints::empty(10, 1);
        one.data[0] = 7.0;
        let mut fields = GuidanceFields::empty(10, 1);
        for x in 0..10 {
            fields.disp[x] = 7.0;
            fields.dist2[x] = (x * x) as u32;
        }
        limit_reach(&mut fields, &one, 3.5);
        assert!((0..=3).all(|x| fields.in_region(x) && fields.disp[x] == 7.0));
        assert!((4..10).all(|x| !fields.in_region(x) && fields.disp[x] == 0.0));
    }
}
