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
//! their pattern (derived, not measured: uniform hints ~0.3 x their mean spacing; scan lines
//! ~1/8 of the gap between lines; a grid ~0.28 x its cell; 1 px measured on generated scenes
//! with 10 % uniform hints), and gaps that cover less than 3/4 of the image do not move it. `q` comes from the whole image, once, so the strips of a tiled image use the
//! same reach. **Decision** (`docs/results/wide_reach/RULE.md`): off by default; it gains
//! inside the holes of richly textured generated scenes and loses where surfaces are weakly
//! textured, where the far-carried hints are what the network lacks.
//!
//! Beyond the reach, `prior_wide_texture` X keeps the wide layer where the image is weakly
//! textured ([`texture`] below X): where stereo is blind the far-carried hints are all there
//! is, where it sees the network's own answer stands.
//!
//! With noisy hints (`prior_wide_noise` G: their noise, the consistency check's estimate,
//! above G px) the reach is 0: the wide layer acts only where the image is weakly textured
//! (`prior_wide_texture`, 4 when unset). Each outlier the check lets through is carried up to
//! 60 px across colour differences up to 40; where stereo sees, the network's answer is the
//! better one. Decision and figures: `docs/results/wide_noise/RULE.md`.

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
/// farther than `reach` px from its nearest hint, but those that `keep` (by index).
pub(crate) fn limit_reach(
    fields: &mut GuidanceFields,
    hints: &SparseHints,
    reach: f64,
    keep: impl Fn(usize) -> bool,
) {
    assert_eq!(
        (fields.width, fields.height),
        (hints.width, hints.height),
        "the wide layer's fields and their hints share a size"
    );
    let r2 = reach * reach;
    for (i, e2) in nearest_hint_dist2(hints).into_iter().enumerate() {
        if e2 as f64 > r2 && !keep(i) {
            fields.disp[i] = 0.0;
            fields.dist2[i] = NO_DIST2;
        }
    }
}

/// Texture ([`texture`]) below which a pixel is weakly textured.
pub(crate) const WEAK_TEXTURE: f32 = 4.0;

/// The texture of each pixel of `rgb` (`w x h` RGB8, row-major): the 7x7 mean of |Sobel x|
/// of the grey image (0.299 R + 0.587 G + 0.114 B, 0..255), borders replicated. Below 4 is
/// weak: the definition of `benches/error_anatomy.py`, which puts 93 % of the pixels of the
/// generated scenes' weak surfaces and 0.1 % of their textured ones there.
pub(crate) fn texture(rgb: &[u8], w: usize, h: usize) -> Vec<f32> {
    assert_eq!(rgb.len(), w * h * 3, "an RGB8 image of w x h");
    let grey: Vec<f32> = rgb
        .chunks_exact(3)
        .map(|p| 0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32)
        .collect();
    let at = |x: isize, y: isize, v: &[f32]| {
        let (x, y) = (x.clamp(0, w as isize - 1), y.clamp(0, h as isize - 1));
        v[y as usize * w + x as usize]
    };
    // |Sobel x|: the column difference of the rows above, at and below, weighted 1, 2, 1.
    let mut sobel = vec![0f32; w * h];
    for y in 0..h as isize {
        for x in 0..w as isize {
            let dx = |dy: isize| at(x + 1, y + dy, &grey) - at(x - 1, y + dy, &grey);
            sobel[y as usize * w + x as usize] = (dx(-1) + 2.0 * dx(0) + dx(1)).abs();
        }
    }
    // The 7x7 mean, one direction at a time.
    let mut rows = vec![0f32; w * h];
    for y in 0..h as isize {
        for x in 0..w as isize {
            rows[y as usize * w + x as usize] = (-3..=3).map(|d| at(x + d, y, &sobel)).sum();
        }
    }
    let mut out = vec![0f32; w * h];
    for y in 0..h as isize {
        for x in 0..w as isize {
            let sum: f32 = (-3..=3).map(|d| at(x, y + d, &rows)).sum();
            out[y as usize * w + x as usize] = sum / 49.0;
        }
    }
    out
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
        let mut kept = fields.clone();
        limit_reach(&mut fields, &one, 3.5, |_| false);
        assert!((0..=3).all(|x| fields.in_region(x) && fields.disp[x] == 7.0));
        assert!((4..10).all(|x| !fields.in_region(x) && fields.disp[x] == 0.0));
        // What `keep` names stays beyond the reach too.
        limit_reach(&mut kept, &one, 3.5, |i| i == 6);
        assert!((0..10).all(|x| kept.in_region(x) == (x <= 3 || x == 6)));
    }

    #[test]
    fn texture_is_the_mean_absolute_horizontal_sobel() {
        // A grey ramp of 2 per column: Sobel x is (1 + 2 + 1) x (2 + 2) = 16 away from the
        // left and right borders (replicated: half there).
        let (w, h) = (20, 9);
        let ramp: Vec<u8> = (0..w * h).flat_map(|i| [2 * (i % w) as u8; 3]).collect();
        let t = texture(&ramp, w, h);
        for y in 0..h {
            for x in 4..w - 4 {
                assert!(
                    (t[y * w + x] - 16.0).abs() < 1e-3,
                    "({x}, {y}): {}",
                    t[y * w + x]
                );
            }
        }
        // A step from 0 to 100 between columns 9 and 10: Sobel x is 400 in those two columns
        // and 0 elsewhere, so 2 x 7 x 400 / 49 within 3 columns of both, 0 beyond 3 of either.
        let step: Vec<u8> = (0..w * h)
            .flat_map(|i| [if i % w < 10 { 0 } else { 100 }; 3])
            .collect();
        let t = texture(&step, w, h);
        let want = 2.0 * 7.0 * 400.0 / 49.0;
        assert!((t[4 * w + 9] - want).abs() < 1e-2, "{}", t[4 * w + 9]);
        assert!((t[4 * w + 7] - want).abs() < 1e-2, "{}", t[4 * w + 7]);
        assert!(t[4 * w + 5] == 0.0 && t[4 * w + 14] == 0.0);
        // Colour weights: pure green at 100 weighs 58.7.
        let green: Vec<u8> = (0..w * h)
            .flat_map(|i| if i % w < 10 { [0, 0, 0] } else { [0, 100, 0] })
            .collect();
        let t = texture(&green, w, h);
        assert!(
            (t[4 * w + 9] - want * 0.587).abs() < 1e-2,
            "{}",
            t[4 * w + 9]
        );
    }
}
