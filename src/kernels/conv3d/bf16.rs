//! The bf16 arithmetic and layout both bf16 kernel families share ([`Precision::Bf16`]): the
//! AMX tiles ([`super::amx`], [`super::amx_weight_grad`]) and AVX512-BF16's dot products
//! ([`super::avx512_bf16`]). One rounding ([`to_bf16`], nearest even, as PyTorch's autocast;
//! vector bodies for runs, [`round_run`], [`pair_run`]), one stride-phase layout of the
//! zero-padded input ([`Phases`]) and its channel-pair form ([`PairGrid`]): both
//! instructions multiply 32-bit lanes holding two bf16 of consecutive input channels, so the
//! same grid serves the tile loads (16 rows of pairs) and the vector loads (16 positions of
//! one pair).
//!
//! [`Precision::Bf16`]: crate::kernels::cpu::Precision::Bf16

use super::direct::{forward_tasks, transposed_tasks, PhaseTaps, TileJob, TransposeGeometry};
use super::{Epilogue, Geometry};
#[cfg(target_arch = "x86_64")]
use crate::kernels::cpu::Isa;
use rayon::prelude::*;

/// `v` rounded to the nearest bf16, ties to even (NaN stays NaN).
/// Branch-free (a select), so that loops over slices of it vectorise.
#[inline]
pub(crate) fn to_bf16(v: f32) -> u16 {
    let b = v.to_bits();
    let nan = (b & 0x7FFF_FFFF) > 0x7F80_0000;
    let rounded = b.wrapping_add(0x7FFF + ((b >> 16) & 1)) >> 16;
    (if nan { (b >> 16) | 0x40 } else { rounded }) as u16
}

/// `src` rounded into `dst` by [`to_bf16`], `step` elements apart in `src`. On AVX-512
/// CPUs (every AMX one) a step of 1 takes 16 values an instruction ([`bf16_avx512`]).
pub(super) fn round_run(dst: &mut [u16], src: &[f32], step: usize) {
    let len = dst.len();
    assert!(len == 0 || (len - 1) * step < src.len(), "bf16 run bounds");
    #[cfg(target_arch = "x86_64")]
    if step == 1 && Isa::current().has_avx512() {
        // SAFETY: the CPU has AVX-512F and BW (`Isa::current` is the detected set, capped);
        // `src` holds the `len` values read (asserted above).
        unsafe { round_run_avx512(dst, src) };
        return;
    }
    dst.iter_mut()
        .zip(src.iter().step_by(step))
        .for_each(|(o, &v)| *o = to_bf16(v));
}

/// `dst[k] = to_bf16(low[k * step]) | to_bf16(high[k * step]) << 16` (zero high halves
/// without `high`): a run of [`PairGrid`] channel pairs. On AVX-512 CPUs a step of 1 takes
/// 16 positions an instruction ([`bf16_avx512`]).
pub(super) fn pair_run(dst: &mut [u32], low: &[f32], high: Option<&[f32]>, step: usize) {
    let len = dst.len();
    let inside = |v: &[f32]| len == 0 || (len - 1) * step < v.len();
    assert!(
        inside(low) && high.is_none_or(inside),
        "bf16 pair run bounds"
    );
    #[cfg(target_arch = "x86_64")]
    if step == 1 && Isa::current().has_avx512() {
        // SAFETY: the CPU has AVX-512F and BW (`Isa::current` is the detected set, capped);
        // `low` and `high` hold the `len` values read (asserted above).
        unsafe { pair_run_avx512(dst, low, high) };
        return;
    }
    for (k, o) in dst.iter_mut().enumerate() {
        let hi = high.map_or(0, |h| to_bf16(h[k * step]) as u32);
        *o = to_bf16(low[k * step]) as u32 | hi << 16;
    }
}

