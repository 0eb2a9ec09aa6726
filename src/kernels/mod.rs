//! CPU kernels behind the network, in the `gemm` crate's layout: [`cpu`] is the one place
//! that decides which instruction set runs; each kernel has a portable path and the SIMD
//! paths this CPU may take, all tested against each other on the machine that runs the
//! tests.
//!
//! - [`batch_norm`]: training BatchNorm (batch statistics) and its backward in fused passes,
//!   a backend extension like the convolutions;
//! - [`conv3d`]: 3-D (and 2-D) convolutions, forward and backward, with the BatchNorm,
//!   residual and ReLU fused at inference, plugged into burn as a backend extension;
//! - [`expansion`]: the SIMD lanes of sparsity expansion (padded colour planes, 64-pixel
//!   colour masks, cell keys in registers, row merges);
//! - [`par_zeroed`]: large buffers zeroed and filled chunk by chunk on the thread pool.

pub(crate) mod batch_norm;
pub(crate) mod conv3d;
pub(crate) mod cpu;
pub(crate) mod expansion;

use rayon::prelude::*;
use std::mem::MaybeUninit;

/// A vector of `len` values: zeros, then `fill(i, chunk)` on each `chunk`-long piece `i`
/// (the last may be shorter), one piece per rayon task.
///
/// Decision: what `vec![0.0; len]` and a parallel fill did in two steps, in one. There the
/// allocator zeroes the whole buffer on the calling thread (and the first touch of fresh
/// pages happens there too) while the other threads wait: for the 5-D volumes of a guided
/// Motorcycle frame about 0.3 s of one core on a 2-core Zen 3 EPYC, `perf` samples of
/// `memset` and `clear_page_erms` on the main thread under the Winograd grid and the cost
/// volume. Here each piece is zeroed and filled by the worker that computes it.
pub(crate) fn par_zeroed(
    len: usize,
    chunk: usize,
    fill: impl Fn(usize, &mut [f32]) + Sync,
) -> Vec<f32> {
    let mut out: Vec<f32> = Vec::with_capacity(len);
    out.spare_capacity_mut()[..len]
        .par_chunks_mut(chunk.max(1))
        .enumerate()
        .for_each(|(i, piece)| {
            piece.fill(MaybeUninit::new(0.0));
            // SAFETY: every element of `piece` was initialised by the fill above, and
            // `MaybeUninit<f32>` has the layout of `f32`.
            let piece =
                unsafe { std::slice::from_raw_parts_mut(piece.as_mut_ptr().cast(), piece.len()) };
            fill(i, piece);
        });
    // SAFETY: the tasks above initialised all `len` elements (the chunks cover them).
    unsafe { out.set_len(len) };
    out
}

#[cfg(test)]
mod tests {
    /// Every element is zeroed then filled, in pieces of the asked length, the last shorter.
    #[test]
    fn par_zeroed_fills_every_piece() {
        let v = super::par_zeroed(10, 4, |i, piece| {
            assert_eq!(piece.len(), if i == 2 { 2 } else { 4 });
            assert!(piece.iter().all(|&x| x == 0.0));
            piece[0] = i as f32 + 1.0;
        });
        assert_eq!(v, [1., 0., 0., 0., 2., 0., 0., 0., 3., 0.]);
        assert!(super::par_zeroed(0, 4, |_, _| unreachable!()).is_empty());
    }
}
