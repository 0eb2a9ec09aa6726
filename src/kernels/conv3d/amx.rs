//! bf16 stride-1 convolutions on AMX tiles ([`Precision::Bf16`]): PSMNet's full-resolution
//! 3-D convolutions and its stride-1 2-D ones, forward.
//!
//! Why: an AMX tile multiply (`tdpbf16ps`) does 16 x 16 x 32 multiply-adds in one instruction,
//! 16 times the work of an AVX-512 FMA per cycle; PyTorch's bf16 autocast runs PSMNet on them
//! through oneDNN (issue 14).
//!
//! How: the grid of the direct kernel ([`Padded`]: zero-padded, each tap a constant shift of
//! the flattened position) in bf16 with the input channels in pairs, `[pair][position][2]`,
//! which is the layout the tile multiply wants for its second operand: 16 rows of channel
//! pairs x 16 consecutive positions, one `tileloadd` with the pair plane as row stride. The
//! weights are packed as the first operand, 16 output channels x 32 input channels per tap.
//! A block of 32 output channels x 32 positions is 4 accumulator tiles (tmm0-3) fed by 2
//! weight tiles (tmm4-5) and 2 input tiles (tmm6-7): per (tap, 32 input channels) 4 loads and
//! 4 tile multiplies. Sums are fp32 in the tiles; the output is fp32 and goes through the same
//! write-out (padding columns dropped, [`Epilogue`] applied) as the direct kernel's.
//!
//! Decisions: inputs and weights are rounded to nearest even bf16 (as PyTorch's autocast
//! does), the output stays fp32 (autocast rounds it to bf16 too; keeping it fp32 costs nothing
//! here and loses less). Channels are padded with zeros to a multiple of 32 and output
//! channels to a multiple of 32 (PSMNet's are multiples of 32). The pair plane's stride is an
//! odd number of cache lines, so the 16 rows of an input tile fall in 16 different L1 sets.
//!
//! Tile state is per thread: each task loads the tile configuration (`ldtilecfg`) before its
//! first tile instruction and releases it (`tilerelease`) after its last. The process's
//! permission to use tile data is asked for once, in [`Isa::detect`].

use super::direct::Padded;
use super::{Epilogue, Geometry, SharedMut};
use crate::kernels::cpu::{Isa, Precision};
use rayon::prelude::*;

/// Input channels per tile (16 pairs of bf16 in a 64-byte row).
const K_TILE: usize = 32;
/// Output channels per block: two accumulator tiles of 16 rows.
const CO_BLOCK: usize = 32;
/// Positions per block: two accumulator tiles of 16 columns.
const POS_BLOCK: usize = 32;
/// Positions per rayon task, roughly: a few rows of the padded grid.
const TASK_POSITIONS: usize = 512;

/// Whether [`conv3d_forward_amx`] runs `g`: bf16 precision ([`Precision::current`]) where the
/// kernels' set reaches AMX, stride 1, more than one output channel (the classifiers keep the
/// single-channel stencil).
pub(crate) fn applies(g: &Geometry) -> bool {
    g.stride == [1; 3]
        && g.co > 1
        && Precision::current() == Precision::Bf16
        && Isa::current() >= Isa::Amx
}

/// `v` rounded to the nearest bf16, ties to even (NaN stays NaN).
pub(crate) fn to_bf16(v: f32) -> u16 {
    let b = v.to_bits();
    if v.is_nan() {
        return ((b >> 16) | 0x40) as u16;
    }
    ((b + 0x7FFF + ((b >> 16) & 1)) >> 16) as u16
}

