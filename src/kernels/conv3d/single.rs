//! The single-output-channel stride-1 stencil (PSMNet's classifiers, 32 -> 1), portable
//! and AVX2 + FMA.

use rayon::prelude::*;

use super::{valid_range, Geometry};

/// Forward convolution with one output channel and stride 1 (PSMNet's classifiers, 32 -> 1),
/// as a direct stencil: each output row accumulates `ci x taps` shifted input rows. Through
/// im2col a one-row GEMM reads every im2col value for a single multiply-add (memory-bound,
/// ~10 GFLOP/s measured); here the output row stays in L1. Same contract as
/// [`conv3d_forward`]; callers check `g.co == 1` and `g.stride == [1; 3]`.
pub(crate) fn conv3d_forward_single(g: &Geometry, x: &[f32], w: &[f32]) -> Vec<f32> {
    assert!(
        g.co == 1 && g.stride == [1; 3],
        "conv3d_forward_single: co 1, stride 1"
    );
    assert_eq!(x.len(), g.n * g.ci * g.in_len(), "conv3d: input size");
    assert_eq!(w.len(), g.rows(), "conv3d: kernel size");
    let ow_n = g.output[2];
    let mut out = vec![0.0f32; g.n * g.out_len()];
    if ow_n == 0 {
        return out;
    }
    out.par_chunks_mut(ow_n)
        .enumerate()
        .for_each(|(row, dst)| single_row_dispatch(g, x, w, row, dst));
    out
}

/// Runs [`single_row`] with AVX2 + FMA code when the CPU has them (same results up to
/// rounding of the fused multiply-add).
pub(crate) fn single_row_dispatch(g: &Geometry, x: &[f32], w: &[f32], row: usize, dst: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if crate::kernels::cpu::Isa::current().has_avx2() {
        // SAFETY: the CPU supports AVX2 and FMA (`Isa::Avx2`, checked just above); the function only
        // enables them for code generated from the same safe Rust.
        unsafe { single_row_avx2(g, x, w, row, dst) };
        return;
    }
    single_row(g, x, w, row, dst);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn single_row_avx2(
    g: &Geometry,
    x: &[f32],
    w: &[f32],
    row: usize,
    dst: &mut [f32],
) {
    single_row(g, x, w, row, dst);
}

/// Output row `row` (linear over n, od, oh) of [`conv3d_forward_single`].
#[inline(always)]
pub(crate) fn single_row(g: &Geometry, x: &[f32], w: &[f32], row: usize, dst: &mut [f32]) {
    let [od_n, oh_n, ow_n] = g.output;
    let [id_n, ih_n, iw_n] = g.input;
    let in_len = g.in_len();
    let (nth, ntw) = (g.offsets[1].len(), g.offsets[2].len());
    let taps = g.taps();
    let n = row / (od_n * oh_n);
    let (od, oh) = ((row / oh_n) % od_n, row % oh_n);
    let xn = &x[n * g.ci * in_len..(n + 1) * g.ci * in_len];
    for ci in 0..g.ci {
        let xc = &xn[ci * in_len..(ci + 1) * in_len];
        let wc = &w[ci * taps..(ci + 1) * taps];
        for (a, &fd) in g.offsets[0].iter().enumerate() {
            let id = od as isize + fd;
            if id < 0 || id as usize >= id_n {
                continue;
            }
            for (b, &fh) in g.offsets[1].iter().enumerate() {
                let ih = oh as isize + fh;
                if ih < 0 || ih as usize >= ih_n {
                    continue;
                }
                let src = &xc[(id as usize * ih_n + ih as usize) * iw_n..][..iw_n];
                for (c, &fw) in g.offsets[2].iter().enumerate() {
                    let (lo, hi) = valid_range(fw, 1, iw_n, ow_n);
                    if lo >= hi {
                        continue;
                    }
                    let wt = wc[(a * nth + b) * ntw + c];
                    let first = (lo as isize + fw) as usize;
                    for (o, v) in dst[lo..hi].iter_mut().zip(&src[first..first + (hi - lo)]) {
                        *o += wt * v;
                    }
                }
            }
        }
    }
}
