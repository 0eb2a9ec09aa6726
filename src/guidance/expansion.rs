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
//! Parallel with rayon and deterministic: the image is cut into bands of rows; each band
//! grows (the part inside the band of) every region that reaches it and keeps, per pixel,
//! the smallest `(dist², hint index)`, a total order, so the result does not depend on the
//! number of threads or on the order of the work. The colour tests of a row run branch-free
//! over the arm's window so that the compiler vectorises them (AVX2 where the CPU has it,
//! chosen at run time).

use rayon::prelude::*;

use super::fields::GuidanceFields;
use super::hints::{Hint, SparseHints};
use crate::error::{Error, Result};

/// Rows per parallel band.
const BAND: usize = 8;

/// The image as three planes, for vectorisable colour tests.
struct Planes {
    r: Vec<u8>,
    g: Vec<u8>,
    b: Vec<u8>,
}

impl Planes {
    fn new(rgb: &[u8]) -> Self {
        let n = rgb.len() / 3;
        let (mut r, mut g, mut b) = (vec![0; n], vec![0; n], vec![0; n]);
        for (i, p) in rgb.chunks_exact(3).enumerate() {
            r[i] = p[0];
            g[i] = p[1];
            b[i] = p[2];
        }
        Self { r, g, b }
    }

    /// Channel-max colour difference to `anchor` is at most `tau`.
    #[inline(always)]
    fn close(&self, i: usize, anchor: [u8; 3], tau: u8) -> bool {
        self.r[i].abs_diff(anchor[0]) <= tau
            && self.g[i].abs_diff(anchor[1]) <= tau
            && self.b[i].abs_diff(anchor[2]) <= tau
    }

    /// `pass[k] = 1` where pixel `start + k` is within `tau` of `anchor` (branch-free, so
    /// the compiler vectorises it).
    #[inline(always)]
    fn pass_row(&self, start: usize, pass: &mut [u8], anchor: [u8; 3], tau: u8) {
        let n = pass.len();
        let (r, g, b) = (
            &self.r[start..start + n],
            &self.g[start..start + n],
            &self.b[start..start + n],
        );
        let [ar, ag, ab] = anchor;
        for k in 0..n {
            // |a - b| as max - min keeps every step in 8-bit lanes.
            let dr = r[k].max(ar) - r[k].min(ar);
            let dg = g[k].max(ag) - g[k].min(ag);
            let db = b[k].max(ab) - b[k].min(ab);
            pass[k] = (dr.max(dg).max(db) <= tau) as u8;
        }
    }
}

/// Merge keys: `dist² << shift | hint index`, compared as integers (smaller wins). `u32`
/// when both fit (L <= 45 and fewer than 2^20 hints), else `u64`.
trait Key: Copy + Ord + Send + Sync {
    const NONE: Self;
    fn make(dist2: u32, idx: u32) -> Self;
    fn dist2(self) -> u32;
    fn index(self) -> usize;
}

impl Key for u32 {
    const NONE: Self = u32::MAX;
    #[inline(always)]
    fn make(dist2: u32, idx: u32) -> Self {
        (dist2 << 20) | idx
    }
    fn dist2(self) -> u32 {
        self >> 20
    }
    fn index(self) -> usize {
        (self & 0xF_FFFF) as usize
    }
}

impl Key for u64 {
    const NONE: Self = u64::MAX;
    #[inline(always)]
    fn make(dist2: u32, idx: u32) -> Self {
        ((dist2 as u64) << 32) | idx as u64
    }
    fn dist2(self) -> u32 {
        (self >> 32) as u32
    }
    fn index(self) -> usize {
        (self & 0xFFFF_FFFF) as usize
    }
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
    if tau < 0.0 || tau.is_nan() {
        // Nothing passes the colour test: each region is its hint pixel.
        return Ok(hint_only(hints));
    }
    // Differences are integers in 0..=255: `diff <= tau` is `diff <= floor(tau)`.
    let tau = tau.floor().min(255.0) as u8;
    let list = hints.list();
    if list.len() >= u32::MAX as usize {
        return Err(Error::invalid("hints", "too many hints"));
    }
    let length = length.min(w.max(h));
    let planes = Planes::new(rgb);
    let job = Job {
        planes: &planes,
        list: &list,
        w,
        h,
        tau,
        length,
    };
    let mut fields = GuidanceFields::empty(w, h);
    if length <= 45 && list.len() < (1 << 20) {
        job.run::<u32>(&mut fields);
    } else {
        job.run::<u64>(&mut fields);
    }
    Ok(fields)
}

/// The arm ends around centre `c` of a row window: the largest `l <= c <= r` such that
/// every `pass[l..=r]` is 1, scanning 8 bytes at a time (SWAR) from the centre outwards.
#[inline(always)]
fn arm_extent(pass: &[u8], c: usize) -> (usize, usize) {
    const ONES: u64 = 0x0101_0101_0101_0101;
    let n = pass.len();
    let mut r = c;
    loop {
        if r + 8 < n {
            let word = u64::from_le_bytes(pass[r + 1..r + 9].try_into().expect("8 bytes"));
            let fails = !word & ONES;
            if fails == 0 {
                r += 8;
                continue;
            }
            r += (fails.trailing_zeros() / 8) as usize;
        } else {
            while r + 1 < n && pass[r + 1] != 0 {
                r += 1;
            }
        }
        break;
    }
    let mut l = c;
    loop {
        if l >= 8 {
            let word = u64::from_le_bytes(pass[l - 8..l].try_into().expect("8 bytes"));
            let fails = !word & ONES;
            if fails == 0 {
                l -= 8;
                continue;
            }
            l -= (fails.leading_zeros() / 8) as usize;
        } else {
            while l > 0 && pass[l - 1] != 0 {
                l -= 1;
            }
        }
        break;
    }
    (l, r)
}

