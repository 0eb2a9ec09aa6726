//! Direct (im2col-free) weight gradient with an AVX2 micro-kernel, any stride and dilation:
//! `dW[co, ci, t] = sum over output positions o of dy[co, o] * x[ci, o * stride + offset_t]`.
//!
//! Why: through im2col + GEMM ([`super::conv3d_weight_grad`]) every input value is copied
//! once per kernel tap into a matrix the GEMM then packs again, and the reduction runs along
//! the long (positions) side of that matrix. On an AVX2-only AMD EPYC Zen 2 (2026-12-17) the weight
//! gradients ran at 30-60 GFLOP/s on 2 threads against 80-120 for the direct forward, and
//! were the largest part of a training step's convolution time (`bench --no-forward
//! --conv-ops`, `docs/results/avx2_asm/`).
//!
//! How: the input is copied once into the forward's zero-padded grid ([`Padded`]), where a
//! tap is a constant shift, and the output gradient once into `dyt[co_block][row][col][16]`
//! (16 output channels side by side; zero past `co` and in the grid's padding columns). The
//! micro-kernel holds 16 output channels x 6 (input channel, tap) pairs of `dW` in 12 ymm
//! accumulators and walks a run of output positions: per position 2 loads of `dyt`, 6
//! broadcasts of inputs, 12 FMAs. The reduction is over positions, so the accumulators stay
//! in registers for a whole run, and the kernel reads no im2col matrix. With stride 1 the
//! grid's rows are contiguous, so a run is several rows at once (the padding columns add
//! zeros); with a stride a run is one output row, its inputs `stride` apart.
//!
//! Each rayon thread sums its share of the rows into its own `dW`, and the shares are added
//! at the end in a fixed order: the same bits for the same thread count.
//!
//! Decision: every CPU with AVX2, AVX-512 ones too ([`applies`]). On a 2-core Sapphire
//! Rapids (2026-12-17, `docs/results/avx512_lane_dw/`) this AVX2 kernel beat the `gemm` crate's AVX-512 im2col path on every
//! PSMNet layer with 32+ output channels, alternating `GUIDED_STEREO_ISA=avx2` and the
//! AVX-512 default over two rounds of `bench --no-forward --conv-ops`: dres0 64->32 0.27-0.29
//! s against 0.54-0.60 s, dres1 0.13 against 0.25-0.27, hourglass conv1 s2 0.038-0.040
//! against 0.056-0.064, conv2 0.064-0.066 against 0.088-0.091, deconv 0.040-0.043 against
//! 0.054-0.066 (`docs/results/avx512_lane_dw/`); the 32 -> 1 classifiers, equal there, stay on
//! im2col + GEMM.

use super::direct::{Padded, PairOffsets};
use super::Geometry;
use crate::kernels::cpu::Isa;
use rayon::prelude::*;

/// Output channels per micro-kernel tile: two 8-lane vectors.
pub(super) const CO_LANES: usize = 16;
/// (input channel, tap) pairs per micro-kernel tile: 6 broadcasts.
const K_GROUP: usize = 6;
/// Output positions per run of the micro-kernel, roughly: `dyt` for one block of 16
/// channels (64 bytes a position, ~24 KB) stays in L1 while every (channel, tap) group
/// walks it.
const RUN_POSITIONS: usize = 384;

/// Whether [`conv3d_weight_grad_direct`] handles `g` here: a CPU with AVX2 (AVX-512 ones
/// too: see the module's decision) and at least 8 output channels (one output channel fills 1
/// of a tile's 16 lanes; PSMNet's 32 -> 1 classifiers stay on im2col + GEMM).
pub(crate) fn applies(g: &Geometry) -> bool {
    Isa::current().has_avx2() && g.co >= 8
}

