//! The Winograd primitives on AVX2 `__m256` vectors with FMA.

use super::{Lanes, Plan, Scratch};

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
}

/// [`super::block_with`] on `ymm` registers. Panics on a CPU without AVX2 and FMA (the
/// dispatch, `super::applies`, sends only AVX2 CPUs here).
pub(super) fn block(
    p: &Plan,
    grid: &[f32],
    u: &[f32],
    count: usize,
    first: usize,
    s: &mut Scratch,
) {
    #[cfg(target_arch = "x86_64")]
    {
        assert!(
            crate::kernels::cpu::Isa::detect() >= crate::kernels::cpu::Isa::Avx2,
            "the AVX2 Winograd kernel on a CPU without AVX2 and FMA"
        );
        // SAFETY: AVX2 and FMA were checked just above.
        unsafe { block_avx2(p, grid, u, count, first, s) }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (p, grid, u, count, first, s);
        unreachable!("the AVX2 Winograd kernel outside x86_64")
    }
}

/// The three stages compiled with AVX2 and FMA enabled, so that [`Ymm`]'s intrinsics inline.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn block_avx2(
    p: &Plan,
    grid: &[f32],
    u: &[f32],
    count: usize,
    first: usize,
    s: &mut Scratch,
) {
    super::block_with::<Ymm>(p, grid, u, count, first, s);
}
