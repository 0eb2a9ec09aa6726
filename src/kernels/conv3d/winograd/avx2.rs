//! The Winograd primitives on AVX2 `__m256` vectors with FMA.

use std::ops::Range;

use super::{Lanes, Out, Plan, Scratch};

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// Eight fp32 lanes in a `ymm` register. Private to this module and made only inside
/// [`block_avx2`], which runs only after [`block`] has checked that the CPU has AVX2 and FMA:
/// that is what makes the intrinsics below sound.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct Ymm(__m256);

#[cfg(target_arch = "x86_64")]
impl Lanes for Ymm {
    #[inline(always)]
    fn zero() -> Self {
        // SAFETY: AVX is present (see `Ymm`).
        Self(unsafe { _mm256_setzero_ps() })
    }
    #[inline(always)]
    fn splat(v: f32) -> Self {
        // SAFETY: AVX is present (see `Ymm`).
        Self(unsafe { _mm256_set1_ps(v) })
    }
    #[inline(always)]
    fn load(s: &[f32]) -> Self {
        assert!(s.len() >= 8);
        // SAFETY: AVX is present (see `Ymm`) and `s` holds the 8 values read (asserted);
        // `loadu` has no alignment requirement.
        Self(unsafe { _mm256_loadu_ps(s.as_ptr()) })
    }
    #[inline(always)]
    fn store(self, s: &mut [f32]) {
        assert!(s.len() >= 8);
        // SAFETY: AVX is present (see `Ymm`) and `s` holds the 8 values written (asserted).
        unsafe { _mm256_storeu_ps(s.as_mut_ptr(), self.0) }
    }
    #[inline(always)]
    fn add(self, o: Self) -> Self {
        // SAFETY: AVX is present (see `Ymm`).
        Self(unsafe { _mm256_add_ps(self.0, o.0) })
    }
    #[inline(always)]
    fn sub(self, o: Self) -> Self {
        // SAFETY: AVX is present (see `Ymm`).
        Self(unsafe { _mm256_sub_ps(self.0, o.0) })
    }
    #[inline(always)]
    fn mul_add(self, b: Self, c: Self) -> Self {
        // SAFETY: FMA is present (see `Ymm`).
        Self(unsafe { _mm256_fmadd_ps(self.0, b.0, c.0) })
    }
    #[inline(always)]
    fn mul(self, o: Self) -> Self {
        // SAFETY: AVX is present (see `Ymm`).
        Self(unsafe { _mm256_mul_ps(self.0, o.0) })
    }
    #[inline(always)]
    fn relu(self) -> Self {
        // SAFETY: AVX is present (see `Ymm`). The ordered "less than" is false for NaN, so
        // a NaN lane is kept.
        Self(unsafe {
            let negative = _mm256_cmp_ps::<_CMP_LT_OQ>(self.0, _mm256_setzero_ps());
            _mm256_andnot_ps(negative, self.0)
        })
    }
    #[inline(always)]
    fn transpose(r: [Self; 8]) -> [Self; 8] {
        // SAFETY: AVX is present (see `Ymm`). Pairs of rows interleaved, then pairs of
        // pairs, then the 128-bit halves swapped across.
        unsafe {
            let t0 = _mm256_unpacklo_ps(r[0].0, r[1].0);
            let t1 = _mm256_unpackhi_ps(r[0].0, r[1].0);
            let t2 = _mm256_unpacklo_ps(r[2].0, r[3].0);
            let t3 = _mm256_unpackhi_ps(r[2].0, r[3].0);
            let t4 = _mm256_unpacklo_ps(r[4].0, r[5].0);
            let t5 = _mm256_unpackhi_ps(r[4].0, r[5].0);
            let t6 = _mm256_unpacklo_ps(r[6].0, r[7].0);
            let t7 = _mm256_unpackhi_ps(r[6].0, r[7].0);
            let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
            let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
            let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
            let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
            let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
            let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
            let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
            let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
            [
                Self(_mm256_permute2f128_ps::<0x20>(u0, u4)),
                Self(_mm256_permute2f128_ps::<0x20>(u1, u5)),
                Self(_mm256_permute2f128_ps::<0x20>(u2, u6)),
                Self(_mm256_permute2f128_ps::<0x20>(u3, u7)),
                Self(_mm256_permute2f128_ps::<0x31>(u0, u4)),
                Self(_mm256_permute2f128_ps::<0x31>(u1, u5)),
                Self(_mm256_permute2f128_ps::<0x31>(u2, u6)),
                Self(_mm256_permute2f128_ps::<0x31>(u3, u7)),
            ]
        }
    }
    #[inline(always)]
    fn load_halves(lo: &[f32], hi: &[f32]) -> Self {
        assert!(lo.len() >= 4 && hi.len() >= 4);
        // SAFETY: AVX is present (see `Ymm`) and both slices hold the 4 values read
        // (asserted); unaligned loads.
        Self(unsafe { _mm256_loadu2_m128(hi.as_ptr(), lo.as_ptr()) })
    }
    #[inline(always)]
    fn store_halves(self, lo: &mut [f32], hi: &mut [f32]) {
        assert!(lo.len() >= 4 && hi.len() >= 4);
        // SAFETY: AVX is present (see `Ymm`) and both slices hold the 4 values written
        // (asserted); unaligned stores.
        unsafe { _mm256_storeu2_m128(hi.as_mut_ptr(), lo.as_mut_ptr(), self.0) }
    }
}

