//! The Winograd primitives in plain Rust on `[f32; 8]`: any CPU, and the second path the
//! tests compare the AVX2 one with.

use std::ops::Range;

use super::{Lanes, Out, Plan, Scratch};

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
    #[inline(always)]
    fn mul(self, o: Self) -> Self {
        Self(std::array::from_fn(|i| self.0[i] * o.0[i]))
    }
    #[inline(always)]
    fn relu(self) -> Self {
        Self(self.0.map(|v| if v < 0.0 { 0.0 } else { v }))
    }
    #[inline(always)]
    fn transpose(rows: [Self; 8]) -> [Self; 8] {
        std::array::from_fn(|i| Self(std::array::from_fn(|j| rows[j].0[i])))
    }
    #[inline(always)]
    fn load_halves(lo: &[f32], hi: &[f32]) -> Self {
        Self(std::array::from_fn(
            |i| if i < 4 { lo[i] } else { hi[i - 4] },
        ))
    }
    #[inline(always)]
    fn store_halves(self, lo: &mut [f32], hi: &mut [f32]) {
        lo[..4].copy_from_slice(&self.0[..4]);
        hi[..4].copy_from_slice(&self.0[4..]);
    }
}

/// [`super::block_with`] on arrays.
pub(super) fn block(
    p: &Plan,
    grid: &[f32],
    u: &[f32],
    tiles: Range<usize>,
    s: &mut Scratch,
    out: &Out<'_>,
) {
    super::block_with::<Array>(p, grid, u, tiles, s, out);
}

/// [`super::pack_slab_with`] on arrays.
pub(super) fn pack_slab(p: &Plan, x: &[f32], slab: usize, dst: &mut [f32]) {
    super::pack_slab_with::<Array>(p, x, slab, dst);
}

/// [`super::moves`] on arrays (tests).
#[cfg(test)]
pub(super) fn check_moves(v: &[f32]) -> Vec<f32> {
    super::moves::<Array>(v)
}
