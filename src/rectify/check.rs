//! Does a pair look rectified? The vertical offsets of sparse, distinctive matches between
//! the left and the right image: on a rectified pair a point of the left image is found in
//! the same row of the right one (to a fraction of a pixel); a pair straight from two
//! cameras (a small rotation between them, lens distortion) is off by pixels, and the
//! network then gives confident nonsense. Cheap enough to run on every pair.
//!
//! Method (our design): corners of the left image (the smaller eigenvalue of the structure
//! tensor, the best one in each cell of a 16 x 10 grid), each matched by zero-mean normalised
//! cross-correlation of 9 x 9 patches over every disparity in `0..=max_disp` and vertical
//! offsets within +-[`SEARCH_ROWS`] rows, kept only when the match is distinctive (score >=
//! 0.85, no other peak within 0.03 of it) and the right-to-left search comes back to the same
//! corner; the offset refined to sub-pixel by a parabola through the scores. The
//! misalignment is the median of |offset| over the kept matches. Images wider than 1024 px
//! are halved (box filter) until they are not, and the offsets scaled back.

use rayon::prelude::*;

use crate::io::image::RgbImage;

/// Rows searched above and below (at the working resolution).
pub const SEARCH_ROWS: usize = 12;
/// A pair whose median vertical offset is at least this many pixels is reported as not
/// rectified (rectified pairs measure 0.0-0.3 px).
pub const MISALIGNED_PX: f64 = 1.0;
/// Fewer kept matches than this give no verdict (weak texture, nothing in common).
pub const MIN_MATCHES: usize = 20;
const RADIUS: usize = 4;
const MIN_SCORE: f32 = 0.85;
const MIN_MARGIN: f32 = 0.03;
const GRID: (usize, usize) = (16, 10);

/// What [`check_alignment`] found.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Alignment {
    /// Median |vertical offset| of the kept matches in pixels of the input; `None` with
    /// fewer than `MIN_MATCHES` matches.
    pub vertical_px: Option<f64>,
    /// Median signed vertical offset (right row - left row), pixels.
    pub median_offset_px: Option<f64>,
    /// Matches kept (distinctive and consistent both ways).
    pub matches: usize,
    /// Corners tried.
    pub corners: usize,
    /// Time the check took, milliseconds.
    pub millis: f64,
    /// The kept matches' disparities (left column - right column), pixels of the input:
    /// what an automatic disparity band without hints starts from
    /// (`inference::band::from_matches`).
    #[serde(skip)]
    pub disparities: Vec<f32>,
}

impl Alignment {
    /// Whether the rows do not line up: enough matches, median |offset| >= [`MISALIGNED_PX`].
    pub fn misaligned(&self) -> bool {
        self.vertical_px.is_some_and(|v| v >= MISALIGNED_PX)
    }

    /// The warning for a misaligned pair, naming the fix; `None` when the pair looks rectified.
    pub fn warning(&self) -> Option<String> {
        self.misaligned().then(|| {
            format!(
                "the pair does not look rectified: matching points are {:.1} px apart vertically \
                 (median of {} matches; rectified pairs: < {MISALIGNED_PX} px). The disparity \
                 will be wrong; rectify it first: --calib FILE --rectify (OpenCV stereoCalibrate, \
                 Kalibr or ROS camera_info files)",
                self.vertical_px.unwrap_or(0.0),
                self.matches
            )
        })
    }
}

/// A grey image (BT.601 luma) of `im`, halved while wider than 1024 px; with its scale.
fn grey(im: &RgbImage) -> (Vec<f32>, usize, usize, f64) {
    let (mut w, mut h) = (im.width, im.height);
    let mut g: Vec<f32> = im
        .data
        .chunks_exact(3)
        .map(|p| 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2])
        .collect();
    let mut scale = 1.0;
    while w > 1024 {
        let (nw, nh) = (w / 2, h / 2);
        let mut n = vec![0f32; nw * nh];
        for y in 0..nh {
            for x in 0..nw {
                let a = (2 * y) * w + 2 * x;
                n[y * nw + x] = 0.25 * (g[a] + g[a + 1] + g[a + w] + g[a + w + 1]);
            }
        }
        (g, w, h, scale) = (n, nw, nh, scale * 2.0);
    }
    (g, w, h, scale)
}

/// The smaller eigenvalue of the 5 x 5 structure tensor at each pixel (0 at the border).
fn corner_response(g: &[f32], w: usize, h: usize) -> Vec<f32> {
    let mut gx = vec![0f32; w * h];
    let mut gy = vec![0f32; w * h];
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let i = y * w + x;
            gx[i] = 0.5 * (g[i + 1] - g[i - 1]);
            gy[i] = 0.5 * (g[i + w] - g[i - w]);
        }
    }
    let mut out = vec![0f32; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        if y < 3 || y + 3 >= h {
            return;
        }
        for (x, o) in row.iter_mut().enumerate().take(w - 3).skip(3) {
            let (mut a, mut b, mut c) = (0f32, 0f32, 0f32);
            for yy in y - 2..=y + 2 {
                for xx in x - 2..=x + 2 {
                    let i = yy * w + xx;
                    a += gx[i] * gx[i];
                    b += gx[i] * gy[i];
                    c += gy[i] * gy[i];
                }
            }
            let t = 0.5 * (a + c);
            *o = t - (0.25 * (a - c) * (a - c) + b * b).sqrt();
        }
    });
    out
}