/// The weight gradient `[co, ci, kd, kh, kw]` of the convolution `g` for the input `x`
/// (`[n, ci, d, h, w]`) and output gradient `dy` (`[n, co, od, oh, ow]`), both contiguous:
/// the contract of [`super::conv3d_weight_grad`]. Callers check [`applies`] (the tests
/// call it directly on every CPU with AVX2).
pub(crate) fn conv3d_weight_grad_direct(g: &Geometry, x: &[f32], dy: &[f32]) -> Vec<f32> {
    assert!(
        Isa::detect().has_avx2(),
        "conv3d_weight_grad_direct: needs AVX2 + FMA"
    );
    let (taps, p) = (g.taps(), g.out_len());
    assert_eq!(x.len(), g.n * g.ci * g.in_len(), "conv3d dW: input size");
    assert_eq!(dy.len(), g.n * g.co * p, "conv3d dW: output-gradient size");
    let k = g.ci * taps;
    let groups = k.div_ceil(K_GROUP);
    let co_blocks = g.co.div_ceil(CO_LANES);
    let co_pad = co_blocks * CO_LANES;
    // Partial sums `[k padded to groups * 6][co_pad]`, one per share of the rows.
    let size = groups * K_GROUP * co_pad;
    if p == 0 || k == 0 {
        return vec![0.0; g.co * k];
    }
    let mut total = vec![0.0f32; size];
    let [od_n, oh_n, ow_n] = g.output;
    let [_, sh, sw] = g.stride;
    let x_item = g.ci * g.in_len();
    let threads = rayon::current_num_threads().max(1);
    for n in 0..g.n {
        let padded = Padded::new(g, &x[n * x_item..(n + 1) * x_item]);
        let wp = padded.dims[2];
        // Stride 1 along W: a `dyt` row is a whole grid row (padding columns zero), so the
        // rows of one depth slice are one run. Otherwise a row holds the `ow_n` outputs.
        let contiguous = sw == 1 && sh == 1;
        let row_len = if contiguous { wp } else { ow_n };
        let dyt = channel_lanes(
            &dy[n * g.co * p..(n + 1) * g.co * p],
            g.co,
            od_n * oh_n,
            ow_n,
            row_len,
        );
        let block_len = od_n * oh_n * row_len * CO_LANES;
        // The last group's spare slots read pair 0 (their sums are never read).
        let offsets = padded.pair_offsets(g.ci, groups * K_GROUP);
        let rows_per_run = (RUN_POSITIONS / row_len).clamp(1, oh_n);
        let runs_per_slice = oh_n.div_ceil(rows_per_run);
        let runs = od_n * runs_per_slice;
        let shares = threads.min(runs);
        let partials: Vec<Vec<f32>> = (0..shares)
            .into_par_iter()
            .map(|share| {
                let mut acc = vec![0.0f32; size];
                let (r0, r1) = (share * runs / shares, (share + 1) * runs / shares);
                for run in r0..r1 {
                    let (od, oh0) = (run / runs_per_slice, (run % runs_per_slice) * rows_per_run);
                    let rows = rows_per_run.min(oh_n - oh0);
                    // (first grid index, first dyt position, steps) of each call.
                    let calls: Vec<(usize, usize, usize)> = if contiguous {
                        vec![(
                            padded.origin(g.stride, [od, oh0, 0]),
                            (od * oh_n + oh0) * row_len,
                            rows * row_len,
                        )]
                    } else {
                        (oh0..oh0 + rows)
                            .map(|oh| {
                                (
                                    padded.origin(g.stride, [od, oh, 0]),
                                    (od * oh_n + oh) * row_len,
                                    ow_n,
                                )
                            })
                            .collect()
                    };
                    for cb in 0..co_blocks {
                        let block = &dyt[cb * block_len..(cb + 1) * block_len];
                        for grp in 0..groups {
                            let tile = &mut acc[grp * K_GROUP * co_pad + cb * CO_LANES..];
                            run_group(&padded.data, block, sw, &calls, &offsets, grp, tile, co_pad);
                        }
                    }
                }
                acc
            })
            .collect();
        for part in &partials {
            total.iter_mut().zip(part).for_each(|(t, v)| *t += v);
        }
    }
    // `[k][co_pad]` -> `[co][k]`.
    let mut out = vec![0.0f32; g.co * k];
    for (o, row) in out.chunks_exact_mut(k).enumerate() {
        for (kk, v) in row.iter_mut().enumerate() {
            *v = total[kk * co_pad + o];
        }
    }
    out
}

