//! The SIMD lanes of sparsity expansion ([`crate::guidance::expansion`] holds its rules):
//! the image as padded colour planes, the colour test of 64 pixels at once as a bit mask,
//! the 16 cell keys of a region's window in registers, and the merge of a region's row
//! into a band. Each has a portable version and AVX2 / AVX-512BW versions, chosen by
//! [`crate::kernels::cpu::Isa`]; the expansion's tests run every version this CPU has and
//! compare them.

use rayon::prelude::*;

/// Columns of padding on each side of every plane row, so that a 64-pixel window centred
/// on any pixel can be loaded without bounds checks (the padding is never part of a region:
/// arms are clipped to the image).
pub(crate) const PAD: usize = 32;

/// The image as three planes with [`PAD`] columns of padding per side, for vectorised
/// colour tests.
pub(crate) struct Planes {
    r: Vec<u8>,
    g: Vec<u8>,
    b: Vec<u8>,
    /// Row stride, `w + 2 * PAD`.
    stride: usize,
}

impl Planes {
    pub(crate) fn new(rgb: &[u8], w: usize, h: usize) -> Self {
        Self::from_values(rgb, w, h, |v| v)
    }

    /// The planes of an interleaved RGB image of any value type, converted by `to_u8`.
    pub(crate) fn from_values<T: Copy + Sync>(
        rgb: &[T],
        w: usize,
        h: usize,
        to_u8: impl Fn(T) -> u8 + Sync,
    ) -> Self {
        let stride = w + 2 * PAD;
        let n = stride * h;
        let (mut r, mut g, mut b) = (vec![0; n], vec![0; n], vec![0; n]);
        if w > 0 {
            r.par_chunks_mut(stride)
                .zip(g.par_chunks_mut(stride))
                .zip(b.par_chunks_mut(stride))
                .zip(rgb.par_chunks_exact(3 * w))
                .for_each_init(
                    || vec![0u8; 3 * w],
                    |bytes, (((r, g), b), row)| {
                        // The row converted in one contiguous (vectorised) map, then split
                        // into channels: converting inside the split ran scalar.
                        for (o, &v) in bytes.iter_mut().zip(row) {
                            *o = to_u8(v);
                        }
                        let (r, g, b) = (
                            &mut r[PAD..PAD + w],
                            &mut g[PAD..PAD + w],
                            &mut b[PAD..PAD + w],
                        );
                        for (x, p) in bytes.chunks_exact(3).enumerate() {
                            (r[x], g[x], b[x]) = (p[0], p[1], p[2]);
                        }
                    },
                );
        }
        Self { r, g, b, stride }
    }

    /// Index of pixel `(x, y)` in the planes.
    #[inline(always)]
    pub(crate) fn at(&self, x: usize, y: usize) -> usize {
        y * self.stride + PAD + x
    }

    /// The colour of pixel `(x, y)`.
    #[inline(always)]
    pub(crate) fn rgb(&self, x: usize, y: usize) -> [u8; 3] {
        let i = self.at(x, y);
        [self.r[i], self.g[i], self.b[i]]
    }

    /// Channel-max colour difference of plane index `i` to `anchor` is at most `tau`.
    #[inline(always)]
    pub(crate) fn close(&self, i: usize, anchor: [u8; 3], tau: u8) -> bool {
        self.r[i].abs_diff(anchor[0]) <= tau
            && self.g[i].abs_diff(anchor[1]) <= tau
            && self.b[i].abs_diff(anchor[2]) <= tau
    }

