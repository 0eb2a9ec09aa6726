//! Sparsity expansion (paper 3.3, SPEC §2 and §2.1): each hint grows a cross-based region
//! (Zhang et al. 2009) over pixels of similar colour, and every pixel of a region takes the
//! hint's disparity.
//!
//! Rules (the **decisions** of SPEC §2, documented where they are coded):
//! - colour difference = max over R, G, B of `|I_c(p) - I_c(anchor)|` on 0..255 values,
//!   always against the anchor (the hint pixel), never the previous pixel; a pixel passes if
//!   the difference is `<= tau`;
//! - the vertical arm first (up and down from the anchor), then a horizontal arm (left and
//!   right) from every pixel of the vertical segment; every arm stops at the first failure and
//!   has at most `L` pixels, the anchor not counted;
//! - overlaps: a pixel takes the hint with the smallest squared Euclidean distance (integer
//!   comparison); exact ties go to the hint first in row-major order; a hint pixel keeps its
//!   own hint (distance 0).
//!
//! Parallel with rayon and deterministic: regions are grown per hint in parallel, then each
//! row merges its runs with the total order `(dist², hint index)`, so the result does not
//! depend on the number of threads.

use rayon::prelude::*;

use super::fields::GuidanceFields;
use super::hints::SparseHints;
use crate::error::{Error, Result};

/// One horizontal run of a region: hint `hint`, row `y`, columns `xl..=xr`.
#[derive(Debug, Clone, Copy)]
struct Run {
    hint: u32,
    y: u32,
    xl: u32,
    xr: u32,
}

#[inline]
fn close(rgb: &[u8], i: usize, anchor: [u8; 3], tau: i32) -> bool {
    let p = &rgb[3 * i..3 * i + 3];
    let d = (p[0] as i32 - anchor[0] as i32)
        .abs()
        .max((p[1] as i32 - anchor[1] as i32).abs())
        .max((p[2] as i32 - anchor[2] as i32).abs());
    d <= tau
}

/// Expands `hints` over the colour image `rgb` (interleaved 8-bit RGB, `width x height`)
/// with colour threshold `tau` and arm length `length` (the paper's `L`).
pub fn cross_expand(
    rgb: &[u8],
    hints: &SparseHints,
    tau: f32,
    length: usize,
) -> Result<GuidanceFields> {
    let (w, h) = (hints.width, hints.height);
    if rgb.len() != w * h * 3 {
        return Err(Error::invalid(
            "sparsity expansion",
            format!(
                "image has {} bytes, hints are {w}x{h} (expected {} bytes)",
                rgb.len(),
                w * h * 3
            ),
        ));
    }
    // Differences are integers: `diff <= tau` is `diff <= floor(tau)`.
    let tau = if tau.is_nan() {
        -1
    } else {
        tau.floor().clamp(-1.0, 255.0) as i32
    };
    let list = hints.list();
    if list.len() >= u32::MAX as usize {
        return Err(Error::invalid("hints", "too many hints"));
    }
    // 1. Grow every region (independent per hint, in parallel).
    let runs: Vec<Vec<Run>> = list
        .par_chunks(512)
        .enumerate()
        .map(|(chunk, hs)| {
            let mut out = Vec::with_capacity(hs.len() * 8);
            for (k, hint) in hs.iter().enumerate() {
                let idx = (chunk * 512 + k) as u32;
                let (xi, yi) = (hint.x, hint.y);
                let a = 3 * (yi * w + xi);
                let anchor = [rgb[a], rgb[a + 1], rgb[a + 2]];
                let mut top = yi;
                while top > 0
                    && yi - (top - 1) <= length
                    && close(rgb, (top - 1) * w + xi, anchor, tau)
                {
                    top -= 1;
                }
                let mut bottom = yi;
                while bottom + 1 < h
                    && bottom + 1 - yi <= length
                    && close(rgb, (bottom + 1) * w + xi, anchor, tau)
                {
                    bottom += 1;
                }
                for y in top..=bottom {
                    let row = y * w;
                    let mut xl = xi;
                    while xl > 0 && xi - (xl - 1) <= length && close(rgb, row + xl - 1, anchor, tau)
                    {
                        xl -= 1;
                    }
                    let mut xr = xi;
                    while xr + 1 < w
                        && xr + 1 - xi <= length
                        && close(rgb, row + xr + 1, anchor, tau)
                    {
                        xr += 1;
                    }
                    out.push(Run {
                        hint: idx,
                        y: y as u32,
                        xl: xl as u32,
                        xr: xr as u32,
                    });
                }
            }
            out
        })
        .collect();
    // 2. Bucket the runs by row (counting sort; keeps hint order inside a row).
    let mut start = vec![0usize; h + 1];
    for r in runs.iter().flatten() {
        start[r.y as usize + 1] += 1;
    }
    for y in 0..h {
        start[y + 1] += start[y];
    }
    let mut fill = start.clone();
    let mut by_row = vec![
        Run {
            hint: 0,
            y: 0,
            xl: 0,
            xr: 0
        };
        start[h]
    ];
    for r in runs.iter().flatten() {
        let slot = &mut fill[r.y as usize];
        by_row[*slot] = *r;
        *slot += 1;
    }
    // 3. Merge per row (in parallel): smallest (dist², hint index) wins.
    let mut fields = GuidanceFields::empty(w, h);
    fields
        .disp
        .par_chunks_mut(w)
        .zip(fields.dist2.par_chunks_mut(w))
        .enumerate()
        .for_each(|(y, (disp_row, dist_row))| {
            let mut best = vec![u64::MAX; w];
            for r in &by_row[start[y]..start[y + 1]] {
                let hint = &list[r.hint as usize];
                let dy = y as i64 - hint.y as i64;
                let (xl, xr) = (r.xl as usize, r.xr as usize);
                for (x, slot) in best[xl..=xr].iter_mut().enumerate() {
                    let dx = (xl + x) as i64 - hint.x as i64;
                    let key = (((dx * dx + dy * dy) as u64) << 32) | r.hint as u64;
                    if key < *slot {
                        *slot = key;
                    }
                }
            }
            for x in 0..w {
                if best[x] != u64::MAX {
                    let hint = &list[(best[x] & 0xFFFF_FFFF) as usize];
                    disp_row[x] = hint.d;
                    dist_row[x] = (best[x] >> 32) as u32;
                }
            }
        });
    Ok(fields)
}