/// `src` (`[channels][rows][row_in]`) as `[channel_block][rows][row_out][16]`: 16 channels
/// side by side per element, zero past `channels` and in columns `row_in .. row_out`. The
/// layout both channel-lane kernels read: the output gradient here, the weights in
/// [`super::strided`].
pub(super) fn channel_lanes(
    src: &[f32],
    channels: usize,
    rows: usize,
    row_in: usize,
    row_out: usize,
) -> Vec<f32> {
    assert!(row_out >= row_in && src.len() == channels * rows * row_in);
    let blocks = channels.div_ceil(CO_LANES);
    let mut out = vec![0.0f32; blocks * rows * row_out * CO_LANES];
    out.par_chunks_mut(row_out * CO_LANES)
        .enumerate()
        .for_each(|(i, dst)| {
            let (cb, row) = (i / rows, i % rows);
            for j in 0..CO_LANES.min(channels - cb * CO_LANES) {
                let from = &src[((cb * CO_LANES + j) * rows + row) * row_in..][..row_in];
                for (col, &v) in from.iter().enumerate() {
                    dst[col * CO_LANES + j] = v;
                }
            }
        });
    out
}

/// Adds, for one block of 16 output channels and the 6 (channel, tap) pairs of group `grp`
/// of `offsets`, the products over every call `(grid index, dyt position, steps)` to `tile`
/// (6 rows of 16 at row stride `ld`). Grid index advances by `step` per position, `dyt` by
/// one position.
#[allow(clippy::too_many_arguments)]
fn run_group(
    grid: &[f32],
    dyt: &[f32],
    step: usize,
    calls: &[(usize, usize, usize)],
    offsets: &PairOffsets,
    grp: usize,
    tile: &mut [f32],
    ld: usize,
) {
    assert!(
        tile.len() >= (K_GROUP - 1) * ld + CO_LANES,
        "dW tile bounds"
    );
    assert!(Isa::detect().has_avx2(), "dW: needs AVX2 + FMA");
    let group: &[usize; K_GROUP] = offsets.bytes[grp * K_GROUP..][..K_GROUP]
        .try_into()
        .expect("six offsets");
    let reach = offsets.reach;
    for &(first, pos, steps) in calls {
        assert!(steps > 0, "dW: empty run");
        assert!(
            first + (steps - 1) * step + reach < grid.len()
                && (pos + steps) * CO_LANES <= dyt.len(),
            "dW: run bounds"
        );
    }
    // SAFETY: the CPU has AVX2 + FMA (asserted above); every call reads grid values
    // `first + i * step + offset / 4` for i < steps, at most `first + (steps - 1) * step +
    // reach` (`reach` is the largest offset of all groups), and `dyt[(pos .. pos + steps) *
    // 16]`, both inside their slices (asserted above); the tile's 6 rows of 16 lie inside
    // `tile`.
    #[cfg(target_arch = "x86_64")]
    unsafe {
        group_avx2(
            grid.as_ptr(),
            dyt.as_ptr(),
            step,
            calls,
            group,
            tile.as_mut_ptr(),
            ld,
        )
    }
    #[cfg(not(target_arch = "x86_64"))]
    unreachable!("the direct weight gradient needs x86-64 AVX2 ({group:?})")
}

