//! Sparsity expansion (paper 3.3, SPEC §2 and §2.1): each hint grows a cross-based region
//! (Zhang et al. 2009) over pixels of similar colour, and every pixel of a region takes the
//! hint's disparity (beyond the paper, `cross_expand_tilted`: the value of the hint's
//! plane, its disparity plus its surface's slope times the offset).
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
//! Parallel with rayon and deterministic: every merge keeps the smallest of a total order
//! (per pixel `(dist², hint index)`, per 1/4 cell `(dist², position, hint index)`), so the
//! result does not depend on the number of threads or on the order of the work. Full
//! resolution: the image is cut into bands of rows, each growing the part inside it of every
//! region that reaches it. Straight to the 1/4 grid ([`cross_expand_quarter`]): the hints
//! are split among the threads, each growing whole regions into a grid of its own. The
//! colour tests of a row are a 64-bit mask around the anchor (AVX-512BW or AVX2 where the
//! CPU has them, chosen at run time).

use rayon::prelude::*;

use super::fields::{quarter_size, Downsample, GuidanceFields, QuarterFields};
use super::hints::{Hint, SparseHints};
use crate::error::{Error, Result};
use crate::io::image::{unit_to_u8, RgbImage};
use crate::kernels::cpu::Isa;
use crate::kernels::expansion::{merge, CellLanes, Planes};
#[cfg(target_arch = "x86_64")]
use crate::kernels::expansion::{merge_avx2, Avx2Lanes, Avx512Lanes};

/// Rows per parallel band (a multiple of 4, so that a band holds whole rows of 1/4 cells;
/// 16 measured 5.1-5.2 ms against 5.4-5.5 with 8 at 741x500, 32 no better).
const BAND: usize = 16;

