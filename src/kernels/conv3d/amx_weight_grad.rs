//! bf16 weight gradients on AMX tiles ([`Precision::Bf16`] training):
//! `dW[co, ci, t] = sum over output positions o of dy[co, o] * x[ci, o * stride + offset_t]`.
//!
//! Why: with the forwards and input gradients on the tiles ([`super::amx`]), the fp32 weight
//! gradient ([`super::weight_grad`]) was the largest part of a bf16 training step: 32 % of
//! it under `perf` on a 2-core Sapphire Rapids (2026-12-17, `docs/results/amx_bf16/`), 7.9-8.2 s a step against
//! PyTorch's bf16 autocast 5.4-5.9 s (`docs/results/amx_bf16/`). PyTorch's autocast computes
//! these gradients in bf16 too.
//!
//! How: a tile multiply `C[16][16] += A[16][32] * B[32][16]` here has 16 input channels as
//! rows of `A` (the input), 16 output channels as columns of `B` (the output gradient) and
//! 32 output positions as the reduction. The input is a bf16 copy of the forward's stride
//! phases ([`Phases`]), one channel a row, where tap `t` reads plane position `taps[t] + o`
//! for output `o`: an `A` tile is 16 channel rows x 32 consecutive positions from
//! `taps[t] + o`, one `tileloadd` for any tap. The output gradient, the same for every tap,
//! is laid out once as second operands, positions in pairs (`[pair][16 channels][2]`, the
//! layout the tile multiply wants), 1 KiB a tile.
//!
//! A job is 32 input x 32 output channels of one tap: 4 accumulator tiles (tmm0-3) loaded from
//! the thread's fp32 sums, 2 input tiles (tmm4-5) and 2 output-gradient tiles (tmm6-7) per 32
//! positions, 4 loads and 4 tile multiplies, for a chunk of positions small enough that its
//! output gradient stays in L1 while every (input-channel block, tap) job of the chunk reads
//! it. The positions are split into one share per rayon thread, each summing into its own
//! `dW`; the shares are added at the end in a fixed order (the same bits for the same thread
//! count).
//!
//! Decisions: inputs and output gradients rounded to nearest even bf16, as the forward
//! ([`to_bf16`]); sums and the result fp32, so training keeps fp32 weight gradients for its
//! fp32 master weights and Adam state. Channels are padded with zeros to multiples of 32.

use super::amx::TileConfig;
use super::bf16::{round_run, to_bf16, Phases};
use super::Geometry;
use crate::kernels::cpu::{Isa, Precision};
use rayon::prelude::*;

/// Channels per tile side: 16 rows (or columns) of an accumulator tile.
const HALF: usize = 16;
/// Input and output channels per job: two accumulator tiles a side.
const BLOCK: usize = 32;
/// Output positions per tile multiply (the 32 bf16 of a 64-byte tile row).
const POS: usize = 32;
/// Elements (bf16) of one output-gradient tile: 16 pairs x 16 channels x 2.
const TILE: usize = 512;
/// Tile multiplies per job and chunk of positions: the chunk's output-gradient tiles for one
/// block of 32 output channels (2 x 16 KiB) stay in L1 while every job reads them.
const CHUNK: usize = 16;

/// Whether [`conv3d_weight_grad_amx`] runs the weight gradient of `g`: bf16 precision where
/// the kernels' set reaches AMX, more than one output channel (the classifiers' 32 -> 1 would
/// use 1 of 16 columns; they keep the fp32 path).
pub(crate) fn applies(g: &Geometry) -> bool {
    g.co > 1 && Precision::current() == Precision::Bf16 && Isa::current().has_amx()
}