const SIDE: usize = 2 * RADIUS + 1;
const AREA: f32 = (SIDE * SIDE) as f32;

/// The mean and `1 / standard deviation` of each `SIDE x SIDE` patch, at its centre (0 near
/// the borders and for flat patches, which never match).
fn patch_stats(g: &[f32], w: usize, h: usize) -> (Vec<f32>, Vec<f32>) {
    let mut mean = vec![0f32; w * h];
    let mut inv_sd = vec![0f32; w * h];
    // Integral images in f64 (no cancellation over a megapixel).
    let mut s = vec![0f64; (w + 1) * (h + 1)];
    let mut s2 = vec![0f64; (w + 1) * (h + 1)];
    for y in 0..h {
        for x in 0..w {
            let v = g[y * w + x] as f64;
            let i = (y + 1) * (w + 1) + x + 1;
            s[i] = v + s[i - 1] + s[i - w - 1] - s[i - w - 2];
            s2[i] = v * v + s2[i - 1] + s2[i - w - 1] - s2[i - w - 2];
        }
    }
    let r = RADIUS;
    let n = AREA as f64;
    for y in r..h.saturating_sub(r) {
        for x in r..w.saturating_sub(r) {
            let (x0, y0, x1, y1) = (x - r, y - r, x + r + 1, y + r + 1);
            let at = |t: &[f64]| {
                t[y1 * (w + 1) + x1] - t[y0 * (w + 1) + x1] - t[y1 * (w + 1) + x0]
                    + t[y0 * (w + 1) + x0]
            };
            let m = at(&s) / n;
            let sd = (at(&s2) / n - m * m).max(0.0).sqrt();
            mean[y * w + x] = m as f32;
            // A quarter of an 8-bit grey level: below it a patch is flat.
            if sd > 1.0 / 1020.0 {
                inv_sd[y * w + x] = (1.0 / sd) as f32;
            }
        }
    }
    (mean, inv_sd)
}

/// One image's grey values and patch statistics.
struct View {
    g: Vec<f32>,
    mean: Vec<f32>,
    inv_sd: Vec<f32>,
    w: usize,
    h: usize,
}

impl View {
    fn new(g: Vec<f32>, w: usize, h: usize) -> Self {
        let (mean, inv_sd) = patch_stats(&g, w, h);
        Self {
            g,
            mean,
            inv_sd,
            w,
            h,
        }
    }

    /// The patch at `(x, y)` as `(v - mean) / (sd * AREA)` (all 0 for a flat patch): its
    /// dot product with another patch is their covariance over this patch's sd.
    fn patch(&self, x: usize, y: usize) -> Vec<f32> {
        let i = y * self.w + x;
        let (m, k) = (self.mean[i], self.inv_sd[i] / AREA);
        let mut p = Vec::with_capacity(SIDE * SIDE);
        for yy in y - RADIUS..=y + RADIUS {
            for xx in x - RADIUS..=x + RADIUS {
                p.push((self.g[yy * self.w + xx] - m) * k);
            }
        }
        p
    }

    /// Zero-mean normalised cross-correlation of a [`View::patch`] with this view's patch
    /// at `(x, y)`, in -1..=1 (-1 for a flat patch).
    fn score(&self, p: &[f32], x: usize, y: usize) -> f32 {
        let k = self.inv_sd[y * self.w + x];
        if k == 0.0 {
            return -1.0;
        }
        let mut acc = 0f32;
        for (dy, prow) in p.chunks_exact(SIDE).enumerate() {
            let row = &self.g[(y - RADIUS + dy) * self.w + x - RADIUS..][..SIDE];
            for (a, b) in prow.iter().zip(row) {
                acc += a * b;
            }
        }
        // The left patch has zero mean, so sum(p R) = sum(p (R - mean R)).
        acc * k
    }
}