    /// `pass[k] = 1` where plane index `start + k` is within `tau` of `anchor` (branch-free,
    /// so the compiler vectorises it).
    #[inline(always)]
    pub(crate) fn pass_row(&self, start: usize, pass: &mut [u8], anchor: [u8; 3], tau: u8) {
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

    /// Bit `k` set where pixel `(x - 32 + k, y)` is within `tau` of `anchor`, for the 64
    /// pixels around `x` (bits outside the image are meaningless; callers clip).
    #[inline(always)]
    pub(crate) fn pass_mask(&self, x: usize, y: usize, anchor: [u8; 3], tau: u8) -> u64 {
        // Plane index of pixel (x - 32, y): inside the row's left padding at worst.
        let start = self.at(x, y) - 32;
        let (r, g, b) = (
            &self.r[start..start + 64],
            &self.g[start..start + 64],
            &self.b[start..start + 64],
        );
        let [ar, ag, ab] = anchor;
        let mut mask = 0u64;
        for k in 0..64 {
            let dr = r[k].max(ar) - r[k].min(ar);
            let dg = g[k].max(ag) - g[k].min(ag);
            let db = b[k].max(ab) - b[k].min(ab);
            mask |= ((dr.max(dg).max(db) <= tau) as u64) << k;
        }
        mask
    }

    /// [`Planes::pass_mask`] with AVX2. `|v - a| <= tau` is `lo <= v <= hi` with
    /// `lo = a - tau`, `hi = a + tau` (saturated), that is `(v - lo) mod 256 <= hi - lo`: one
    /// subtraction, one `min`, one compare per channel; the channels ANDed, packed by
    /// `movemask`.
    ///
    /// # Safety
    /// The CPU has AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    pub(crate) unsafe fn pass_mask_avx2(
        &self,
        x: usize,
        y: usize,
        anchor: [u8; 3],
        tau: u8,
    ) -> u64 {
        use std::arch::x86_64::*;
        let start = self.at(x, y) - 32;
        let mut halves = [0u32; 2];
        for (half, bits) in halves.iter_mut().enumerate() {
            let mut ok = _mm256_set1_epi8(-1);
            for (plane, a) in [
                (&self.r, anchor[0]),
                (&self.g, anchor[1]),
                (&self.b, anchor[2]),
            ] {
                let (lo, range) = color_range(a, tau);
                let window = &plane[start + 32 * half..start + 32 * half + 32];
                // SAFETY: `window` is 32 bytes long (bounds-checked slice above).
                let v = unsafe { _mm256_loadu_si256(window.as_ptr() as *const __m256i) };
                let d = _mm256_sub_epi8(v, _mm256_set1_epi8(lo as i8));
                let m = _mm256_min_epu8(d, _mm256_set1_epi8(range as i8));
                ok = _mm256_and_si256(ok, _mm256_cmpeq_epi8(m, d));
            }
            *bits = _mm256_movemask_epi8(ok) as u32;
        }
        halves[0] as u64 | (halves[1] as u64) << 32
    }

    /// [`Planes::pass_mask`] with AVX-512BW: the test of [`Planes::pass_mask_avx2`] on 64
    /// bytes at once, each channel's compare masked by the previous one's result.
    ///
    /// # Safety
    /// The CPU has AVX-512F and AVX-512BW.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bw")]
    pub(crate) unsafe fn pass_mask_avx512(
        &self,
        x: usize,
        y: usize,
        anchor: [u8; 3],
        tau: u8,
    ) -> u64 {
        use std::arch::x86_64::*;
        let start = self.at(x, y) - 32;
        let mut ok: __mmask64 = !0;
        for (plane, a) in [
            (&self.r, anchor[0]),
            (&self.g, anchor[1]),
            (&self.b, anchor[2]),
        ] {
            let (lo, range) = color_range(a, tau);
            let window = &plane[start..start + 64];
            // SAFETY: `window` is 64 bytes long (bounds-checked slice above).
            let v = unsafe { _mm512_loadu_si512(window.as_ptr().cast()) };
            let d = _mm512_sub_epi8(v, _mm512_set1_epi8(lo as i8));
            ok = _mm512_mask_cmple_epu8_mask(ok, d, _mm512_set1_epi8(range as i8));
        }
        ok
    }
}