/// The bf16 weight gradient `[co, ci, kd, kh, kw]` of the convolution `g` for the input `x`
/// (`[n, ci, d, h, w]`) and output gradient `dy` (`[n, co, od, oh, ow]`), fp32 sums of
/// products of bf16-rounded values: the contract of [`super::conv3d_weight_grad`]. Needs AMX
/// ([`Isa::detect`]); callers check [`applies`].
pub(crate) fn conv3d_weight_grad_amx(g: &Geometry, x: Input<'_>, dy: &[f32]) -> Vec<f32> {
    assert!(
        Isa::detect().has_amx(),
        "conv3d_weight_grad_amx: needs a CPU with AMX"
    );
    let (taps, p) = (g.taps(), g.out_len());
    assert_eq!(x.len(), g.n * g.ci * g.in_len(), "conv3d dW: input size");
    assert_eq!(dy.len(), g.n * g.co * p, "conv3d dW: output-gradient size");
    if p == 0 || g.ci * taps == 0 {
        return vec![0.0; g.co * g.ci * taps];
    }
    let layout = Phases::new(g);
    let (cobs, cibs) = (g.co.div_ceil(BLOCK), g.ci.div_ceil(BLOCK));
    // Output positions are flattened in the phase extents (`dims`): up to `span`.
    let [_, p1, p2] = layout.dims;
    let [od_n, oh_n, ow_n] = g.output;
    let span = ((od_n - 1) * p1 + oh_n - 1) * p2 + ow_n;
    let blocks = span.div_ceil(POS);
    let reach = layout.taps.iter().max().copied().unwrap_or(0) + blocks * POS;
    // Input rows: the plane and every tap's last tile, an odd number of 64-byte lines.
    let lines = reach.max(layout.plane()).div_ceil(POS);
    let row = POS * (lines + 1 - lines % 2);
    let job_len = BLOCK * BLOCK;
    let size = cibs * cobs * taps * job_len;
    let shares = rayon::current_num_threads().max(1).min(blocks);
    let mut partials = vec![vec![0.0f32; size]; shares];
    let x_item = g.ci * g.in_len();
    let index = output_index(g, &layout, blocks);
    for n in 0..g.n {
        let dyb = output_gradient_pairs(g, &dy[n * g.co * p..][..g.co * p], &index);
        let xa = input_rows(g, x.item(n * x_item, x_item), &layout, row);
        partials
            .par_iter_mut()
            .enumerate()
            .for_each(|(share, acc)| {
                let _tiles = TileConfig::load();
                let (b0, b1) = (share * blocks / shares, (share + 1) * blocks / shares);
                for c0 in (b0..b1).step_by(CHUNK) {
                    let count = CHUNK.min(b1 - c0);
                    for cob in 0..cobs {
                        // The two 16-channel halves of output block `cob`, from chunk start `c0`.
                        let b = &dyb[(2 * cob * blocks + c0) * TILE..];
                        for cib in 0..cibs {
                            let a = &xa[cib * BLOCK * row..];
                            for (t, &shift) in layout.taps.iter().enumerate() {
                                let job = ((cib * cobs + cob) * taps + t) * job_len;
                                let first = shift + c0 * POS;
                                let acc = &mut acc[job..][..job_len];
                                accumulate(a, row, first, b, blocks, count, acc);
                            }
                        }
                    }
                }
            });
    }
    let total = partials
        .into_iter()
        .reduce(|mut t, part| {
            t.iter_mut().zip(&part).for_each(|(t, v)| *t += v);
            t
        })
        .expect("at least one share");
    // `[cib][cob][tap][32 ci][32 co]` -> `[co][ci][tap]`.
    let mut out = vec![0.0f32; g.co * g.ci * taps];
    for (o, dst) in out.chunks_exact_mut(g.ci * taps).enumerate() {
        for (kk, v) in dst.iter_mut().enumerate() {
            let (c, t) = (kk / taps, kk % taps);
            let job = ((c / BLOCK * cobs + o / BLOCK) * taps + t) * job_len;
            *v = total[job + (c % BLOCK) * BLOCK + o % BLOCK];
        }
    }
    out
}

/// The output index of each of the `blocks * 32` flattened positions (in the phase extents
/// of `layout`), `u32::MAX` where no output is: the same for every batch item.
fn output_index(g: &Geometry, layout: &Phases, blocks: usize) -> Vec<u32> {
    let [od_n, oh_n, ow_n] = g.output;
    let [_, p1, p2] = layout.dims;
    let mut index = vec![u32::MAX; blocks * POS];
    for od in 0..od_n {
        for oh in 0..oh_n {
            let at = (od * p1 + oh) * p2;
            let first = ((od * oh_n + oh) * ow_n) as u32;
            for (ow, i) in index[at..at + ow_n].iter_mut().enumerate() {
                *i = first + ow as u32;
            }
        }
    }
    index
}