/// [`to_bf16`] of 16 lanes, each result in the low half of its 32-bit lane: the same integer
/// rounding (add `0x7FFF` plus the kept mantissa's lowest bit, shift), NaNs made quiet.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
fn bf16_avx512(v: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512i {
    use std::arch::x86_64::*;
    let b = _mm512_castps_si512(v);
    let high = _mm512_srli_epi32(b, 16);
    let lsb = _mm512_and_si512(high, _mm512_set1_epi32(1));
    let bias = _mm512_add_epi32(lsb, _mm512_set1_epi32(0x7FFF));
    let rounded = _mm512_srli_epi32(_mm512_add_epi32(b, bias), 16);
    let magnitude = _mm512_and_si512(b, _mm512_set1_epi32(0x7FFF_FFFF));
    let nan = _mm512_cmpgt_epi32_mask(magnitude, _mm512_set1_epi32(0x7F80_0000));
    let quiet = _mm512_or_si512(high, _mm512_set1_epi32(0x40));
    _mm512_mask_blend_epi32(nan, rounded, quiet)
}

/// The AVX-512 body of [`round_run`] for a step of 1.
///
/// # Safety
/// The CPU has AVX-512F and BW; `src` holds at least `dst.len()` values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn round_run_avx512(dst: &mut [u16], src: &[f32]) {
    use std::arch::x86_64::*;
    let full = dst.len() / 16 * 16;
    for k in (0..full).step_by(16) {
        // SAFETY: lanes `k .. k + 16` of both slices exist (k + 16 <= full <= len).
        unsafe {
            let v = _mm512_loadu_ps(src.as_ptr().add(k));
            let h = _mm512_cvtepi32_epi16(bf16_avx512(v));
            _mm256_storeu_si256(dst.as_mut_ptr().add(k) as *mut __m256i, h);
        }
    }
    for k in full..dst.len() {
        dst[k] = to_bf16(src[k]);
    }
}

/// The AVX-512 body of [`pair_run`] for a step of 1.
///
/// # Safety
/// The CPU has AVX-512F and BW; `low` (and `high`) hold at least `dst.len()` values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn pair_run_avx512(dst: &mut [u32], low: &[f32], high: Option<&[f32]>) {
    use std::arch::x86_64::*;
    let full = dst.len() / 16 * 16;
    for k in (0..full).step_by(16) {
        // SAFETY: lanes `k .. k + 16` of the slices exist (k + 16 <= full <= len).
        unsafe {
            let lo = bf16_avx512(_mm512_loadu_ps(low.as_ptr().add(k)));
            let hi = match high {
                Some(h) => _mm512_slli_epi32(bf16_avx512(_mm512_loadu_ps(h.as_ptr().add(k))), 16),
                None => _mm512_setzero_si512(),
            };
            _mm512_storeu_si512(
                dst.as_mut_ptr().add(k) as *mut __m512i,
                _mm512_or_si512(lo, hi),
            );
        }
    }
    for k in full..dst.len() {
        let hi = high.map_or(0, |h| to_bf16(h[k]) as u32);
        dst[k] = to_bf16(low[k]) as u32 | hi << 16;
    }
}