/// One expansion: the image, the hints and the rule's parameters.
struct Job<'a> {
    planes: &'a Planes,
    list: &'a [Hint],
    w: usize,
    h: usize,
    tau: u8,
    length: usize,
}

impl Job<'_> {
    fn run<K: Key>(&self, fields: &mut GuidanceFields) {
        let w = self.w;
        let arms: Vec<(usize, usize)> =
            self.list.par_iter().map(|q| self.vertical_arm(q)).collect();
        fields
            .disp
            .par_chunks_mut(BAND * w)
            .zip(fields.dist2.par_chunks_mut(BAND * w))
            .enumerate()
            .for_each(|(band, (disp, dist2))| {
                let y0 = band * BAND;
                let mut best = vec![K::NONE; disp.len()];
                self.band_dispatch(y0, &arms, &mut best);
                for (i, &key) in best.iter().enumerate() {
                    if key != K::NONE {
                        disp[i] = self.list[key.index()].d;
                        dist2[i] = key.dist2();
                    }
                }
            });
    }

    /// The vertical arm of a hint, `(top, bottom)` rows: up and down from the anchor while
    /// the colour test passes, at most `L` pixels each way. Computed once per hint; the
    /// bands only clip it.
    fn vertical_arm(&self, hint: &Hint) -> (usize, usize) {
        let (w, tau, length, p) = (self.w, self.tau, self.length, self.planes);
        let (xi, yi) = (hint.x, hint.y);
        let a = yi * w + xi;
        let anchor = [p.r[a], p.g[a], p.b[a]];
        let mut top = yi;
        while top > 0 && yi - (top - 1) <= length && p.close((top - 1) * w + xi, anchor, tau) {
            top -= 1;
        }
        let mut bottom = yi;
        while bottom + 1 < self.h
            && bottom + 1 - yi <= length
            && p.close((bottom + 1) * w + xi, anchor, tau)
        {
            bottom += 1;
        }
        (top, bottom)
    }

    /// Runs [`Job::band`] with AVX2 code when the CPU has it (same results either way).
    fn band_dispatch<K: Key>(&self, y0: usize, arms: &[(usize, usize)], best: &mut [K]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above); `band_avx2` only enables
            // it for code the compiler generates from the same safe Rust.
            unsafe { self.band_avx2(y0, arms, best) };
            return;
        }
        self.band(y0, arms, best);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn band_avx2<K: Key>(&self, y0: usize, arms: &[(usize, usize)], best: &mut [K]) {
        self.band(y0, arms, best);
    }

    /// Grows (the rows `y0..y0 + BAND` of) every region that reaches the band and merges
    /// them into `best`.
    #[inline(always)]
    fn band<K: Key>(&self, y0: usize, arms: &[(usize, usize)], best: &mut [K]) {
        let (w, h, tau, length, p) = (self.w, self.h, self.tau, self.length, self.planes);
        let y1 = (y0 + BAND).min(h);
        // Hints whose vertical arm can reach the band (the list is in row-major order).
        let lo = self.list.partition_point(|q| q.y + length < y0);
        let hi = self.list.partition_point(|q| q.y < y1 + length);
        let mut pass = vec![0u8; 2 * length + 1];
        for (k, hint) in self.list[lo..hi].iter().enumerate() {
            let idx = (lo + k) as u32;
            let (xi, yi) = (hint.x, hint.y);
            let a = yi * w + xi;
            let anchor = [p.r[a], p.g[a], p.b[a]];
            // The vertical segment (computed once per hint), clipped to the band.
            let (top, bottom) = arms[lo + k];
            let (from, to) = (top.max(y0), bottom.min(y1 - 1));
            if from > to {
                continue;
            }
            // Horizontal arms from every pixel of the vertical segment inside the band.
            let xs = xi.saturating_sub(length);
            let xe = (xi + length).min(w - 1);
            let c = xi - xs;
            let win = &mut pass[..xe - xs + 1];
            for y in from..=to {
                let row = y * w;
                p.pass_row(row + xs, win, anchor, tau);
                let (l, r) = arm_extent(win, c);
                let dy = y.abs_diff(yi) as u32;
                let dy2 = dy * dy;
                let (xl, xr) = (xs + l, xs + r);
                let out = &mut best[(y - y0) * w + xl..=(y - y0) * w + xr];
                let x0 = xl as i32 - xi as i32;
                for (j, slot) in out.iter_mut().enumerate() {
                    let dx = (x0 + j as i32).unsigned_abs();
                    let key = K::make(dx * dx + dy2, idx);
                    *slot = (*slot).min(key);
                }
            }
        }
    }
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