/// `(lo, hi - lo)` of the values within `tau` of `a` (`lo = a - tau`, `hi = a + tau`,
/// saturated to 0..=255): `v` passes when `v.wrapping_sub(lo) <= hi - lo`.
#[inline(always)]
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))] // only the SIMD lanes use it
pub(crate) fn color_range(a: u8, tau: u8) -> (u8, u8) {
    let lo = a.saturating_sub(tau);
    (lo, a.saturating_add(tau) - lo)
}

/// The 16 cell keys of a region's window (see [`Job::run_cells`]) held in registers, with
/// the row masks of the same instruction set: portable code, AVX2 or AVX-512BW. Written
/// with intrinsics: the portable loops over `[u32; 16]` compiled to scalar branches.
pub(crate) trait CellLanes: Copy {
    /// All lanes empty (`u32::MAX`).
    ///
    /// # Safety
    /// The CPU has the implementation's instruction set (as for every method).
    unsafe fn empty() -> Self;
    /// `lane[j] = min(lane[j], table[j] + row_key)` for the lanes `lo..=hi`.
    unsafe fn accumulate(self, table: &[u32; 16], row_key: u32, lo: usize, hi: usize) -> Self;
    /// `out[j] = min(out[j], lane[j])` for `j < 16` (`out` holds at least 16 keys).
    unsafe fn flush(self, out: &mut [u32]);
    /// [`Planes::pass_mask`] of row `y` around column `x`.
    unsafe fn mask(p: &Planes, x: usize, y: usize, anchor: [u8; 3], tau: u8) -> u64;
}

impl CellLanes for [u32; 16] {
    unsafe fn empty() -> Self {
        [u32::MAX; 16]
    }
    unsafe fn accumulate(mut self, table: &[u32; 16], row_key: u32, lo: usize, hi: usize) -> Self {
        for j in lo..=hi {
            self[j] = self[j].min(table[j].wrapping_add(row_key));
        }
        self
    }
    unsafe fn flush(self, out: &mut [u32]) {
        for (o, a) in out.iter_mut().zip(self) {
            *o = (*o).min(a);
        }
    }
    unsafe fn mask(p: &Planes, x: usize, y: usize, anchor: [u8; 3], tau: u8) -> u64 {
        p.pass_mask(x, y, anchor, tau)
    }
}

/// AVX2: two registers of 8 lanes.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
pub(crate) struct Avx2Lanes([std::arch::x86_64::__m256i; 2]);

#[cfg(target_arch = "x86_64")]
impl CellLanes for Avx2Lanes {
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn empty() -> Self {
        use std::arch::x86_64::*;
        Self([_mm256_set1_epi32(-1); 2])
    }
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn accumulate(self, table: &[u32; 16], row_key: u32, lo: usize, hi: usize) -> Self {
        use std::arch::x86_64::*;
        let rk = _mm256_set1_epi32(row_key as i32);
        let (lo, span) = (
            _mm256_set1_epi32(lo as i32),
            _mm256_set1_epi32((hi - lo) as i32),
        );
        let mut out = self.0;
        for (half, acc) in out.iter_mut().enumerate() {
            let j = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
            let j = _mm256_add_epi32(j, _mm256_set1_epi32(8 * half as i32));
            // Inside `lo..=hi`: `j - lo <= hi - lo` unsigned.
            let off = _mm256_sub_epi32(j, lo);
            let inside = _mm256_cmpeq_epi32(_mm256_min_epu32(off, span), off);
            // SAFETY: `table` has 16 values; this reads 8 from `8 * half`.
            let t = unsafe { _mm256_loadu_si256(table.as_ptr().add(8 * half).cast()) };
            // Outside lanes become u32::MAX (all ones): no effect on the minimum.
            let key = _mm256_or_si256(
                _mm256_add_epi32(t, rk),
                _mm256_xor_si256(inside, _mm256_set1_epi32(-1)),
            );
            *acc = _mm256_min_epu32(*acc, key);
        }
        Self(out)
    }
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn flush(self, out: &mut [u32]) {
        use std::arch::x86_64::*;
        let out = &mut out[..16];
        for (half, acc) in self.0.into_iter().enumerate() {
            // SAFETY: `out` has 16 values; this reads and writes 8 from `8 * half`.
            unsafe {
                let o = out.as_mut_ptr().add(8 * half).cast();
                _mm256_storeu_si256(o, _mm256_min_epu32(_mm256_loadu_si256(o), acc));
            }
        }
    }
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn mask(p: &Planes, x: usize, y: usize, anchor: [u8; 3], tau: u8) -> u64 {
        // SAFETY: this function's caller guarantees AVX2.
        unsafe { p.pass_mask_avx2(x, y, anchor, tau) }
    }
}