/// The bf16 value `h` as f32 (exact).
#[inline]
pub(crate) fn from_bf16(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// The stride phases of a convolution's zero-padded input, the layout both AMX kernels read:
/// phase `(a, b, c)` position `m` holds input `m * stride + (a, b, c) + min(offsets)`, so a
/// tap at grid coordinate `t` (per dimension, `offset - min(offsets)`) reads phase
/// `t % stride` at `output + t / stride`: every convolution, strided or not, becomes a sum
/// of shifted reads of consecutive positions, what a tile load wants. With stride 1 there is
/// one phase and this is the direct kernel's padded grid. Output `o` (flattened in [`dims`])
/// reads tap `t` at plane position `taps[t] + o`.
///
/// [`dims`]: Self::dims
pub(super) struct Phases {
    /// Extents (d, h, w) of one phase: output + the taps' reach / stride.
    pub(super) dims: [usize; 3],
    /// Offset of each tap (phase plane + shift), in [`Geometry::offsets`] order (d, h, w).
    pub(super) taps: Vec<usize>,
    /// Input offset of grid coordinate 0, per dimension (the smallest tap offset).
    lo: [isize; 3],
    /// The stride the phases are for.
    stride: [usize; 3],
}

impl Phases {
    pub(super) fn new(g: &Geometry) -> Self {
        let lo: [isize; 3] = std::array::from_fn(|i| *g.offsets[i].iter().min().unwrap_or(&0));
        let hi: [isize; 3] = std::array::from_fn(|i| *g.offsets[i].iter().max().unwrap_or(&0));
        let s = g.stride;
        let dims: [usize; 3] =
            std::array::from_fn(|i| g.output[i] + (hi[i] - lo[i]) as usize / s[i]);
        let [_, p1, p2] = dims;
        let phase_len: usize = dims.iter().product();
        let mut taps = Vec::with_capacity(g.taps());
        for &fd in &g.offsets[0] {
            for &fh in &g.offsets[1] {
                for &fw in &g.offsets[2] {
                    let t = [fd - lo[0], fh - lo[1], fw - lo[2]].map(|v| v as usize);
                    let phase = ((t[0] % s[0]) * s[1] + t[1] % s[1]) * s[2] + t[2] % s[2];
                    let shift = ((t[0] / s[0]) * p1 + t[1] / s[1]) * p2 + t[2] / s[2];
                    taps.push(phase * phase_len + shift);
                }
            }
        }
        Self {
            dims,
            taps,
            lo,
            stride: s,
        }
    }

    /// Positions of one phase.
    pub(super) fn phase_len(&self) -> usize {
        self.dims.iter().product()
    }

    /// Positions of all phases, one after the other.
    pub(super) fn plane(&self) -> usize {
        self.stride.iter().product::<usize>() * self.phase_len()
    }

    /// Calls `put(plane position, input position, len)` for every run of plane positions
    /// that hold input values (the rest is padding, zero): plane positions `at .. at + len`
    /// hold inputs `i, i + stride[2], ..` (flattened in `g.input`), the W stride apart.
    pub(super) fn for_each_run(&self, g: &Geometry, mut put: impl FnMut(usize, usize, usize)) {
        let (s, lo, [p0, p1, p2]) = (self.stride, self.lo, self.dims);
        let [id_n, ih_n, iw_n] = g.input;
        let inside = |v: isize, n: usize| (v >= 0 && (v as usize) < n).then_some(v as usize);
        for phase in 0..s[0] * s[1] * s[2] {
            let (a, b, c) = (phase / (s[1] * s[2]), phase / s[2] % s[1], phase % s[2]);
            // W: m2 * s + off inside 0 .. iw_n for m2 in first .. end.
            let (off, sw) = (c as isize + lo[2], s[2] as isize);
            let first = if off >= 0 { 0 } else { (-off + sw - 1) / sw };
            let end = ((iw_n as isize - off + sw - 1) / sw).clamp(0, p2 as isize);
            if end <= first {
                continue;
            }
            let (first, len) = (first as usize, (end - first) as usize);
            let w0 = (first as isize * sw + off) as usize;
            for m0 in 0..p0 {
                let Some(d) = inside((m0 * s[0] + a) as isize + lo[0], id_n) else {
                    continue;
                };
                for m1 in 0..p1 {
                    let Some(h) = inside((m1 * s[1] + b) as isize + lo[1], ih_n) else {
                        continue;
                    };
                    let at = phase * self.phase_len() + (m0 * p1 + m1) * p2 + first;
                    put(at, (d * ih_n + h) * iw_n + w0, len);
                }
            }
        }
    }

    /// Grid offset of a tap with input offsets `o` (d, h, w) in a stride-1 grid (within the
    /// offsets the grid was built for).
    pub(super) fn offset(&self, o: [isize; 3]) -> usize {
        assert_eq!(
            self.stride, [1; 3],
            "bf16 grid: tap offsets of a strided grid"
        );
        let [_, p1, p2] = self.dims;
        let e: [usize; 3] = std::array::from_fn(|i| (o[i] - self.lo[i]) as usize);
        (e[0] * p1 + e[1]) * p2 + e[2]
    }
}

/// One batch item's zero-padded input ([`Phases`]) in bf16 channel pairs:
/// `data[pair * pstride + position]` holds channels `2 * pair` (low half) and `2 * pair + 1`
/// (high half) at that plane position, zero past `ci`.
pub(super) struct PairGrid {
    pub(super) data: Vec<u32>,
    /// Elements (pairs) between two pair planes: an odd number of 16-element cache lines,
    /// so that the rows of a tile, or the pairs a vector kernel steps through, fall in
    /// different L1 sets.
    pub(super) pstride: usize,
    /// The phases and taps of the plane.
    pub(super) layout: Phases,
}

impl PairGrid {
    /// The grid of `x` (one batch item, `[ci, input]`) for `g`: pair planes for the input
    /// channels rounded up to a multiple of `channels` (zeros past `ci`), and slack for a
    /// block of `pos_block` positions that starts up to a phase past the last output.
    pub(super) fn new(g: &Geometry, x: &[f32], channels: usize, pos_block: usize) -> Self {
        let layout = Phases::new(g);
        let lines = layout.plane().div_ceil(16);
        let pstride = 16 * (lines + 1 - lines % 2);
        let pairs = g.ci.div_ceil(channels) * channels.div_ceil(2);
        let reach = layout.taps.iter().max().copied().unwrap_or(0) + layout.phase_len() + pos_block;
        let mut data = vec![0u32; pairs * pstride + reach];
        let in_len = g.in_len();
        data[..pairs * pstride]
            .par_chunks_mut(pstride)
            .enumerate()
            .for_each(|(pair, dst)| {
                let channel = |c: usize| (c < g.ci).then(|| &x[c * in_len..][..in_len]);
                let (lo_ch, hi_ch) = (channel(2 * pair), channel(2 * pair + 1));
                let Some(lo_ch) = lo_ch else { return };
                let sw = g.stride[2];
                layout.for_each_run(g, |at, i, len| {
                    let high = hi_ch.map(|hc| &hc[i..]);
                    pair_run(&mut dst[at..at + len], &lo_ch[i..], high, sw);
                });
            });
        Self {
            data,
            pstride,
            layout,
        }
    }
}

/// How a bf16 kernel reads a [`PairGrid`]: the channel multiple its pair planes are padded to,
/// and the output channels and positions of one tile.
#[derive(Clone, Copy)]
pub(super) struct PairTiles {
    pub(super) channels: usize,
    pub(super) co_block: usize,
    pub(super) pos_block: usize,
}

/// The forward driver both bf16 kernel families share: one [`PairGrid`] per batch item and the
/// direct kernel's task loop ([`forward_tasks`]); `run(grid, taps, job)` fills a job's tile
/// over the tap offsets `taps`.
pub(super) fn forward_on_pairs(
    g: &Geometry,
    x: &[f32],
    w: &[f32],
    k: PairTiles,
    run: impl Fn(&PairGrid, &[usize], TileJob<'_>) + Sync,
    epi: Option<&Epilogue<'_>>,
) -> Vec<f32> {
    let x_item = g.ci * g.in_len();
    let item =
        |n: usize| PairGrid::new(g, &x[n * x_item..(n + 1) * x_item], k.channels, k.pos_block);
    let job = |grid: &PairGrid, job: TileJob<'_>| run(grid, &grid.layout.taps, job);
    let dims = |p: &PairGrid| p.layout.dims;
    forward_tasks(g, x, w, k.co_block, k.pos_block, dims, item, job, epi)
}

/// The transposed driver both bf16 kernel families share ([`TransposeGeometry`]'s phase
/// decomposition): one [`PairGrid`] per batch item for every output phase, the task loop of
/// [`transposed_tasks`]; `run(grid, taps, packed, job)` fills a job's tile over its phase's
/// tap offsets with that phase's packed weights (`phases`, from
/// [`TransposeGeometry::packed_phases`]; a phase without taps gives zeros). Callers check the
/// sizes.
pub(super) fn transposed_on_pairs<T: Sync>(
    t: &TransposeGeometry,
    x: &[f32],
    phases: &[(PhaseTaps, Vec<T>)],
    k: PairTiles,
    run: impl Fn(&PairGrid, &[usize], &[T], TileJob<'_>) + Sync,
    epi: Option<&Epilogue<'_>>,
) -> Vec<f32> {
    let grid_geometry = t.grid();
    let x_item = t.ci * t.input.iter().product::<usize>();
    let item = |n: usize| {
        let x = &x[n * x_item..(n + 1) * x_item];
        let grid = PairGrid::new(&grid_geometry, x, k.channels, k.pos_block);
        let offsets: Vec<Vec<usize>> = phases
            .iter()
            .map(|(taps, _)| taps.iter().map(|&(_, o)| grid.layout.offset(o)).collect())
            .collect();
        (grid, offsets)
    };
    let job = |(grid, offsets): &(PairGrid, Vec<Vec<usize>>), job: TileJob<'_>| {
        let taps = &offsets[job.phase];
        if taps.is_empty() {
            job.tile.fill(0.0);
        } else {
            run(grid, taps, &phases[job.phase].1, job);
        }
    };
    let dims = |g: &(PairGrid, Vec<Vec<usize>>)| g.0.layout.dims;
    transposed_tasks(t, k.co_block, k.pos_block, dims, item, job, epi)
}
