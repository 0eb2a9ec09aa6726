//! The Winograd primitives in plain Rust on `[f32; 8]`: any CPU, and the second path the
//! tests compare the AVX2 one with.

use super::{Lanes, Plan, Scratch};

/// Eight fp32 lanes as an array.
#[derive(Clone, Copy)]
struct Array([f32; 8]);

impl Lanes for Array {
    #[inline(always)]
    fn zero() -> Self {
        Self([0.0; 8])
    }
    #[inline(always)]
    fn splat(v: f32) -> Self {
        Self([v; 8])
    }
    #[inline(always)]
    fn load(s: &[f32]) -> Self {
        Self(s[..8].try_into().expect("8 values"))
    }
    #[inline(always)]
    fn store(self, s: &mut [f32]) {
        s[..8].copy_from_slice(&self.0);
    }
    #[inline(always)]
    fn add(self, o: Self) -> Self {
        Self(std::array::from_fn(|i| self.0[i] + o.0[i]))
    }
    #[inline(always)]
    fn sub(self, o: Self) -> Self {
        Self(std::array::from_fn(|i| self.0[i] - o.0[i]))
    }
    #[inline(always)]
    fn mul_add(self, b: Self, c: Self) -> Self {
        Self(std::array::from_fn(|i| self.0[i] * b.0[i] + c.0[i]))
    }
}

/// [`super::block_with`] on arrays.
pub(super) fn block(
    p: &Plan,
    grid: &[f32],
    u: &[f32],
    count: usize,
    first: usize,
    s: &mut Scratch,
) {
    super::block_with::<Array>(p, grid, u, count, first, s);
}
