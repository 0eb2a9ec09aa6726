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
                for x in r.xl as usize..=r.xr as usize {
                    let dx = x as i64 - hint.x as i64;
                    let key = (((dx * dx + dy * dy) as u64) << 32) | r.hint as u64;
                    if key < best[x] {
                        best[x] = key;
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