/// GSM's "hint only" fields: every hint pixel is guided with its own hint, nothing else
/// (the expansion machinery with `L = 0`).
pub fn hint_only(hints: &SparseHints) -> GuidanceFields {
    let mut f = GuidanceFields::empty(hints.width, hints.height);
    for (i, &d) in hints.data.iter().enumerate() {
        if d > 0.0 {
            f.disp[i] = d;
            f.dist2[i] = 0;
        }
    }
    f
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A grey image (three equal channels) from rows of values.
    fn grey(rows: &[&[u8]]) -> (Vec<u8>, usize, usize) {
        let (h, w) = (rows.len(), rows[0].len());
        let rgb = rows
            .iter()
            .flat_map(|r| r.iter().flat_map(|&v| [v, v, v]))
            .collect();
        (rgb, w, h)
    }

    fn hints_at(w: usize, h: usize, pts: &[(usize, usize, f32)]) -> SparseHints {
        let mut s = SparseHints::empty(w, h);
        for &(x, y, d) in pts {
            s.data[y * w + x] = d;
        }
        s
    }

    /// Region as a picture: '#' inside, '.' outside.
    fn picture(f: &GuidanceFields) -> Vec<String> {
        (0..f.height)
            .map(|y| {
                (0..f.width)
                    .map(|x| {
                        if f.in_region(y * f.width + x) {
                            '#'
                        } else {
                            '.'
                        }
                    })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn uniform_image_gives_a_square_of_side_2l_plus_1() {
        let (rgb, w, h) = grey(&[&[50u8; 9][..]; 9]);
        let f = cross_expand(&rgb, &hints_at(w, h, &[(4, 4, 7.0)]), 0.0, 2).unwrap();
        let p = picture(&f);
        assert_eq!(p[1], ".........");
        for row in &p[2..7] {
            assert_eq!(row, "..#####..");
        }
        assert_eq!(f.region_px(), 25);
        assert_eq!(f.dist2[2 * 9 + 2], 8); // corner: 2² + 2²
        assert_eq!(f.disp[6 * 9 + 6], 7.0);
    }

    #[test]
    fn paper_figure_3_rule_tau_3_l_2() {
        // Anchor 10 at (2, 2). Down: 9 passes, then 5 fails (|5 - 10| > 3); up: 12 and 8
        // pass and L = 2 stops there, so the vertical segment is rows 0..=3. Each of its
        // pixels then grows left and right against the anchor's 10 (7 and 13 pass: |3| <= 3).
        let (rgb, w, h) = grey(&[
            &[40, 40, 8, 11, 40],
            &[40, 9, 12, 40, 13],
            &[7, 11, 10, 12, 13],
            &[11, 10, 9, 10, 40],
            &[10, 10, 5, 10, 10],
        ]);
        let f = cross_expand(&rgb, &hints_at(w, h, &[(2, 2, 3.0)]), 3.0, 2).unwrap();
        assert_eq!(
            picture(&f),
            vec!["..##.", ".##..", "#####", "####.", "....."]
        );
    }

    #[test]
    fn arms_stop_at_the_first_failure() {
        let (rgb, w, h) = grey(&[&[10, 10, 10, 90, 10, 10, 10]]);
        let f = cross_expand(&rgb, &hints_at(w, h, &[(0, 0, 1.0)]), 3.0, 30).unwrap();
        assert_eq!(picture(&f), vec!["###...."]);
    }

    #[test]
    fn colours_are_compared_with_the_anchor_not_the_previous_pixel() {
        // Steps of 2 with tau 3: a previous-pixel rule would take the whole ramp.
        let (rgb, w, h) = grey(&[&[10, 12, 14, 16, 18]]);
        let f = cross_expand(&rgb, &hints_at(w, h, &[(0, 0, 1.0)]), 3.0, 30).unwrap();
        assert_eq!(picture(&f), vec!["##..."]);
    }

    #[test]
    fn colour_difference_is_the_channel_maximum() {
        let rgb = vec![
            100, 100, 100, // anchor
            103, 97, 103, // every channel within 3: passes
            100, 104, 100, // green 4 away: fails
            100, 100, 100,
        ];
        let f = cross_expand(&rgb, &hints_at(4, 1, &[(0, 0, 1.0)]), 3.0, 30).unwrap();
        assert_eq!(picture(&f), vec!["##.."]);
    }

    #[test]
    fn length_excludes_the_anchor() {
        let (rgb, w, h) = grey(&[&[10; 7]]);
        let f = cross_expand(&rgb, &hints_at(w, h, &[(3, 0, 1.0)]), 0.0, 1).unwrap();
        assert_eq!(picture(&f), vec!["..###.."]);
        let f = cross_expand(&rgb, &hints_at(w, h, &[(3, 0, 1.0)]), 0.0, 0).unwrap();
        assert_eq!(picture(&f), vec!["...#..."]);
    }

    #[test]
    fn horizontal_arms_start_from_every_pixel_of_the_vertical_segment_only() {
        // (1, 0) matches the anchor but sits above a failing pixel of column 1: it is not
        // reached (vertical first from the anchor, then horizontal from that segment).
        let (rgb, w, h) = grey(&[&[10, 10, 10], &[90, 10, 90], &[10, 10, 10]]);
        let f = cross_expand(&rgb, &hints_at(w, h, &[(0, 2, 1.0)]), 3.0, 30).unwrap();
        assert_eq!(picture(&f), vec!["...", "...", "###"]);
        // From (1, 2) the vertical arm goes up the middle column, so every row has an arm.
        let f = cross_expand(&rgb, &hints_at(w, h, &[(1, 2, 1.0)]), 3.0, 30).unwrap();
        assert_eq!(picture(&f), vec!["###", ".#.", "###"]);
    }

    #[test]
    fn overlaps_take_the_nearest_hint_and_exact_ties_the_first_in_row_major_order() {
        let (rgb, w, h) = grey(&[&[10; 9]]);
        let f = cross_expand(&rgb, &hints_at(w, h, &[(2, 0, 5.0), (6, 0, 9.0)]), 3.0, 30).unwrap();
        let d: Vec<f32> = f.disp.clone();
        assert_eq!(d, vec![5.0, 5.0, 5.0, 5.0, 5.0, 9.0, 9.0, 9.0, 9.0]);
        assert_eq!(f.dist2[4], 4); // tie at x = 4 goes to the hint at x = 2
                                   // 2-D tie: (2, 2) is 8 px² from both (4, 0) and (0, 4); (4, 0) comes first (row 0).
        let (rgb, w, h) = grey(&[&[10u8; 5][..]; 5]);
        let f = cross_expand(&rgb, &hints_at(w, h, &[(0, 4, 1.0), (4, 0, 2.0)]), 3.0, 30).unwrap();
        assert_eq!(f.disp[2 * 5 + 2], 2.0);
        // A hint pixel keeps its own hint.
        let f = cross_expand(&rgb, &hints_at(w, h, &[(1, 1, 3.0), (2, 1, 4.0)]), 3.0, 30).unwrap();
        assert_eq!((f.disp[6], f.dist2[6]), (3.0, 0));
        assert_eq!((f.disp[7], f.dist2[7]), (4.0, 0));
    }

    #[test]
    fn length_zero_is_hint_only() {
        let (rgb, w, h) = grey(&[&[10u8; 6][..]; 4]);
        let hints = hints_at(w, h, &[(1, 1, 3.0), (4, 2, 8.5)]);
        assert_eq!(
            cross_expand(&rgb, &hints, 15.0, 0).unwrap(),
            hint_only(&hints)
        );
    }

    #[test]
    fn identical_with_one_or_many_threads() {
        let (w, h) = (97, 61);
        let mut s = 12345u64;
        let mut next = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 33) as u32
        };
        // Blocky image with noise so that regions overlap in many ways.
        let rgb: Vec<u8> = (0..w * h)
            .flat_map(|i| {
                let base = (((i % w) / 7 + (i / w) / 5) % 4) as u8 * 40;
                let n = (next() % 6) as u8;
                [base + n, base, base + 2 * n]
            })
            .collect();
        let mut hints = SparseHints::empty(w, h);
        for _ in 0..300 {
            let i = next() as usize % (w * h);
            hints.data[i] = 1.0 + (next() % 100) as f32;
        }
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let many = rayon::ThreadPoolBuilder::new()
            .num_threads(4)
            .build()
            .unwrap();
        let a = one.install(|| cross_expand(&rgb, &hints, 15.0, 10).unwrap());
        let b = many.install(|| cross_expand(&rgb, &hints, 15.0, 10).unwrap());
        assert_eq!(a, b);
        assert!(a.region_px() > 300);
    }
}