/// AVX-512: one register of 16 lanes, the lane range as a write mask.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
pub(crate) struct Avx512Lanes(std::arch::x86_64::__m512i);

#[cfg(target_arch = "x86_64")]
impl CellLanes for Avx512Lanes {
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw")]
    unsafe fn empty() -> Self {
        use std::arch::x86_64::*;
        Self(_mm512_set1_epi32(-1))
    }
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw")]
    unsafe fn accumulate(self, table: &[u32; 16], row_key: u32, lo: usize, hi: usize) -> Self {
        use std::arch::x86_64::*;
        let lanes = (((1u32 << (hi + 1)) - 1) ^ ((1u32 << lo) - 1)) as __mmask16;
        // SAFETY: `table` has 16 values.
        let t = unsafe { _mm512_loadu_si512(table.as_ptr().cast()) };
        let key = _mm512_add_epi32(t, _mm512_set1_epi32(row_key as i32));
        Self(_mm512_mask_min_epu32(self.0, lanes, self.0, key))
    }
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw")]
    unsafe fn flush(self, out: &mut [u32]) {
        use std::arch::x86_64::*;
        let out = &mut out[..16];
        // SAFETY: `out` has 16 values.
        unsafe {
            let o = out.as_mut_ptr().cast();
            _mm512_storeu_si512(o, _mm512_min_epu32(_mm512_loadu_si512(o), self.0));
        }
    }
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw")]
    unsafe fn mask(p: &Planes, x: usize, y: usize, anchor: [u8; 3], tau: u8) -> u64 {
        // SAFETY: this function's caller guarantees AVX-512F and BW.
        unsafe { p.pass_mask_avx512(x, y, anchor, tau) }
    }
}

/// `out[j] = min(out[j], keys[j] + row_key)`: one row of a region merged into the band.
#[inline(always)]
pub(crate) fn merge(out: &mut [u32], keys: &[u32], row_key: u32) {
    for (slot, &dk) in out.iter_mut().zip(keys) {
        *slot = (*slot).min(dk + row_key);
    }
}

/// [`merge`] with AVX2, 8 keys at a time; the last group overlaps the previous one instead of
/// a scalar tail (a minimum taken twice with the same key is the same minimum). The last group
/// is read before the others are written and written last: reading it back after an
/// overlapping store would stall store-to-load forwarding.
///
/// # Safety
/// The CPU has AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
pub(crate) unsafe fn merge_avx2(out: &mut [u32], keys: &[u32], row_key: u32) {
    use std::arch::x86_64::*;
    let n = out.len().min(keys.len());
    if n < 8 {
        merge(out, keys, row_key);
        return;
    }
    let rk = _mm256_set1_epi32(row_key as i32);
    let (o, k) = (out.as_mut_ptr(), keys.as_ptr());
    // SAFETY: every access below covers 8 elements at an offset <= n - 8 of both slices.
    unsafe {
        let group = |at: usize| {
            let key = _mm256_add_epi32(_mm256_loadu_si256(k.add(at).cast()), rk);
            _mm256_min_epu32(_mm256_loadu_si256(o.add(at).cast()), key)
        };
        let last = group(n - 8);
        let mut at = 0;
        while at + 8 < n {
            _mm256_storeu_si256(o.add(at).cast(), group(at));
            at += 8;
        }
        _mm256_storeu_si256(o.add(n - 8).cast(), last);
    }
}