/// One batch item's output gradient `[co][output]` as second operands in bf16,
/// `[co / 16][block][16 pairs][16 channels][2]`: pair `k` of block `b` holds flattened
/// positions `32 b + 2 k` and `+ 1` (outputs by [`output_index`], zero where no output is),
/// zero past `co` (padded to a multiple of 32). Written a tile at a time (1 KiB, in L1).
fn output_gradient_pairs(g: &Geometry, dy: &[f32], index: &[u32]) -> Vec<u16> {
    let (p, blocks) = (g.out_len(), index.len() / POS);
    let halves = g.co.div_ceil(BLOCK) * 2;
    let mut out = vec![0u16; halves * blocks * TILE];
    out.par_chunks_mut(blocks * TILE)
        .enumerate()
        .for_each(|(h, half)| {
            let channels = HALF.min(g.co.saturating_sub(h * HALF));
            half.par_chunks_mut(64 * TILE)
                .enumerate()
                .for_each(|(i, tiles)| {
                    for (b, tile) in tiles.chunks_exact_mut(TILE).enumerate() {
                        let j0 = (64 * i + b) * POS;
                        for r in 0..channels {
                            let src = &dy[(h * HALF + r) * p..][..p];
                            for (j, &o) in index[j0..j0 + POS].iter().enumerate() {
                                if o != u32::MAX {
                                    tile[(j / 2 * HALF + r) * 2 + j % 2] = to_bf16(src[o as usize]);
                                }
                            }
                        }
                    }
                });
        });
    out
}

/// One batch item's input `[ci][input]` in its phase plane ([`Phases`]) as first operands
/// in bf16, `[ci][row]`: channel `c`'s plane position `q` at `c * row + q`, zero in the
/// padding, past the plane and past `ci` (padded to a multiple of 32).
fn input_rows(g: &Geometry, x: Input<'_>, layout: &Phases, row: usize) -> Vec<u16> {
    let (in_len, sw) = (g.in_len(), g.stride[2]);
    let mut out = vec![0u16; g.ci.div_ceil(BLOCK) * BLOCK * row];
    out.par_chunks_mut(row)
        .take(g.ci)
        .enumerate()
        .for_each(|(c, dst)| {
            let src = x.item(c * in_len, in_len);
            layout.for_each_run(g, |at, i, len| {
                let dst = &mut dst[at..at + len];
                match src {
                    Input::F32(v) => round_run(dst, &v[i..], sw),
                    Input::Bf16(v) if sw == 1 => dst.copy_from_slice(&v[i..i + len]),
                    Input::Bf16(v) => dst
                        .iter_mut()
                        .zip(v[i..].iter().step_by(sw))
                        .for_each(|(d, &h)| *d = h),
                }
            });
        });
    out
}

/// A convolution's input as [`conv3d_weight_grad_amx`] reads it: f32 values, rounded to
/// bf16 there, or the bits of values already rounded so ([`to_bf16`]: the bf16 copy a
/// training step keeps for the backward, `backend::bf16_saved_input`). Either gives the same
/// gradient.
#[derive(Clone, Copy)]
pub(crate) enum Input<'a> {
    F32(&'a [f32]),
    Bf16(&'a [u16]),
}

impl Input<'_> {
    fn len(self) -> usize {
        match self {
            Self::F32(v) => v.len(),
            Self::Bf16(v) => v.len(),
        }
    }

    /// Values `start .. start + len`.
    fn item(self, start: usize, len: usize) -> Self {
        match self {
            Self::F32(v) => Self::F32(&v[start..][..len]),
            Self::Bf16(v) => Self::Bf16(&v[start..][..len]),
        }
    }
}

