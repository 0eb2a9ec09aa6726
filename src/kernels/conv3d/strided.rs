//! Strided forward convolution with an AVX2 micro-kernel: PSMNet's stride-2 layers (the
//! hourglasses' down-sampling, the 2-D feature extractor's) and the input gradient of the
//! transposed convolutions, which is a stride-2 convolution.
//!
//! Why: the direct kernel ([`super::direct`]) reads 24 or 48 consecutive inputs per tap,
//! which a stride breaks, so these ran through im2col + GEMM at ~70 GFLOP/s on 2 threads of
//! the AVX2-only Zen 2 against ~140 for the stride-1 direct kernel (`bench --conv-ops`,
//! `docs/results/avx2_dw/`).
//!
//! How: the weight gradient's register tile ([`super::weight_grad`]) turned around. The
//! input is copied once into the zero-padded grid ([`Padded`]), the kernel into
//! `[co_block][ci * taps][16]` (16 output channels side by side). The micro-kernel holds 16
//! output channels x 6 output positions in 12 ymm accumulators and walks every (input
//! channel, tap): per step 2 loads of 16 weights, 6 broadcasts of the inputs under the 6
//! positions (each at its own grid address plus the tap's shift, so any stride and any
//! positions work), 12 FMAs. The 6 x 16 results are then written to the 16 output rows.
//!
//! Decision: AVX2-only CPUs. On a 2-core Sapphire Rapids (2026-12-17), hourglass conv1 s2
//! forward took 0.043-0.073 s here against 0.048-0.053 s on the `gemm` crate's AVX-512 im2col
//! path (four alternating `bench --no-forward --conv-ops` runs, `docs/results/avx512_lane_dw/`):
//! no gain there, so AVX-512 CPUs keep the GEMM (and, with bf16, the AMX kernel).

use super::direct::{Padded, PairOffsets};
use super::weight_grad::{channel_lanes, CO_LANES};
use super::{Geometry, SharedMut};
use crate::kernels::cpu::Isa;
use rayon::prelude::*;

/// Output positions per micro-kernel tile: 6 broadcasts, 12 accumulators with the two
/// 8-channel vectors.
const POS_TILE: usize = 6;
/// Tiles per rayon task.
const TASK_TILES: usize = 16;

/// Whether [`conv3d_forward_strided`] handles `g` here: an AVX2 CPU, a stride other than 1
/// (stride 1 takes the direct kernel), at least 8 output channels.
pub(crate) fn applies(g: &Geometry) -> bool {
    Isa::current() == Isa::Avx2 && g.stride != [1; 3] && g.co >= 8
}

/// Forward convolution (no bias), the contract of [`super::conv3d_forward`]: `x`
/// `[n, ci, d, h, w]` and `w` `[co, ci, kd, kh, kw]` contiguous, returns `[n, co, od, oh,
/// ow]`. Any stride and dilation; callers check [`applies`] (the tests call it directly on
/// every CPU with AVX2).
pub(crate) fn conv3d_forward_strided(g: &Geometry, x: &[f32], w: &[f32]) -> Vec<f32> {
    assert!(
        Isa::detect().has_avx2(),
        "conv3d_forward_strided: needs AVX2 + FMA"
    );
    let (k, p) = (g.rows(), g.out_len());
    assert_eq!(x.len(), g.n * g.ci * g.in_len(), "conv3d: input size");
    assert_eq!(w.len(), g.co * k, "conv3d: kernel size");
    let mut out = vec![0.0f32; g.n * g.co * p];
    if p == 0 || k == 0 || g.co == 0 {
        return out;
    }
    let packed = channel_lanes(w, g.co, 1, k, k);
    let co_blocks = g.co.div_ceil(CO_LANES);
    let [_, oh_n, ow_n] = g.output;
    let x_item = g.ci * g.in_len();
    let tiles = p.div_ceil(POS_TILE);
    let tasks = tiles.div_ceil(TASK_TILES);
    for n in 0..g.n {
        let padded = Padded::new(g, &x[n * x_item..(n + 1) * x_item]);
        let offsets = padded.pair_offsets(g.ci, k);
        // Grid index of output position `q`'s first input (tap shifts come on top).
        let base = |q: usize| {
            let (od, rest) = (q / (oh_n * ow_n), q % (oh_n * ow_n));
            padded.origin(g.stride, [od, rest / ow_n, rest % ow_n])
        };
        let dst = SharedMut(out[n * g.co * p..].as_mut_ptr());
        (0..tasks).into_par_iter().for_each(|task| {
            let mut tile = [0.0f32; POS_TILE * CO_LANES];
            for t in task * TASK_TILES..((task + 1) * TASK_TILES).min(tiles) {
                let q0 = t * POS_TILE;
                let valid = POS_TILE.min(p - q0);
                // The last tile repeats its last position in the spare slots.
                let bases: [usize; POS_TILE] = std::array::from_fn(|i| base(q0 + i.min(valid - 1)));
                for cb in 0..co_blocks {
                    let wb = &packed[cb * k * CO_LANES..(cb + 1) * k * CO_LANES];
                    run_tile(&padded.data, &bases, &offsets, wb, &mut tile);
                    for j in 0..CO_LANES.min(g.co - cb * CO_LANES) {
                        let o = cb * CO_LANES + j;
                        for i in 0..valid {
                            // SAFETY: output (o, q0 + i) of this batch item belongs to this
                            // task's tiles alone and lies inside `out`.
                            unsafe { *dst.get().add(o * p + q0 + i) = tile[i * CO_LANES + j] };
                        }
                    }
                }
            }
        });
    }
    out
}