/// The bf16 value `h` as f32 (exact).
#[cfg(test)]
pub(crate) fn from_bf16(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// One batch item's padded grid in bf16 channel pairs: `data[pair * pstride + position]` holds
/// channels `2 * pair` (low half) and `2 * pair + 1` (high half), zero past `ci`.
struct PairGrid {
    data: Vec<u32>,
    /// Elements (pairs) between two pair planes: an odd number of 16-element cache lines.
    pstride: usize,
    /// Padded extents (d, h, w), as [`Padded::dims`].
    dims: [usize; 3],
    /// Flattened shift of each tap, as [`Padded::shifts`].
    shifts: Vec<usize>,
}

impl PairGrid {
    fn new(g: &Geometry, x: &[f32]) -> Self {
        let padded = Padded::new(g, x);
        let plane: usize = padded.dims.iter().product();
        let lines = plane.div_ceil(16);
        let pstride = 16 * (lines + 1 - lines % 2);
        let pairs = g.ci.div_ceil(K_TILE) * (K_TILE / 2);
        let reach = padded.shifts.iter().max().copied().unwrap_or(0) + POS_BLOCK;
        let mut data = vec![0u32; pairs * pstride + reach];
        data[..pairs * pstride]
            .par_chunks_mut(pstride)
            .enumerate()
            .for_each(|(pair, dst)| {
                let channel = |c: usize| (c < g.ci).then(|| &padded.data[c * plane..][..plane]);
                match (channel(2 * pair), channel(2 * pair + 1)) {
                    (Some(lo), Some(hi)) => {
                        for ((d, &l), &h) in dst.iter_mut().zip(lo).zip(hi) {
                            *d = to_bf16(l) as u32 | (to_bf16(h) as u32) << 16;
                        }
                    }
                    (Some(lo), None) => {
                        for (d, &l) in dst.iter_mut().zip(lo) {
                            *d = to_bf16(l) as u32;
                        }
                    }
                    _ => {}
                }
            });
        Self {
            data,
            pstride,
            dims: padded.dims,
            shifts: padded.shifts,
        }
    }
}

/// The kernel `[co, ci, taps]` as tile-multiply first operands in bf16:
/// `[co / 32][tap][ci / 32][32 output channels][32 input channels]` (zeros past `co`, `ci`),
/// so that a step's two weight tiles are 2 x 1 KiB one after the other.
fn pack_weights(g: &Geometry, w: &[f32]) -> Vec<u16> {
    let (taps, kbs) = (g.taps(), g.ci.div_ceil(K_TILE));
    let mut out = vec![0u16; g.co.div_ceil(CO_BLOCK) * taps * kbs * CO_BLOCK * K_TILE];
    for o in 0..g.co {
        for c in 0..g.ci {
            for t in 0..taps {
                let step = (o / CO_BLOCK * taps + t) * kbs + c / K_TILE;
                out[(step * CO_BLOCK + o % CO_BLOCK) * K_TILE + c % K_TILE] =
                    to_bf16(w[(o * g.ci + c) * taps + t]);
            }
        }
    }
    out
}

/// bf16 forward stride-1 convolution (no bias), same contract as
/// [`super::conv3d_forward_direct`]: `x` `[n, ci, d, h, w]`, `w` `[co, ci, kd, kh, kw]`,
/// returns the fp32 `[n, co, od, oh, ow]` output with `epi` applied as it is written.
/// Needs AMX ([`Isa::detect`]); callers check [`applies`].
pub(crate) fn conv3d_forward_amx(
    g: &Geometry,
    x: &[f32],
    w: &[f32],
    epi: Option<&Epilogue<'_>>,
) -> Vec<f32> {
    assert!(
        g.stride == [1; 3] && Isa::detect() >= Isa::Amx,
        "conv3d_forward_amx: stride 1 on a CPU with AMX"
    );
    assert_eq!(x.len(), g.n * g.ci * g.in_len(), "conv3d: input size");
    assert_eq!(w.len(), g.co * g.rows(), "conv3d: kernel size");
    let [od_n, oh_n, ow_n] = g.output;
    let p = g.out_len();
    let total = g.n * g.co * p;
    if total == 0 {
        return Vec::new();
    }
    let mut out = vec![0.0f32; total];
    let packed = pack_weights(g, w);
    let (taps, kbs) = (g.taps(), g.ci.div_ceil(K_TILE));
    let step_len = CO_BLOCK * K_TILE;
    let co_blocks = g.co.div_ceil(CO_BLOCK);
    let x_item = g.ci * g.in_len();
    let dst = SharedMut(out.as_mut_ptr());
    for n in 0..g.n {
        let grid = PairGrid::new(g, &x[n * x_item..(n + 1) * x_item]);
        let [_, hp, wp] = grid.dims;
        let rows_per_task = (TASK_POSITIONS / wp).clamp(1, oh_n);
        let groups = oh_n.div_ceil(rows_per_task);
        let tile_len = (rows_per_task * wp).div_ceil(POS_BLOCK) * POS_BLOCK;
        (0..od_n * groups).into_par_iter().for_each_init(
            || vec![0.0f32; CO_BLOCK * tile_len],
            |tile, task| {
                let (od, group) = (task / groups, task % groups);
                let oh0 = group * rows_per_task;
                let rows = rows_per_task.min(oh_n - oh0);
                let start = (od * hp + oh0) * wp;
                let blocks = (rows * wp).div_ceil(POS_BLOCK);
                let _tiles = TileConfig::load();
                for cb in 0..co_blocks {
                    let wb = &packed[cb * taps * kbs * step_len..][..taps * kbs * step_len];
                    for b in 0..blocks {
                        run_block(&grid, kbs, start + b * POS_BLOCK, wb, tile, tile_len, b);
                    }
                    for j in 0..CO_BLOCK.min(g.co - cb * CO_BLOCK) {
                        let o = cb * CO_BLOCK + j;
                        for r in 0..rows {
                            let src = &mut tile[j * tile_len + r * wp..][..ow_n];
                            let at = (n * g.co + o) * p + (od * oh_n + oh0 + r) * ow_n;
                            if let Some(e) = epi {
                                e.apply_row(o, at, src);
                            }
                            // SAFETY: output row (n, o, od, oh0 + r) belongs to this task
                            // alone and lies inside `out`.
                            unsafe {
                                std::ptr::copy_nonoverlapping(
                                    src.as_ptr(),
                                    dst.get().add(at),
                                    ow_n,
                                );
                            }
                        }
                    }
                }
            },
        );
    }
    out
}

/// This thread's tile configuration, loaded on creation, released on drop: 8 tiles of 16 rows
/// x 64 bytes (palette 1).
struct TileConfig;

impl TileConfig {
    fn load() -> Self {
        assert!(Isa::detect() >= Isa::Amx, "AMX tiles: not on this CPU");
        let mut cfg = [0u8; 64];
        cfg[0] = 1;
        for t in 0..8 {
            cfg[16 + 2 * t] = 64;
            cfg[48 + t] = 16;
        }
        // SAFETY: the CPU has AMX and the process may use tile data (asserted above:
        // `Isa::Amx` is only detected after the permission was granted); `ldtilecfg` reads
        // the 64 bytes of `cfg`, a valid palette-1 configuration.
        #[cfg(target_arch = "x86_64")]
        unsafe {
            std::arch::asm!("ldtilecfg [{0}]", in(reg) cfg.as_ptr(), options(nostack));
        }
        Self
    }
}

impl Drop for TileConfig {
    fn drop(&mut self) {
        // SAFETY: AMX is present (checked when the configuration was loaded); `tilerelease`
        // only returns the tiles to their initial state.
        #[cfg(target_arch = "x86_64")]
        unsafe {
            std::arch::asm!("tilerelease", options(nostack, nomem));
        }
    }
}

/// Output channels `32 * cb ..` (weights `wb`, `[tap][kb][32][32]`) of the 32 grid positions
/// from `first` into columns `32 * b ..` of `tile` (32 rows of `tile_len`), over every tap and
/// all `kbs` blocks of 32 input channels. The tile configuration must be loaded.
fn run_block(
    grid: &PairGrid,
    kbs: usize,
    first: usize,
    wb: &[u16],
    tile: &mut [f32],
    tile_len: usize,
    b: usize,
) {
    let taps = grid.shifts.len();
    let pairs = kbs * K_TILE / 2;
    let reach = (pairs - 1) * grid.pstride + first + POS_BLOCK - 1;
    assert!(
        grid.shifts.iter().all(|&s| s + reach < grid.data.len()),
        "amx: grid bounds"
    );
    assert!(
        wb.len() >= taps * kbs * CO_BLOCK * K_TILE,
        "amx: weight bounds"
    );
    assert!(
        tile.len() >= (CO_BLOCK - 1) * tile_len + (b + 1) * POS_BLOCK,
        "amx: tile bounds"
    );
    assert!(Isa::detect() >= Isa::Amx, "amx: not on this CPU");
    // SAFETY: AMX is present with tile-data permission (asserted above) and the caller has
    // loaded the 16 x 64-byte configuration. Every input tile reads 16 rows of 64 bytes at
    // `first + shift (+ 16) + row * pstride (+ kb * 16 * pstride)`, at most
    // `shift + reach` < `data.len()` (asserted above); every weight tile 1 KiB inside `wb`
    // (asserted above); the 4 stores write rows `0 .. 32` x columns `32 b .. 32 b + 32` of
    // `tile` (asserted above).
    #[cfg(target_arch = "x86_64")]
    unsafe {
        block_amx(
            grid,
            kbs,
            first,
            wb.as_ptr(),
            tile[b * POS_BLOCK..].as_mut_ptr(),
            tile_len,
        )
    };
    #[cfg(not(target_arch = "x86_64"))]
    unreachable!("the AMX kernel needs x86-64 ({kbs}, {first}, {tile_len}, {b}, {wb:?})")
}

/// The tile body of [`run_block`].
///
/// # Safety
/// The CPU has AMX with tile-data permission, the tile configuration is loaded, and the reads
/// and writes [`run_block`] checks are in bounds.
#[cfg(target_arch = "x86_64")]
unsafe fn block_amx(
    grid: &PairGrid,
    kbs: usize,
    first: usize,
    wb: *const u16,
    out: *mut f32,
    tile_len: usize,
) {
    use std::arch::asm;
    let (x, row_bytes) = (grid.data.as_ptr().add(first), grid.pstride * 4);
    let kb_pairs = grid.pstride * (K_TILE / 2);
    asm!(
        "tilezero tmm0",
        "tilezero tmm1",
        "tilezero tmm2",
        "tilezero tmm3",
        options(nostack, nomem)
    );
    let mut a = wb;
    for &shift in &grid.shifts {
        for kb in 0..kbs {
            let xb = x.add(shift + kb * kb_pairs);
            asm!(
                "tileloadd tmm4, [{a0} + {w}*1]",
                "tileloadd tmm5, [{a1} + {w}*1]",
                "tileloadd tmm6, [{b0} + {s}*1]",
                "tileloadd tmm7, [{b1} + {s}*1]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                a0 = in(reg) a,
                a1 = in(reg) a.add(16 * K_TILE),
                b0 = in(reg) xb,
                b1 = in(reg) xb.add(16),
                w = in(reg) 2 * K_TILE,
                s = in(reg) row_bytes,
                options(nostack, readonly)
            );
            a = a.add(CO_BLOCK * K_TILE);
        }
    }
    asm!(
        "tilestored [{c0} + {ld}*1], tmm0",
        "tilestored [{c1} + {ld}*1], tmm1",
        "tilestored [{c2} + {ld}*1], tmm2",
        "tilestored [{c3} + {ld}*1], tmm3",
        c0 = in(reg) out,
        c1 = in(reg) out.add(16),
        c2 = in(reg) out.add(16 * tile_len),
        c3 = in(reg) out.add(16 * tile_len + 16),
        ld = in(reg) tile_len * 4,
        options(nostack)
    );
}