/// Adds to one job's sums `acc` (`[32 ci][32 co]` fp32) the products of `count` tile
/// multiplies: input tiles from position `first` on in `a` (two 16-channel halves of rows
/// `row` long), 32 positions a step, and output-gradient tiles from `b` (two 16-channel
/// halves `blocks` tiles apart). The tile configuration must be loaded.
fn accumulate(
    a: &[u16],
    row: usize,
    first: usize,
    b: &[u16],
    blocks: usize,
    count: usize,
    acc: &mut [f32],
) {
    assert!(
        first + count * POS <= row && a.len() >= BLOCK * row,
        "amx dW: input bounds"
    );
    assert!(
        b.len() >= blocks * TILE + count * TILE,
        "amx dW: output-gradient bounds"
    );
    assert!(acc.len() >= BLOCK * BLOCK, "amx dW: sum bounds");
    assert!(Isa::detect().has_amx(), "amx dW: not on this CPU");
    // SAFETY: AMX is present with tile-data permission (asserted above) and the caller has
    // loaded the 16 x 64-byte configuration. The 4 accumulator loads and stores cover the
    // 32 x 32 floats of `acc`; step `s < count` reads 16 rows of 32 positions from
    // `first + 32 s` of both input halves (rows `0 .. 32` of `a`, inside their `row`
    // positions) and the output-gradient tiles at `s * 512` and `(blocks + s) * 512`
    // (inside `b`), all asserted above.
    #[cfg(target_arch = "x86_64")]
    unsafe {
        accumulate_amx(
            a.as_ptr().add(first),
            row,
            b.as_ptr(),
            blocks * TILE,
            count,
            acc.as_mut_ptr(),
        )
    }
    #[cfg(not(target_arch = "x86_64"))]
    unreachable!("the AMX kernel needs x86-64 ({blocks} {row} {first} {count} {acc:?})")
}

/// The tile body of [`accumulate`].
///
/// # Safety
/// The CPU has AMX with tile-data permission, the tile configuration is loaded, and the reads
/// and writes [`accumulate`] checks are in bounds.
#[cfg(target_arch = "x86_64")]
unsafe fn accumulate_amx(
    a: *const u16,
    row: usize,
    b: *const u16,
    b_half: usize,
    count: usize,
    acc: *mut f32,
) {
    use std::arch::asm;
    let ld = BLOCK * 4;
    asm!(
        "tileloadd tmm0, [{c0} + {ld}*1]",
        "tileloadd tmm1, [{c1} + {ld}*1]",
        "tileloadd tmm2, [{c2} + {ld}*1]",
        "tileloadd tmm3, [{c3} + {ld}*1]",
        c0 = in(reg) acc,
        c1 = in(reg) acc.add(HALF),
        c2 = in(reg) acc.add(HALF * BLOCK),
        c3 = in(reg) acc.add(HALF * BLOCK + HALF),
        ld = in(reg) ld,
        options(nostack, readonly)
    );
    for s in 0..count {
        let (a0, b0) = (a.add(s * POS), b.add(s * TILE));
        asm!(
            "tileloadd tmm4, [{a0} + {rs}*1]",
            "tileloadd tmm5, [{a1} + {rs}*1]",
            "tileloadd tmm6, [{b0} + {st}*1]",
            "tileloadd tmm7, [{b1} + {st}*1]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "tdpbf16ps tmm2, tmm5, tmm6",
            "tdpbf16ps tmm3, tmm5, tmm7",
            a0 = in(reg) a0,
            a1 = in(reg) a0.add(HALF * row),
            b0 = in(reg) b0,
            b1 = in(reg) b0.add(b_half),
            rs = in(reg) 2 * row,
            st = in(reg) 64usize,
            options(nostack, readonly)
        );
    }
    asm!(
        "tilestored [{c0} + {ld}*1], tmm0",
        "tilestored [{c1} + {ld}*1], tmm1",
        "tilestored [{c2} + {ld}*1], tmm2",
        "tilestored [{c3} + {ld}*1], tmm3",
        c0 = in(reg) acc,
        c1 = in(reg) acc.add(HALF),
        c2 = in(reg) acc.add(HALF * BLOCK),
        c3 = in(reg) acc.add(HALF * BLOCK + HALF),
        ld = in(reg) ld,
        options(nostack)
    );
}