/// The best match of the normalised patch `p` in `view` around row `y`, columns `x - d` for
/// `d` in `0..=max_d` (`dir` = -1; `+1` searches `x + d`): `(x, y, score, second, refined
/// row offset)`.
fn search(
    view: &View,
    p: &[f32],
    x: usize,
    y: usize,
    max_d: usize,
    dir: i64,
) -> Option<(usize, usize, f32, f32, f64)> {
    let r = RADIUS as i64;
    let (w, h) = (view.w as i64, view.h as i64);
    let rows = SEARCH_ROWS as i64;
    let (y0, y1) = ((y as i64 - rows).max(r), (y as i64 + rows).min(h - 1 - r));
    let mut scores: Vec<(i64, i64, f32)> = Vec::new();
    for yy in y0..=y1 {
        for d in 0..=max_d as i64 {
            let xx = x as i64 + dir * d;
            if xx < r || xx > w - 1 - r {
                continue;
            }
            scores.push((xx, yy, view.score(p, xx as usize, yy as usize)));
        }
    }
    let &(bx, by, best) = scores.iter().max_by(|a, b| a.2.total_cmp(&b.2))?;
    let second = scores
        .iter()
        .filter(|s| (s.0 - bx).abs() > 1 || (s.1 - by).abs() > 1)
        .map(|s| s.2)
        .fold(-1f32, f32::max);
    let at = |yy: i64| {
        scores
            .iter()
            .find(|s| s.0 == bx && s.1 == yy)
            .map(|s| s.2 as f64)
    };
    let mut offset = (by - y as i64) as f64;
    if let (Some(a), Some(c)) = (at(by - 1), at(by + 1)) {
        let b = best as f64;
        let den = a - 2.0 * b + c;
        if den < 0.0 {
            offset += (0.5 * (a - c) / den).clamp(-0.5, 0.5);
        }
    }
    Some((bx as usize, by as usize, best, second, offset))
}

/// The vertical alignment of a pair, from matches searched over disparities
/// `0..=max_disp` (input pixels). Pairs of different sizes give no matches.
pub fn check_alignment(left: &RgbImage, right: &RgbImage, max_disp: usize) -> Alignment {
    let start = std::time::Instant::now();
    let none = |corners| Alignment {
        vertical_px: None,
        median_offset_px: None,
        matches: 0,
        corners,
        millis: start.elapsed().as_secs_f64() * 1e3,
        disparities: Vec::new(),
    };
    if (left.width, left.height) != (right.width, right.height) {
        return none(0);
    }
    let (gl, w, h, scale) = grey(left);
    let (gr, _, _, _) = grey(right);
    let margin = RADIUS + 3;
    if w < 2 * margin + 8 || h < 2 * margin + 8 {
        return none(0);
    }
    let max_d = ((max_disp as f64 / scale).ceil() as usize).min(w);
    let response = corner_response(&gl, w, h);
    // The best corner in each cell, if it is a corner at all (1 % of the strongest).
    let strongest = response.iter().copied().fold(0f32, f32::max);
    let mut corners = Vec::new();
    let (cw, ch) = (
        (w - 2 * margin).div_ceil(GRID.0),
        (h - 2 * margin).div_ceil(GRID.1),
    );
    for cy in 0..GRID.1 {
        for cx in 0..GRID.0 {
            let mut best = (0f32, 0usize, 0usize);
            for y in margin + cy * ch..(margin + (cy + 1) * ch).min(h - margin) {
                for x in margin + cx * cw..(margin + (cx + 1) * cw).min(w - margin) {
                    let v = response[y * w + x];
                    if v > best.0 {
                        best = (v, x, y);
                    }
                }
            }
            if best.0 > 0.01 * strongest && best.0 > 1e-6 {
                corners.push((best.1, best.2));
            }
        }
    }
    let (lv, rv) = (View::new(gl, w, h), View::new(gr, w, h));
    let found: Vec<(f64, f32)> = corners
        .par_iter()
        .filter_map(|&(x, y)| {
            let p = lv.patch(x, y);
            let (rx, ry, s, s2, off) = search(&rv, &p, x, y, max_d, -1)?;
            if s < MIN_SCORE || s - s2 < MIN_MARGIN {
                return None;
            }
            let q = rv.patch(rx, ry);
            let (bx, by, ..) = search(&lv, &q, rx, ry, max_d, 1)?;
            ((bx as i64 - x as i64).abs() <= 1 && (by as i64 - y as i64).abs() <= 1)
                .then_some((off * scale, ((x - rx) as f64 * scale) as f32))
        })
        .collect();
    let offsets: Vec<f64> = found.iter().map(|f| f.0).collect();
    let disparities: Vec<f32> = found.iter().map(|f| f.1).collect();
    if offsets.len() < MIN_MATCHES {
        return Alignment {
            matches: offsets.len(),
            disparities,
            ..none(corners.len())
        };
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        let n = v.len();
        if n % 2 == 1 {
            v[n / 2]
        } else {
            0.5 * (v[n / 2 - 1] + v[n / 2])
        }
    };
    Alignment {
        vertical_px: Some(median(offsets.iter().map(|o| o.abs()).collect())),
        median_offset_px: Some(median(offsets.clone())),
        matches: offsets.len(),
        corners: corners.len(),
        millis: start.elapsed().as_secs_f64() * 1e3,
        disparities,
    }
}