/// Merge keys: `dist² << shift | hint index`, compared as integers (smaller wins). `u32`
/// when both fit (L <= 45 and fewer than 2^20 hints), else `u64`.
trait Key: Copy + Ord + Send + Sync {
    const NONE: Self;
    fn make(dist2: u32, idx: u32) -> Self;
    fn dist2(self) -> u32;
    fn index(self) -> usize;
    /// The keys as `u32`, for the mask path (`None` for wider keys).
    fn as_u32(keys: &mut [Self]) -> Option<&mut [u32]>;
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
    fn as_u32(keys: &mut [Self]) -> Option<&mut [u32]> {
        Some(keys)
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
    fn as_u32(_: &mut [Self]) -> Option<&mut [u32]> {
        None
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
    cross_expand_tilted(rgb, hints, &[], tau, length)
}

/// [`cross_expand`] with each hint carried along its surface's slope (beyond the paper): a
/// pixel that takes hint `i` at `(x_i, y_i)` gets `d_i + gx (x - x_i) + gy (y - y_i)`,
/// `(gx, gy) = slopes[i]` in `hints.list()` order (`consistency::hint_slopes`), not below 0.
/// Regions and distances are [`cross_expand`]'s; `slopes` empty is [`cross_expand`] itself.
/// Why: a hint carried 30 px at a constant value onto a surface slanted by 0.1 px/px is 3 px
/// off at the arm's end, where the hints' own spacing is large (scan lines 30 px apart).
pub(crate) fn cross_expand_tilted(
    rgb: &[u8],
    hints: &SparseHints,
    slopes: &[(f32, f32)],
    tau: f32,
    length: usize,
) -> Result<GuidanceFields> {
    let (w, h) = (hints.width, hints.height);
    let list = hints.list();
    if !slopes.is_empty() && slopes.len() != list.len() {
        return Err(Error::invalid(
            "hint slopes",
            format!("{} slopes for {} hints", slopes.len(), list.len()),
        ));
    }
    let Some(tau) = checked_tau(rgb.len(), hints, list.len(), tau)? else {
        // Nothing passes the colour test: each region is its hint pixel.
        return Ok(hint_only(hints));
    };
    let planes = Planes::new(rgb, w, h);
    let mut job = Job::new(&planes, &list, w, h, tau, length);
    job.slopes = slopes;
    let mut fields = GuidanceFields::empty(w, h);
    job.run_any(&mut fields, false);
    Ok(fields)
}

/// [`cross_expand`] straight to the 1/4 grid: the same result as
/// `cross_expand(&left.to_rgb8(), ..)?.pad(top, right).downsample(mode)` (tested) without the
/// full-resolution fields. With `L <= 30` (the paper's 30 included) every region is merged
/// straight into the cells of the 1/4 grid (`Job::run_cells`: 3.2 ms at 741x500 with 5 %
/// hints against 5.7 ms for the per-pixel bands, alternating binaries); longer arms take
/// bands of 16 padded rows whose cells are picked from a per-pixel key buffer. The colour
/// planes are built straight from `left`.
pub fn cross_expand_quarter(
    left: &RgbImage,
    hints: &SparseHints,
    tau: f32,
    length: usize,
    top: usize,
    right: usize,
    mode: Downsample,
) -> Result<QuarterFields> {
    let (w, h) = (hints.width, hints.height);
    let list = hints.list();
    let Some(tau) = checked_tau(left.data.len(), hints, list.len(), tau)? else {
        return hint_only(hints).pad(top, right).downsample(mode);
    };
    let (w4, h4) = quarter_size(w + right, h + top)?;
    let planes = Planes::from_values(&left.data, w, h, unit_to_u8);
    let job = Job::new(&planes, &list, w, h, tau, length);
    let mut q = QuarterFields::empty(w4, h4);
    if job.cells_fit() {
        job.run_cells(&mut q, top, mode);
    } else if job.u32_keys_fit() {
        job.run_quarter::<u32>(&mut q, top, mode, false);
    } else {
        job.run_quarter::<u64>(&mut q, top, mode, false);
    }
    Ok(q)
}

/// Checks that an image of `values` channel values fits the hints and returns `tau` as the
/// integer threshold it is on 8-bit differences (`diff <= tau` is `diff <= floor(tau)`), or
/// `None` when nothing can pass.
fn checked_tau(values: usize, hints: &SparseHints, count: usize, tau: f32) -> Result<Option<u8>> {
    let (w, h) = (hints.width, hints.height);
    if values != w * h * 3 {
        return Err(Error::invalid(
            "sparsity expansion",
            format!(
                "image has {values} values, hints are {w}x{h} (expected {})",
                w * h * 3
            ),
        ));
    }
    if count >= u32::MAX as usize {
        return Err(Error::invalid("hints", "too many hints"));
    }
    if tau < 0.0 || tau.is_nan() {
        return Ok(None);
    }
    Ok(Some(tau.floor().min(255.0) as u8))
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
    /// Per hint of `list`, the slope it is carried along (empty: the constant value; only
    /// [`Job::run`], the full-resolution fields, reads it).
    slopes: &'a [(f32, f32)],
    /// Instruction set of [`Job::run_cells`]: [`Isa::current`] (tests pick others); read
    /// only by the x86-64 lanes.
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    isa: Isa,
}

impl<'a> Job<'a> {
    fn new(
        planes: &'a Planes,
        list: &'a [Hint],
        w: usize,
        h: usize,
        tau: u8,
        length: usize,
    ) -> Self {
        Self {
            planes,
            list,
            w,
            h,
            tau,
            // Longer arms than the image are the same arms.
            length: length.min(w.max(h)),
            slopes: &[],
            isa: Isa::current(),
        }
    }

    /// The vertical arms of every hint and the `dx² << 20` key table of the mask path.
    fn arms_and_keys(&self) -> (Vec<(usize, usize)>, Vec<u32>) {
        let arms = self.list.par_iter().map(|q| self.vertical_arm(q)).collect();
        // `(dx² << 20)` for dx = k - 32, the u32 keys' distance part of each window column.
        let dx_keys = (0..64)
            .map(|k: i32| (((k - 32) * (k - 32)) as u32) << 20)
            .collect();
        (arms, dx_keys)
    }

    /// Merges every region into the keys `best` of image rows `y0 .. y0 + best.len() / w`,
    /// by the mask path where it applies (and `generic` is false).
    fn merge_rows<K: Key>(
        &self,
        y0: usize,
        arms: &[(usize, usize)],
        dx_keys: &[u32],
        best: &mut [K],
        generic: bool,
    ) {
        if !generic && self.masks_fit() {
            if let Some(keys) = K::as_u32(best) {
                self.band_mask_dispatch(y0, arms, dx_keys, keys);
                return;
            }
        }
        self.band_dispatch(y0, arms, best);
    }

    /// Fills the 1/4 fields `q` (padded by `top` rows above, and on the right up to
    /// `4 * q.width`) from bands of [`BAND`] padded rows: see [`cross_expand_quarter`].
    fn run_quarter<K: Key>(
        &self,
        q: &mut QuarterFields,
        top: usize,
        mode: Downsample,
        generic: bool,
    ) {
        let (w, h, w4) = (self.w, self.h, q.width);
        if w4 == 0 || q.height == 0 {
            return;
        }
        let (arms, dx_keys) = self.arms_and_keys();
        let cells = (BAND / 4) * w4;
        q.region
            .par_chunks_mut(cells)
            .zip(q.disp.par_chunks_mut(cells))
            .zip(q.dist.par_chunks_mut(cells))
            .enumerate()
            .for_each(|(band, ((region, disp), dist))| {
                // Padded rows p0 .. p0 + 4 * cell rows; image row = padded row - top.
                let p0 = band * BAND;
                let cell_rows = region.len() / w4;
                let ya = p0.saturating_sub(top).min(h);
                let yb = (p0 + 4 * cell_rows).saturating_sub(top).min(h);
                let mut best = vec![K::NONE; (yb - ya) * w];
                if yb > ya {
                    self.merge_rows(ya, &arms, &dx_keys, &mut best, generic);
                }
                // The key of padded pixel (x, p) (NONE in the padding).
                let key = |x: usize, p: usize| {
                    let y = p.wrapping_sub(top);
                    if p < top || y < ya || y >= yb || x >= w {
                        K::NONE
                    } else {
                        best[(y - ya) * w + x]
                    }
                };
                for r in 0..cell_rows {
                    for x4 in 0..w4 {
                        let (x, p) = (4 * x4, p0 + 4 * r);
                        let pick = mode
                            .pick(|dx, dy| {
                                let k = key(x + dx, p + dy);
                                (k != K::NONE).then(|| k.dist2())
                            })
                            .map_or(K::NONE, |(dx, dy)| key(x + dx, p + dy));
                        if pick != K::NONE {
                            let c = r * w4 + x4;
                            region[c] = true;
                            disp[c] = self.list[pick.index()].d;
                            dist[c] = (pick.dist2() as f64).sqrt() as f32;
                        }
                    }
                }
            });
    }

    /// Whether [`Job::run_cells`] applies: arms of at most 30 pixels (a row of a region then
    /// spans at most 16 cells: one 16-lane register) and cell keys that fit `u32` (at most
    /// 2^17 hints).
    fn cells_fit(&self) -> bool {
        self.length <= CELL_MAX_ARM && self.list.len() <= CELL_IDX_MASK as usize + 1
    }

    /// The 1/4 fields `q` merged straight on the 1/4 grid: the fast path of
    /// [`cross_expand_quarter`], same result as per-pixel keys and [`Downsample::pick`]
    /// (tested).
    ///
    /// Why this is the same rule: a cell takes, among its pixels, the smallest
    /// `(dist², raster position)` of each pixel's winning hint, and each pixel's winner is its
    /// smallest `(dist², hint index)`; both together are the smallest
    /// `(dist², position, hint index)` over every (pixel, hint) pair of the cell, so one
    /// integer minimum per cell gives it (key: `dist² << 21 | position << 17 | index`).
    /// Within one row of one region a cell's candidate is the arm pixel of that cell closest
    /// to the anchor column: the anchor in its own cell, the right column of the cells to its
    /// left, the left column of the cells to its right. So a row of a region adds, to each
    /// cell its arm reaches, a table entry (`dx²` and column, by the anchor's column mod 4)
    /// plus the row's constant; the rows of a region that share a row of cells are merged in
    /// a register first and written once. [`Downsample::Nearest`] only has pixel (0, 0):
    /// padded rows with `y % 4 == 0`, cells whose left column is inside the arm.
    ///
    /// Each hint grows its whole region (the vertical arm from the anchor column bit of the
    /// row masks, no separate pass); the hints are split among the threads, each merging into
    /// a grid of its own, and the grids are combined by the same minimum (deterministic).
    fn run_cells(&self, q: &mut QuarterFields, top: usize, mode: Downsample) {
        let (w4, h4) = (q.width, q.height);
        if w4 == 0 || h4 == 0 {
            return;
        }
        // Cell rows of `w4 + 2 * CELL_REACH` keys: a region's 16-cell window never leaves them.
        let stride = w4 + 2 * CELL_REACH;
        let pass = CellPass {
            top,
            mode,
            tables: cell_tables(mode),
            stride,
        };
        let chunk = self
            .list
            .len()
            .div_ceil(4 * rayon::current_num_threads())
            .max(64);
        let grid = self
            .list
            .par_chunks(chunk)
            .enumerate()
            .fold(
                || vec![u32::MAX; stride * h4],
                |mut grid, (c, hints)| {
                    self.cells_dispatch(&pass, c * chunk, hints, &mut grid);
                    grid
                },
            )
            .reduce_with(|mut a, b| {
                for (x, y) in a.iter_mut().zip(&b) {
                    *x = (*x).min(*y);
                }
                a
            });
        let Some(grid) = grid else { return };
        q.region
            .par_chunks_mut(w4)
            .zip(q.disp.par_chunks_mut(w4))
            .zip(q.dist.par_chunks_mut(w4))
            .zip(grid.par_chunks(stride))
            .for_each(|(((region, disp), dist), keys)| {
                for (c, &key) in keys[CELL_REACH..CELL_REACH + w4].iter().enumerate() {
                    if key != u32::MAX {
                        region[c] = true;
                        disp[c] = self.list[(key & CELL_IDX_MASK) as usize].d;
                        dist[c] = ((key >> 21) as f64).sqrt() as f32;
                    }
                }
            });
    }

    /// Runs [`Job::cells`] with the instruction set of [`Job::isa`] (same results).
    fn cells_dispatch(&self, pass: &CellPass, first: usize, hints: &[Hint], grid: &mut [u32]) {
        #[cfg(target_arch = "x86_64")]
        match self.isa {
            // SAFETY: `Isa::Avx512` and the wider sets are only set where the CPU has AVX-512F
            // and BW.
            Isa::Avx512 | Isa::Avx512Bf16 | Isa::Amx => {
                return unsafe { self.cells_avx512(pass, first, hints, grid) }
            }
            // SAFETY: `Isa::Avx2` is only set where the CPU has AVX2.
            Isa::Avx2 => return unsafe { self.cells_avx2(pass, first, hints, grid) },
            Isa::Portable => {}
        }
        // SAFETY: the portable lanes need no particular CPU.
        unsafe { self.cells::<[u32; 16]>(pass, first, hints, grid) };
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bw")]
    unsafe fn cells_avx512(&self, pass: &CellPass, first: usize, hints: &[Hint], grid: &mut [u32]) {
        // SAFETY: this function's caller guarantees AVX-512F and BW.
        unsafe { self.cells::<Avx512Lanes>(pass, first, hints, grid) };
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn cells_avx2(&self, pass: &CellPass, first: usize, hints: &[Hint], grid: &mut [u32]) {
        // SAFETY: this function's caller guarantees AVX2.
        unsafe { self.cells::<Avx2Lanes>(pass, first, hints, grid) };
    }

    /// Grows the regions of `hints` (list indices from `first`) and merges them into the cell
    /// keys `grid` (rows of `pass.stride` keys, cell `c` at `CELL_REACH + c`); see
    /// [`Job::run_cells`], with the instruction set of `S`.
    ///
    /// # Safety
    /// The CPU has `S`'s instruction set.
    #[inline(always)]
    unsafe fn cells<S: CellLanes>(
        &self,
        pass: &CellPass,
        first: usize,
        hints: &[Hint],
        grid: &mut [u32],
    ) {
        let (w, h, tau, length, p) = (self.w, self.h, self.tau, self.length, self.planes);
        let (top, stride, tables) = (pass.top, pass.stride, &pass.tables);
        let nearest = pass.mode == Downsample::Nearest;
        for (k, hint) in hints.iter().enumerate() {
            let idx = (first + k) as u32;
            let (xi, yi) = (hint.x, hint.y);
            let anchor = p.rgb(xi, yi);
            let (max_l, max_r) = (length.min(xi), length.min(w - 1 - xi));
            let table = &tables[xi % 4];
            // Window of 16 cells from cell floor((xi - 30) / 4); `+ CELL_REACH` in the grid.
            let base = (xi + 2) / 4;
            // Down from the anchor (its own row first), then up; each stops at the first
            // row whose anchor column fails the colour test, or after L rows.
            for down in [true, false] {
                // SAFETY (all `S` calls): the caller guarantees `S`'s instruction set.
                let mut acc = unsafe { S::empty() };
                let mut acc_row = usize::MAX;
                for step in (!down) as usize..=length {
                    let y = if down {
                        yi + step
                    } else if step <= yi {
                        yi - step
                    } else {
                        break;
                    };
                    if y >= h {
                        break;
                    }
                    let pp = y + top;
                    if nearest && !pp.is_multiple_of(4) {
                        // Off the grid: only the vertical arm's test matters here.
                        if !p.close(p.at(xi, y), anchor, tau) {
                            break;
                        }
                        continue;
                    }
                    // SAFETY: the caller guarantees `S`'s instruction set, all `mask` needs.
                    let mask = unsafe { S::mask(p, xi, y, anchor, tau) };
                    if mask >> 32 & 1 == 0 {
                        break;
                    }
                    let r = ((mask >> 33).trailing_ones() as usize).min(max_r);
                    let l = ((mask as u32).leading_ones() as usize).min(max_l);
                    // Lanes of the window with a candidate: cells of any arm pixel (closest),
                    // cells whose left column is in the arm (nearest).
                    let first_cell = if nearest { xi - l + 35 } else { xi - l + 32 } / 4;
                    let (lo, hi) = (first_cell - base, (xi + r + 32) / 4 - base);
                    if lo > hi {
                        continue;
                    }
                    let cell_row = pp / 4;
                    if cell_row != acc_row {
                        if acc_row != usize::MAX {
                            // SAFETY: `S`'s instruction set (the caller); the slice holds at
                            // least 16 keys: a row has `w4 + 2 CELL_REACH` and the window
                            // starts at `base <= w4` (`run_cells`).
                            unsafe { acc.flush(&mut grid[acc_row * stride + base..]) };
                        }
                        // SAFETY: the caller guarantees `S`'s instruction set.
                        acc = unsafe { S::empty() };
                        acc_row = cell_row;
                    }
                    let dy = step as u32;
                    let row_key = ((dy * dy) << 21) | (((pp % 4) as u32 * 4) << 17) | idx;
                    // SAFETY: the caller guarantees `S`'s instruction set.
                    acc = unsafe { acc.accumulate(table, row_key, lo, hi) };
                }
                if acc_row != usize::MAX {
                    // SAFETY: as the flush above: the instruction set, 16 keys in the slice.
                    unsafe { acc.flush(&mut grid[acc_row * stride + base..]) };
                }
            }
        }
    }

    /// Fills `fields` with the narrowest keys that fit; `generic` keeps to [`Job::band`]
    /// (tests compare the two paths).
    fn run_any(&self, fields: &mut GuidanceFields, generic: bool) {
        if self.u32_keys_fit() {
            self.run::<u32>(fields, generic);
        } else {
            self.run::<u64>(fields, generic);
        }
    }

    /// Whether per-pixel keys fit `u32` (`dist² << 20 | index`: L <= 45, fewer than 2^20
    /// hints).
    fn u32_keys_fit(&self) -> bool {
        self.length <= 45 && self.list.len() < (1 << 20)
    }

    /// Whether [`Job::band_mask`] applies: arms fit a 64-bit mask (`L <= 31`) and keys fit
    /// `u32`.
    fn masks_fit(&self) -> bool {
        self.length <= 31 && self.u32_keys_fit()
    }

    fn run<K: Key>(&self, fields: &mut GuidanceFields, generic: bool) {
        let w = self.w;
        let (arms, dx_keys) = self.arms_and_keys();
        fields
            .disp
            .par_chunks_mut(BAND * w)
            .zip(fields.dist2.par_chunks_mut(BAND * w))
            .enumerate()
            .for_each(|(band, (disp, dist2))| {
                let mut best = vec![K::NONE; disp.len()];
                self.merge_rows(band * BAND, &arms, &dx_keys, &mut best, generic);
                self.write_band(band * BAND, &best, disp, dist2);
            });
    }

    /// Each pixel's winning hint (disparity, squared distance) from the merged keys of the
    /// band that starts at image row `y0`; the disparity along the hint's slope where
    /// [`Job::slopes`] has one.
    fn write_band<K: Key>(&self, y0: usize, best: &[K], disp: &mut [f32], dist2: &mut [u32]) {
        for (i, &key) in best.iter().enumerate() {
            if key != K::NONE {
                let k = key.index();
                let q = self.list[k];
                disp[i] = match self.slopes.get(k) {
                    Some(&(gx, gy)) => {
                        let (x, y) = ((i % self.w) as f32, (y0 + i / self.w) as f32);
                        (q.d + gx * (x - q.x as f32) + gy * (y - q.y as f32)).max(0.0)
                    }
                    None => q.d,
                };
                dist2[i] = key.dist2();
            }
        }
    }

    /// Runs [`Job::band_mask`] with AVX2 code when the CPU has it (same results either way).
    fn band_mask_dispatch(
        &self,
        y0: usize,
        arms: &[(usize, usize)],
        dx_keys: &[u32],
        best: &mut [u32],
    ) {
        #[cfg(target_arch = "x86_64")]
        if self.isa.has_avx2() {
            // SAFETY: the CPU supports AVX2 (`Isa::Avx2` or wider, checked just above); `band_mask_avx2` only
            // enables it for code the compiler generates from the same safe Rust.
            unsafe { self.band_mask_avx2(y0, arms, dx_keys, best) };
            return;
        }
        self.band_mask::<false>(y0, arms, dx_keys, best);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn band_mask_avx2(
        &self,
        y0: usize,
        arms: &[(usize, usize)],
        dx_keys: &[u32],
        best: &mut [u32],
    ) {
        self.band_mask::<true>(y0, arms, dx_keys, best);
    }

    /// [`Job::band`] for arms of at most 31 pixels: the colour tests of a row are one 64-bit
    /// mask around the anchor column (bit 32), each arm is a count of consecutive set bits
    /// from the centre, clipped to `L` and to the image, and a key is a table lookup plus the
    /// row's constant (`dy² << 20 | hint index`). Same result as [`Job::band`] (tested).
    /// `AVX2`: build the masks with [`Planes::pass_mask_avx2`] (only from
    /// [`Job::band_mask_avx2`]).
    #[inline(always)]
    fn band_mask<const AVX2: bool>(
        &self,
        y0: usize,
        arms: &[(usize, usize)],
        dx_keys: &[u32],
        best: &mut [u32],
    ) {
        let (w, tau, length, p) = (self.w, self.tau, self.length, self.planes);
        let y1 = y0 + best.len() / w;
        let lo = self.list.partition_point(|q| q.y + length < y0);
        let hi = self.list.partition_point(|q| q.y < y1 + length);
        for (k, hint) in self.list[lo..hi].iter().enumerate() {
            let idx = (lo + k) as u32;
            let (xi, yi) = (hint.x, hint.y);
            let (top, bottom) = arms[lo + k];
            let (from, to) = (top.max(y0), bottom.min(y1 - 1));
            if from > to {
                continue;
            }
            let anchor = p.rgb(xi, yi);
            let (max_l, max_r) = (length.min(xi), length.min(w - 1 - xi));
            for y in from..=to {
                let mask = if AVX2 {
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: AVX2 is only true inside `band_mask_avx2`, which runs where the
                    // CPU has AVX2.
                    unsafe {
                        p.pass_mask_avx2(xi, y, anchor, tau)
                    }
                    #[cfg(not(target_arch = "x86_64"))]
                    p.pass_mask(xi, y, anchor, tau)
                } else {
                    p.pass_mask(xi, y, anchor, tau)
                };
                // Consecutive passes right of the centre (bits 33..) and left of it (31..0).
                let r = ((mask >> 33).trailing_ones() as usize).min(max_r);
                let l = ((mask as u32).leading_ones() as usize).min(max_l);
                let dy = y.abs_diff(yi) as u32;
                let row_key = ((dy * dy) << 20) | idx;
                let at = (y - y0) * w + xi;
                let out = &mut best[at - l..=at + r];
                let keys = &dx_keys[32 - l..=32 + r];
                if AVX2 {
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: as above, AVX2 is only true where the CPU has it.
                    unsafe {
                        merge_avx2(out, keys, row_key)
                    }
                    #[cfg(not(target_arch = "x86_64"))]
                    merge(out, keys, row_key);
                } else {
                    merge(out, keys, row_key);
                }
            }
        }
    }

    /// The vertical arm of a hint, `(top, bottom)` rows: up and down from the anchor while
    /// the colour test passes, at most `L` pixels each way. Computed once per hint; the
    /// bands only clip it.
    fn vertical_arm(&self, hint: &Hint) -> (usize, usize) {
        let (tau, length, p) = (self.tau, self.length, self.planes);
        let (xi, yi) = (hint.x, hint.y);
        let anchor = p.rgb(xi, yi);
        let mut top = yi;
        while top > 0 && yi - (top - 1) <= length && p.close(p.at(xi, top - 1), anchor, tau) {
            top -= 1;
        }
        let mut bottom = yi;
        while bottom + 1 < self.h
            && bottom + 1 - yi <= length
            && p.close(p.at(xi, bottom + 1), anchor, tau)
        {
            bottom += 1;
        }
        (top, bottom)
    }

    /// Runs [`Job::band`] with AVX2 code when the CPU has it (same results either way).
    fn band_dispatch<K: Key>(&self, y0: usize, arms: &[(usize, usize)], best: &mut [K]) {
        #[cfg(target_arch = "x86_64")]
        if self.isa.has_avx2() {
            // SAFETY: the CPU supports AVX2 (`Isa::Avx2` or wider, checked just above); `band_avx2` only enables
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
        let (w, tau, length, p) = (self.w, self.tau, self.length, self.planes);
        let y1 = y0 + best.len() / w;
        // Hints whose vertical arm can reach the band (the list is in row-major order).
        let lo = self.list.partition_point(|q| q.y + length < y0);
        let hi = self.list.partition_point(|q| q.y < y1 + length);
        let mut pass = vec![0u8; 2 * length + 1];
        for (k, hint) in self.list[lo..hi].iter().enumerate() {
            let idx = (lo + k) as u32;
            let (xi, yi) = (hint.x, hint.y);
            let anchor = p.rgb(xi, yi);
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
                p.pass_row(p.at(xs, y), win, anchor, tau);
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

/// What every hint of one [`Job::run_cells`] shares: the padding on top, the downsampling
/// mode, its [`CellTables`] and the grid's row stride.
struct CellPass {
    top: usize,
    mode: Downsample,
    tables: CellTables,
    stride: usize,
}

/// Bits of the hint index in a cell key of [`Job::run_cells`].
const CELL_IDX_MASK: u32 = (1 << 17) - 1;

/// Longest arm of [`Job::run_cells`]: a row of at most 61 pixels spans at most 16 cells.
const CELL_MAX_ARM: usize = 30;

/// Padding cells on each side of a row of the cell grid of [`Job::run_cells`].
const CELL_REACH: usize = 8;

/// Per anchor column mod 4, the `dx² << 21 | column-in-cell << 17` part of the keys of the 16
/// cells from `floor((x - 30) / 4)` around an anchor at column `x` (see [`Job::run_cells`]).
type CellTables = [[u32; 16]; 4];

/// The [`CellTables`] of a downsampling mode.
fn cell_tables(mode: Downsample) -> CellTables {
    let mut t = [[0; 16]; 4];
    for (phase, row) in t.iter_mut().enumerate() {
        for (j, entry) in row.iter_mut().enumerate() {
            // Offset of lane j's cell from the anchor's cell.
            let o = j as i32 - 8 + (phase >= 2) as i32;
            let phase = phase as i32;
            // (dx, column in the cell) of the cell's candidate pixel.
            let (dx, col) = match mode {
                Downsample::Nearest => (4 * o - phase, 0),
                Downsample::Closest if o < 0 => (phase - 3 - 4 * o, 3),
                Downsample::Closest if o == 0 => (0, phase),
                Downsample::Closest => (4 * o - phase, 0),
            };
            *entry = ((dx * dx) as u32) << 21 | (col as u32) << 17;
        }
    }
    t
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

    /// A blocky colour image with noise (similar-colour regions that overlap in many ways) and
    /// `count` hints at pseudo-random pixels (from `seed`) besides the pixels `fixed`.
    fn scene(
        w: usize,
        h: usize,
        seed: u64,
        count: usize,
        fixed: &[usize],
    ) -> (Vec<u8>, SparseHints) {
        let mut s = seed;
        let mut next = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 33) as u32
        };
        let rgb = (0..w * h)
            .flat_map(|i| {
                let base = (((i % w) / 6 + (i / w) / 5) % 3) as u8 * 60;
                let n = (next() % 8) as u8;
                [base + n, base + (n & 3), base + (n & 1)]
            })
            .collect();
        let mut hints = SparseHints::empty(w, h);
        for &i in fixed {
            hints.data[i] = 2.5;
        }
        for _ in 0..count {
            hints.data[next() as usize % (w * h)] = 1.0 + (next() % 80) as f32;
        }
        (rgb, hints)
    }

    #[test]
    fn identical_with_one_or_many_threads() {
        let (w, h) = (97, 61);
        let (rgb, hints) = scene(w, h, 12345, 300, &[]);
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

    /// The tilted expansion: the same regions and distances as the paper's, each pixel's
    /// value its hint's plus the hint's slope times the offset (clamped at 0), on the mask
    /// path, the generic path and the u64 keys, over several row bands; no slopes is the
    /// paper's expansion; a slope count that is not the hints' is an error.
    #[test]
    fn tilted_expansion_adds_each_hints_slope_to_its_region() {
        let (w, h) = (61, 53);
        let (rgb, mut hints) = scene(w, h, 77, w * h / 25, &[]);
        // Distinct values, so that each pixel's hint is known from the paper's expansion.
        let list = hints.list();
        for (k, p) in list.iter().enumerate() {
            hints.data[p.y * w + p.x] = 20.0 + 0.01 * k as f32;
        }
        let list = hints.list();
        let slopes: Vec<(f32, f32)> = (0..list.len())
            .map(|k| {
                (
                    0.3 * ((k % 7) as f32 - 3.0) / 3.0,
                    0.25 - 0.05 * (k % 11) as f32,
                )
            })
            .collect();
        for (tau, length) in [(20.0, 17), (20.0, 40), (30.0, 50), (-1.0, 9)] {
            let flat = cross_expand(&rgb, &hints, tau, length).unwrap();
            let tilted = cross_expand_tilted(&rgb, &hints, &slopes, tau, length).unwrap();
            assert_eq!(tilted.dist2, flat.dist2, "tau {tau} L {length}");
            let none = cross_expand_tilted(&rgb, &hints, &[], tau, length).unwrap();
            assert_eq!(none, flat);
            let mut moved = 0;
            for i in 0..w * h {
                if !flat.in_region(i) {
                    assert_eq!(tilted.disp[i], 0.0);
                    continue;
                }
                let k = ((flat.disp[i] - 20.0) / 0.01).round() as usize;
                let (q, (gx, gy)) = (list[k], slopes[k]);
                let (x, y) = ((i % w) as f32, (i / w) as f32);
                let want = (q.d + gx * (x - q.x as f32) + gy * (y - q.y as f32)).max(0.0);
                assert!(
                    (tilted.disp[i] - want).abs() < 1e-4,
                    "({x}, {y}) L {length}: {} against {want}",
                    tilted.disp[i]
                );
                moved += usize::from(tilted.disp[i] != flat.disp[i]);
            }
            if tau > 0.0 {
                assert!(moved > w * h / 4, "L {length}: {moved} moved");
            }
        }
        let e = cross_expand_tilted(&rgb, &hints, &slopes[1..], 20.0, 17)
            .unwrap_err()
            .to_string();
        assert!(e.contains("slopes for") && e.contains("hints"), "{e}");
    }

    #[test]
    fn quarter_path_equals_expand_pad_downsample() {
        for (w, h) in [(13, 9), (64, 30), (131, 37)] {
            let (rgb, hints) = scene(w, h, 4242, w * h / 10, &[]);
            let image = RgbImage::from_rgb8(w, h, &rgb).unwrap();
            assert_eq!(image.to_rgb8(), rgb);
            let right = (4 - w % 4) % 4;
            for top in [(4 - h % 4) % 4, (4 - h % 4) % 4 + 8] {
                // Mask path, generic u32 path (L > 31), u64 keys (L > 45), no colour passing.
                for (tau, length) in [(6.0, 17), (20.0, 31), (12.0, 40), (255.0, 50), (-1.0, 9)] {
                    for mode in [Downsample::Closest, Downsample::Nearest] {
                        let want = cross_expand(&rgb, &hints, tau, length)
                            .unwrap()
                            .pad(top, right)
                            .downsample(mode)
                            .unwrap();
                        let got =
                            cross_expand_quarter(&image, &hints, tau, length, top, right, mode)
                                .unwrap();
                        assert_eq!(got, want, "{w}x{h} top {top} tau {tau} L {length} {mode:?}");
                        if mode == Downsample::Closest {
                            assert!(want.guided_cells() > 0);
                        }
                    }
                }
            }
            let e = cross_expand_quarter(
                &image,
                &hints,
                5.0,
                5,
                1 + (4 - h % 4) % 4,
                right,
                Downsample::Closest,
            )
            .unwrap_err()
            .to_string();
            assert!(e.contains("not a multiple of 4"), "{e}");
        }
    }

    #[test]
    fn cell_path_equals_expand_pad_downsample_on_every_instruction_set() {
        // The 1/4-grid merge of `run_cells` (L <= 30) against the per-pixel reference, with
        // each vector code this CPU runs; hints on the borders and in runs of neighbours
        // (overlaps, ties), several hint chunks (grids combined), pads of 0 to 11 rows.
        for (w, h) in [(7, 5), (61, 19), (131, 45)] {
            let borders = [0, w - 1, (h - 1) * w, w * h - 1, w + 1, w + 2];
            let (rgb, hints) = scene(w, h, 99, w * h / 7, &borders);
            let image = RgbImage::from_rgb8(w, h, &rgb).unwrap();
            let planes = Planes::from_values(&image.data, w, h, unit_to_u8);
            let list = hints.list();
            let right = (4 - w % 4) % 4;
            for top in [(4 - h % 4) % 4, (4 - h % 4) % 4 + 8] {
                for (tau, length) in [(0.0, 30), (5.0, 3), (9.0, 12), (30.0, 30), (255.0, 29)] {
                    for mode in [Downsample::Closest, Downsample::Nearest] {
                        let want = cross_expand(&rgb, &hints, tau, length)
                            .unwrap()
                            .pad(top, right)
                            .downsample(mode)
                            .unwrap();
                        let mut job = Job::new(&planes, &list, w, h, tau as u8, length);
                        assert!(job.cells_fit());
                        for isa in Isa::available() {
                            job.isa = isa;
                            let mut got = QuarterFields::empty(want.width, want.height);
                            job.run_cells(&mut got, top, mode);
                            assert_eq!(
                                got, want,
                                "{w}x{h} top {top} tau {tau} L {length} {mode:?} {isa:?}"
                            );
                        }
                    }
                }
            }
        }
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            assert!(Isa::available().contains(&Isa::Avx2));
        }
        if !Isa::detect().has_avx512() {
            crate::kernels::cpu::test_skipped(
                "this CPU has no AVX-512BW: the AVX-512 cell lanes never run here",
            );
        }
    }

    #[test]
    fn mask_path_equals_the_generic_path() {
        // Widths below, at and above the 64-pixel window, hints on the borders, arm lengths
        // 0..=31 (the mask path's range) and thresholds from strict to permissive.
        for (w, h) in [(5, 7), (40, 23), (64, 9), (131, 37)] {
            let borders = [0, w - 1, (h - 1) * w, w * h - 1];
            let (rgb, hints) = scene(w, h, 777, w * h / 12, &borders);
            let list = hints.list();
            let planes = Planes::new(&rgb, w, h);
            for (tau, length) in [(0u8, 5), (4, 1), (6, 17), (20, 31), (255, 31), (10, 0)] {
                // Each mask lane this CPU has (the portable generic path is the reference).
                for isa in Isa::available() {
                    let job = Job {
                        planes: &planes,
                        list: &list,
                        w,
                        h,
                        tau,
                        length: length.min(w.max(h)),
                        slopes: &[],
                        isa,
                    };
                    assert!(job.masks_fit());
                    let (mut a, mut b) = (GuidanceFields::empty(w, h), GuidanceFields::empty(w, h));
                    job.run_any(&mut a, false);
                    job.run_any(&mut b, true);
                    assert_eq!(a, b, "{w}x{h} tau {tau} L {length} {isa:?}");
                    assert!(a.region_px() >= list.len());
                }
            }
        }
        if !Isa::detect().has_avx512() {
            crate::kernels::cpu::test_skipped(
                "this CPU has no AVX-512BW: the AVX-512 mask lanes never run here",
            );
        }
    }
}
