//! Blocked im2col + GEMM (the `gemm` crate, as burn-flex uses it): the forward of strided
//! convolutions and the weight gradients where the AVX2 channel-lane kernels do not run
//! (AVX-512 and portable CPUs, fewer than 8 output channels), the long reduction over output
//! positions split across rayon threads; also the reference the faster kernels are tested
//! against.

use rayon::prelude::*;

use super::{valid_range, Geometry, SharedMut};

/// Fills `col` (`rows x len`, row-major) with the input values under each kernel tap for the
/// output positions `start .. start + len` (linear over od, oh, ow) of one batch item `x`
/// (`[ci, d, h, w]`). Taps in the padding read 0.
pub(crate) fn im2col(g: &Geometry, x: &[f32], start: usize, len: usize, col: &mut [f32]) {
    let [_, oh_n, ow_n] = g.output;
    let [id_n, ih_n, iw_n] = g.input;
    let [sd, sh, sw] = g.stride;
    // Row segments of the block: (od, oh, ow0, ow1, offset in block).
    let mut segments = Vec::with_capacity(len / ow_n + 2);
    let (mut pos, mut j) = (start, 0);
    while pos < start + len {
        let ow0 = pos % ow_n;
        let row = pos / ow_n;
        let take = (ow_n - ow0).min(start + len - pos);
        segments.push((row / oh_n, row % oh_n, ow0, ow0 + take, j));
        pos += take;
        j += take;
    }
    let in_len = g.in_len();
    let mut r = 0;
    for ci in 0..g.ci {
        let xc = &x[ci * in_len..(ci + 1) * in_len];
        for &fd in &g.offsets[0] {
            for &fh in &g.offsets[1] {
                for &fw in &g.offsets[2] {
                    let dst = &mut col[r * len..(r + 1) * len];
                    r += 1;
                    let (lo, hi) = valid_range(fw, sw, iw_n, ow_n);
                    for &(od, oh, ow0, ow1, j0) in &segments {
                        let out = &mut dst[j0..j0 + (ow1 - ow0)];
                        let id = (od * sd) as isize + fd;
                        let ih = (oh * sh) as isize + fh;
                        if id < 0
                            || ih < 0
                            || id as usize >= id_n
                            || ih as usize >= ih_n
                            || lo >= hi
                        {
                            out.fill(0.0);
                            continue;
                        }
                        let row = (id as usize * ih_n + ih as usize) * iw_n;
                        let src = &xc[row..row + iw_n];
                        let (a, b) = (lo.clamp(ow0, ow1), hi.clamp(ow0, ow1));
                        out[..a - ow0].fill(0.0);
                        out[b - ow0..].fill(0.0);
                        if a < b {
                            let first = (a * sw) as isize + fw;
                            let first = first as usize;
                            let inner = &mut out[a - ow0..b - ow0];
                            if sw == 1 {
                                inner.copy_from_slice(&src[first..first + (b - a)]);
                            } else {
                                for (o, v) in inner.iter_mut().zip(src[first..].iter().step_by(sw))
                                {
                                    *o = *v;
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Runs `dst := [dst +] lhs * rhs` for f32 row/column strides, single-threaded (callers
/// parallelise over blocks).
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn sgemm(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    dst_rs: usize,
    accumulate: bool,
    lhs: *const f32,
    lhs_rs: usize,
    lhs_cs: usize,
    rhs: *const f32,
    rhs_rs: usize,
    rhs_cs: usize,
) {
    gemm::gemm(
        m,
        n,
        k,
        dst,
        1,
        dst_rs as isize,
        accumulate,
        lhs,
        lhs_cs as isize,
        lhs_rs as isize,
        rhs,
        rhs_cs as isize,
        rhs_rs as isize,
        1.0f32,
        1.0f32,
        false,
        false,
        false,
        gemm::Parallelism::None,
    )
}

/// Forward convolution (no bias): `x` `[n, ci, d, h, w]`, `w` `[co, ci, kd, kh, kw]`, both
/// contiguous; returns the contiguous `[n, co, od, oh, ow]` output.
pub(crate) fn conv3d_forward(g: &Geometry, x: &[f32], w: &[f32]) -> Vec<f32> {
    let (rows, p, block) = (g.rows(), g.out_len(), g.block());
    assert_eq!(x.len(), g.n * g.ci * g.in_len(), "conv3d: input size");
    assert_eq!(w.len(), g.co * rows, "conv3d: kernel size");
    let mut out = vec![0.0f32; g.n * g.co * p];
    let blocks = p.div_ceil(block);
    let dst = SharedMut(out.as_mut_ptr());
    let x_item = g.ci * g.in_len();
    (0..g.n * blocks).into_par_iter().for_each_init(
        || vec![0.0f32; rows * block],
        |col, b| {
            let (n, start) = (b / blocks, (b % blocks) * block);
            let len = block.min(p - start);
            im2col(g, &x[n * x_item..(n + 1) * x_item], start, len, col);
            // out[n, :, start..start+len] (co x len, row stride p) = w (co x rows) * col.
            // SAFETY: the block's columns of `out` belong to this task alone; all pointers
            // stay within the slices sized above.
            unsafe {
                sgemm(
                    g.co,
                    len,
                    rows,
                    dst.get().add(n * g.co * p + start),
                    p,
                    false,
                    w.as_ptr(),
                    rows,
                    1,
                    col.as_ptr(),
                    len,
                    1,
                );
            }
        },
    );
    out
}

/// Weight gradient of [`conv3d_forward`]: `dW[co, ci, k] = sum over n and output positions of
/// dy[n, co, o] * x[n, ci, o * stride + k - padding]`. `dy` is `[n, co, od, oh, ow]`,
/// contiguous. Each rayon task accumulates its own `co x rows` partial sum; they are added at
/// the end.
pub(crate) fn conv3d_weight_grad(g: &Geometry, x: &[f32], dy: &[f32]) -> Vec<f32> {
    let (rows, p, block) = (g.rows(), g.out_len(), g.block());
    assert_eq!(x.len(), g.n * g.ci * g.in_len(), "conv3d dW: input size");
    assert_eq!(dy.len(), g.n * g.co * p, "conv3d dW: output-gradient size");
    let blocks = p.div_ceil(block);
    let x_item = g.ci * g.in_len();
    let size = g.co * rows;
    (0..g.n * blocks)
        .into_par_iter()
        .fold(
            || (vec![0.0f32; size], vec![0.0f32; rows * block]),
            |(mut acc, mut col), b| {
                let (n, start) = (b / blocks, (b % blocks) * block);
                let len = block.min(p - start);
                im2col(g, &x[n * x_item..(n + 1) * x_item], start, len, &mut col);
                // acc (co x rows) += dy[n, :, start..start+len] (co x len) * col^T (len x rows).
                // SAFETY: acc, dy and col are sized for these extents above.
                unsafe {
                    sgemm(
                        g.co,
                        rows,
                        len,
                        acc.as_mut_ptr(),
                        rows,
                        true,
                        dy.as_ptr().add(n * g.co * p + start),
                        p,
                        1,
                        col.as_ptr(),
                        1,
                        len,
                    );
                }
                (acc, col)
            },
        )
        .map(|(acc, _)| acc)
        .reduce(
            || vec![0.0f32; size],
            |mut a, b| {
                a.iter_mut().zip(&b).for_each(|(x, y)| *x += y);
                a
            },
        )
}