/// [`tile_avx2`] after checking its reads: every `bases[i] + offset / 4` inside `grid`,
/// `offsets.bytes.len() * 16` weights in `w`.
fn run_tile(
    grid: &[f32],
    bases: &[usize; POS_TILE],
    offsets: &PairOffsets,
    w: &[f32],
    tile: &mut [f32; POS_TILE * CO_LANES],
) {
    assert!(
        bases.iter().all(|&b| b + offsets.reach < grid.len())
            && w.len() >= offsets.bytes.len() * CO_LANES,
        "strided: grid or weight bounds"
    );
    assert!(Isa::detect().has_avx2(), "strided: needs AVX2 + FMA");
    // SAFETY: the CPU has AVX2 + FMA and the kernel's reads are inside `grid` and `w`
    // (both asserted above); it writes the 96 values of `tile`.
    #[cfg(target_arch = "x86_64")]
    unsafe {
        tile_avx2(grid.as_ptr(), bases, &offsets.bytes, w.as_ptr(), tile)
    };
    #[cfg(not(target_arch = "x86_64"))]
    unreachable!("the strided kernel needs x86-64 AVX2 ({tile:?})")
}

/// `tile[i * 16 + j] = sum over kk of w[kk * 16 + j] * grid[bases[i] + offsets[kk] / 4]`: 16
/// output channels `j` at 6 positions `i`, the sum over every (input channel, tap) `kk`.
///
/// # Safety
/// The CPU has AVX2 and FMA; every `bases[i] + offsets[kk] / 4` is inside the grid `x`
/// points to, and `w` holds `offsets.len() * 16` values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn tile_avx2(
    x: *const f32,
    bases: &[usize; POS_TILE],
    offsets: &[usize],
    w: *const f32,
    tile: &mut [f32; POS_TILE * CO_LANES],
) {
    use std::arch::x86_64::*;
    let mut c = [[_mm256_setzero_ps(); 2]; POS_TILE];
    if !offsets.is_empty() {
        // Per (channel, tap): 2 loads of 16 weights, the tap's byte offset, 6 broadcasts,
        // 12 FMAs; in `asm!` so that the 12 accumulators stay in registers (see
        // `direct::tile_8x48_avx2`).
        // SAFETY: reads `offsets.len()` offsets, as many 64-byte weight rows from `w` and
        // the grid values the caller guarantees; writes only registers and pointer copies.
        std::arch::asm!(
            "2:",
            "mov {o}, [{tab}]",
            "vmovups {d0}, [{w}]",
            "vmovups {d1}, [{w} + 32]",
            "vbroadcastss {b0}, [{x0} + {o}]",
            "vfmadd231ps {c00}, {d0}, {b0}",
            "vfmadd231ps {c01}, {d1}, {b0}",
            "vbroadcastss {b1}, [{x1} + {o}]",
            "vfmadd231ps {c10}, {d0}, {b1}",
            "vfmadd231ps {c11}, {d1}, {b1}",
            "vbroadcastss {b0}, [{x2} + {o}]",
            "vfmadd231ps {c20}, {d0}, {b0}",
            "vfmadd231ps {c21}, {d1}, {b0}",
            "vbroadcastss {b1}, [{x3} + {o}]",
            "vfmadd231ps {c30}, {d0}, {b1}",
            "vfmadd231ps {c31}, {d1}, {b1}",
            "vbroadcastss {b0}, [{x4} + {o}]",
            "vfmadd231ps {c40}, {d0}, {b0}",
            "vfmadd231ps {c41}, {d1}, {b0}",
            "vbroadcastss {b1}, [{x5} + {o}]",
            "vfmadd231ps {c50}, {d0}, {b1}",
            "vfmadd231ps {c51}, {d1}, {b1}",
            "add {tab}, 8",
            "add {w}, 64",
            "dec {n}",
            "jnz 2b",
            tab = inout(reg) offsets.as_ptr() => _,
            w = inout(reg) w => _,
            n = inout(reg) offsets.len() => _,
            o = out(reg) _,
            x0 = in(reg) x.add(bases[0]),
            x1 = in(reg) x.add(bases[1]),
            x2 = in(reg) x.add(bases[2]),
            x3 = in(reg) x.add(bases[3]),
            x4 = in(reg) x.add(bases[4]),
            x5 = in(reg) x.add(bases[5]),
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
        _mm256_storeu_ps(tile.as_mut_ptr().add(i * CO_LANES), row[0]);
        _mm256_storeu_ps(tile.as_mut_ptr().add(i * CO_LANES + 8), row[1]);
    }
}