/// [`super::block_with`] on `ymm` registers. Panics on a CPU without AVX2 and FMA (the
/// dispatch, `super::applies`, sends only AVX2 CPUs here).
pub(super) fn block(
    p: &Plan,
    grid: &[f32],
    u: &[f32],
    tiles: Range<usize>,
    s: &mut Scratch,
    out: &Out<'_>,
) {
    #[cfg(target_arch = "x86_64")]
    {
        assert!(
            crate::kernels::cpu::Isa::detect().has_avx2(),
            "the AVX2 Winograd kernel on a CPU without AVX2 and FMA"
        );
        // SAFETY: AVX2 and FMA were checked just above.
        unsafe { block_avx2(p, grid, u, tiles, s, out) }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (p, grid, u, tiles, s, out);
        unreachable!("the AVX2 Winograd kernel outside x86_64")
    }
}

/// [`super::pack_slab_with`] on `ymm` registers. Panics on a CPU without AVX2 and FMA.
pub(super) fn pack_slab(p: &Plan, x: &[f32], slab: usize, dst: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        assert!(
            crate::kernels::cpu::Isa::detect().has_avx2(),
            "the AVX2 Winograd kernel on a CPU without AVX2 and FMA"
        );
        // SAFETY: AVX2 and FMA were checked just above.
        unsafe { pack_slab_avx2(p, x, slab, dst) }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (p, x, slab, dst);
        unreachable!("the AVX2 Winograd kernel outside x86_64")
    }
}

/// [`super::pack_slab_with`] compiled with AVX2 and FMA enabled.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn pack_slab_avx2(p: &Plan, x: &[f32], slab: usize, dst: &mut [f32]) {
    super::pack_slab_with::<Ymm>(p, x, slab, dst);
}

/// The three stages compiled with AVX2 and FMA enabled, so that [`Ymm`]'s intrinsics inline.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn block_avx2(
    p: &Plan,
    grid: &[f32],
    u: &[f32],
    tiles: Range<usize>,
    s: &mut Scratch,
    out: &Out<'_>,
) {
    super::block_with::<Ymm>(p, grid, u, tiles, s, out);
}

/// [`super::moves`] on `ymm` registers (tests; the caller checks that the CPU has AVX2).
#[cfg(all(test, target_arch = "x86_64"))]
pub(super) fn check_moves(v: &[f32]) -> Vec<f32> {
    assert!(crate::kernels::cpu::Isa::detect().has_avx2());
    #[target_feature(enable = "avx2,fma")]
    unsafe fn run(v: &[f32]) -> Vec<f32> {
        super::moves::<Ymm>(v)
    }
    // SAFETY: AVX2 and FMA were checked just above.
    unsafe { run(v) }
}