/// The AVX2 body of [`run_group`]: loads the 12 accumulators from `tile`, runs the
/// micro-kernel over each call and stores them back.
///
/// # Safety
/// The CPU has AVX2 and FMA; the reads and writes [`run_group`] checks are in bounds.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn group_avx2(
    grid: *const f32,
    dyt: *const f32,
    step: usize,
    calls: &[(usize, usize, usize)],
    offsets: &[usize; K_GROUP],
    tile: *mut f32,
    ld: usize,
) {
    use std::arch::x86_64::*;
    let mut c = [[_mm256_setzero_ps(); 2]; K_GROUP];
    for (i, row) in c.iter_mut().enumerate() {
        row[0] = _mm256_loadu_ps(tile.add(i * ld));
        row[1] = _mm256_loadu_ps(tile.add(i * ld + 8));
    }
    let step_bytes = 4 * step;
    for &(first, pos, steps) in calls {
        // The run: per position 2 loads of 16 output-gradient lanes, 6 input broadcasts and
        // 12 FMAs, the accumulators in registers throughout (in `asm!` so that they stay
        // there: the intrinsics of the forward's step spilled one, see
        // `direct::tile_8x48_avx2`).
        // SAFETY: reads `steps` positions of 64 bytes from `dyt + pos * 16` and the grid
        // values the caller bounds; writes only registers and the pointer copies.
        std::arch::asm!(
            "2:",
            "vmovups {d0}, [{dy}]",
            "vmovups {d1}, [{dy} + 32]",
            "vbroadcastss {b0}, [{x} + {o0}]",
            "vfmadd231ps {c00}, {d0}, {b0}",
            "vfmadd231ps {c01}, {d1}, {b0}",
            "vbroadcastss {b1}, [{x} + {o1}]",
            "vfmadd231ps {c10}, {d0}, {b1}",
            "vfmadd231ps {c11}, {d1}, {b1}",
            "vbroadcastss {b0}, [{x} + {o2}]",
            "vfmadd231ps {c20}, {d0}, {b0}",
            "vfmadd231ps {c21}, {d1}, {b0}",
            "vbroadcastss {b1}, [{x} + {o3}]",
            "vfmadd231ps {c30}, {d0}, {b1}",
            "vfmadd231ps {c31}, {d1}, {b1}",
            "vbroadcastss {b0}, [{x} + {o4}]",
            "vfmadd231ps {c40}, {d0}, {b0}",
            "vfmadd231ps {c41}, {d1}, {b0}",
            "vbroadcastss {b1}, [{x} + {o5}]",
            "vfmadd231ps {c50}, {d0}, {b1}",
            "vfmadd231ps {c51}, {d1}, {b1}",
            "add {dy}, 64",
            "add {x}, {sb}",
            "dec {n}",
            "jnz 2b",
            dy = inout(reg) dyt.add(pos * CO_LANES) => _,
            x = inout(reg) grid.add(first) => _,
            n = inout(reg) steps => _,
            sb = in(reg) step_bytes,
            o0 = in(reg) offsets[0],
            o1 = in(reg) offsets[1],
            o2 = in(reg) offsets[2],
            o3 = in(reg) offsets[3],
            o4 = in(reg) offsets[4],
            o5 = in(reg) offsets[5],
            d0 = out(ymm_reg) _,
            d1 = out(ymm_reg) _,
            b0 = out(ymm_reg) _,
            b1 = out(ymm_reg) _,
            c00 = inout(ymm_reg) c[0][0],
            c01 = inout(ymm_reg) c[0][1],
            c10 = inout(ymm_reg) c[1][0],
            c11 = inout(ymm_reg) c[1][1],
            c20 = inout(ymm_reg) c[2][0],
            c21 = inout(ymm_reg) c[2][1],
            c30 = inout(ymm_reg) c[3][0],
            c31 = inout(ymm_reg) c[3][1],
            c40 = inout(ymm_reg) c[4][0],
            c41 = inout(ymm_reg) c[4][1],
            c50 = inout(ymm_reg) c[5][0],
            c51 = inout(ymm_reg) c[5][1],
            options(readonly, nostack),
        );
    }
    for (i, row) in c.iter().enumerate() {
        _mm256_storeu_ps(tile.add(i * ld), row[0]);
        _mm256_storeu_ps(tile.add(i * ld + 8), row[1]);
    }
}
