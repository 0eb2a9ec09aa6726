//! bf16 convolutions on AMX tiles ([`Precision::Bf16`]), forward: PSMNet's 3-D and 2-D
//! convolutions, stride 1, strided and transposed (every one but the single-channel
//! classifiers); with training, the input gradients too (they are such convolutions). The
//! bf16 rounding and the stride-phase pair layout ([`PairGrid`]) are [`super::bf16`]'s,
//! shared with the weight gradient ([`super::amx_weight_grad`]) and the AVX512-BF16 kernel
//! ([`super::avx512_bf16`]).
//!
//! Why: an AMX tile multiply (`tdpbf16ps`) does 16 x 16 x 32 multiply-adds in one instruction,
//! 16 times the work of an AVX-512 FMA per cycle; PyTorch's bf16 autocast runs PSMNet on them
//! through oneDNN (issue 14).
//!
//! How: as in the direct kernel ([`super::direct`]), the input is copied once into a
//! zero-padded grid where each tap is a constant shift of the flattened position; here in
//! bf16, with the input channels in pairs, `[pair][position][2]`, the layout the tile
//! multiply wants for its second operand (16 rows of channel pairs x 16 consecutive
//! positions: one `tileloadd` with the pair plane as row stride), and split into stride
//! phases so that strided convolutions read consecutive positions too ([`PairGrid`]). The
//! weights are packed as the first operand, 16 output channels x 32 input channels per tap.
//! A block of 32 output channels x 32 positions is 4 accumulator tiles (tmm0-3) fed by 2
//! weight tiles (tmm4-5) and 2 input tiles (tmm6-7): per (tap, 32 input channels) 4 loads and
//! 4 tile multiplies. Sums are fp32 in the tiles; the output is fp32 and goes through the same
//! write-out (padding columns dropped, [`Epilogue`] applied) as the direct kernel's.
//!
//! Decisions: inputs and weights are rounded to nearest even bf16 (as PyTorch's autocast
//! does), the output stays fp32 (autocast rounds it to bf16 too; keeping it fp32 costs nothing
//! here and loses less). Input channels are padded with zeros to a multiple of 32 and output
//! channels to a multiple of 32 (PSMNet's are, but for the first 3-channel convolution). The
//! pair plane's stride is an odd number of cache lines, so the 16 rows of an input tile fall
//! in 16 different L1 sets.
//!
//! The task loops (rows into rayon tasks, the write-out) are the direct kernel's
//! ([`super::direct::forward_tasks`], [`super::direct::transposed_tasks`]). Tile state is per
//! thread: each job (one tile of 32 output channels over a task's run of positions) loads the
//! tile configuration (`ldtilecfg`) before its first tile instruction and releases it
//! (`tilerelease`) after its last. The process's
//! permission to use tile data is asked for once, in [`Isa::detect`].

use super::bf16::{forward_on_pairs, to_bf16, transposed_on_pairs, PairGrid, PairTiles};
use super::direct::{TileJob, TransposeGeometry};
use super::{Epilogue, Geometry};
use crate::kernels::cpu::{Isa, Precision};

/// Input channels per tile (16 pairs of bf16 in a 64-byte row).
const K_TILE: usize = 32;
/// Output channels per block: two accumulator tiles of 16 rows.
const CO_BLOCK: usize = 32;
/// Positions per block: two accumulator tiles of 16 columns.
const POS_BLOCK: usize = 32;
/// The grid and tiles the kernel reads: pair planes for a multiple of 32 input channels.
const TILES: PairTiles = PairTiles {
    channels: K_TILE,
    co_block: CO_BLOCK,
    pos_block: POS_BLOCK,
};

/// Whether [`conv3d_forward_amx`] runs `g`: bf16 precision ([`Precision::current`]) where the
/// kernels' set reaches AMX, more than one output channel (the classifiers keep the
/// single-channel stencil) and more than 3 input channels. Decision: with one input channel
/// (the classifiers' input gradient) 31 of a tile's 32 channel rows are zeros and the fp32
/// direct kernel measured 3x faster (0.006-0.008 s against 0.021-0.024 s, `bench --no-forward
/// --conv-ops --precision bf16`, Sapphire Rapids, `docs/results/amx_dw/`); with 3 (the feature stage's first convolution)
/// both gave the same eval time (0.74 / 0.73 s), so it stays fp32.
pub(crate) fn applies(g: &Geometry) -> bool {
    g.co > 1 && g.ci > 3 && Precision::current() == Precision::Bf16 && Isa::current().has_amx()
}

/// The kernel `[co, ci, taps]` as tile-multiply first operands in bf16 ([`pack`]).
fn pack_weights(g: &Geometry, w: &[f32]) -> Vec<u16> {
    let taps = g.taps();
    pack(g.co, g.ci, taps, |o, c, t| w[(o * g.ci + c) * taps + t])
}

/// `weight(o, c, t)` (output channel, input channel, tap) in bf16 as tile-multiply first
/// operands, `[co / 32][tap][ci / 32][32 output channels][32 input channels]` (zeros past
/// `co`, `ci`), so that a step's two weight tiles are 2 x 1 KiB one after the other.
fn pack(
    co: usize,
    ci: usize,
    taps: usize,
    weight: impl Fn(usize, usize, usize) -> f32,
) -> Vec<u16> {
    let kbs = ci.div_ceil(K_TILE);
    let mut out = vec![0u16; co.div_ceil(CO_BLOCK) * taps * kbs * CO_BLOCK * K_TILE];
    for o in 0..co {
        for c in 0..ci {
            for t in 0..taps {
                let step = (o / CO_BLOCK * taps + t) * kbs + c / K_TILE;
                out[(step * CO_BLOCK + o % CO_BLOCK) * K_TILE + c % K_TILE] =
                    to_bf16(weight(o, c, t));
            }
        }
    }
    out
}

/// bf16 forward convolution (no bias, any stride and dilation), same contract as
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
        Isa::detect().has_amx(),
        "conv3d_forward_amx: needs a CPU with AMX"
    );
    let packed = pack_weights(g, w);
    let (taps, kbs) = (g.taps(), g.ci.div_ceil(K_TILE));
    let len = taps * kbs * CO_BLOCK * K_TILE;
    let run = |grid: &PairGrid, taps: &[usize], job: TileJob<'_>| {
        run_job(grid, taps, kbs, &packed[job.cb * len..][..len], job);
    };
    forward_on_pairs(g, x, w, TILES, run, epi)
}

/// Whether [`conv_transpose3d_amx`] runs the transposed convolutions: bf16 precision where the
/// kernels' set reaches AMX (the geometry is the direct kernel's, [`TransposeGeometry`]).
pub(crate) fn applies_transposed() -> bool {
    Precision::current() == Precision::Bf16 && Isa::current().has_amx()
}

/// bf16 transposed convolution, same contract and phase decomposition as
/// [`super::direct::conv_transpose3d_direct`]: each output phase a stride-1 convolution of
/// the input with its sub-kernel, all read from one bf16 pair grid, the W phases interleaved
/// as the rows are written. Needs AMX; callers check [`applies_transposed`].
pub(crate) fn conv_transpose3d_amx(
    t: &TransposeGeometry,
    x: &[f32],
    w: &[f32],
    epi: Option<&Epilogue<'_>>,
) -> Vec<f32> {
    assert!(
        Isa::detect().has_amx(),
        "conv_transpose3d_amx: needs a CPU with AMX"
    );
    t.check_sizes(x, w);
    let kbs = t.ci.div_ceil(K_TILE);
    // Per phase: its taps and packed weights.
    let phases = t.packed_phases(w, |co, ci, taps, weight| pack(co, ci, taps, weight));
    let run = |grid: &PairGrid, taps: &[usize], packed: &[u16], job: TileJob<'_>| {
        let len = taps.len() * kbs * CO_BLOCK * K_TILE;
        run_job(grid, taps, kbs, &packed[job.cb * len..][..len], job);
    };
    transposed_on_pairs(t, x, &phases, TILES, run, epi)
}

/// One [`TileJob`] on the tiles: the configuration loaded, then every 32-position block of
/// the job's run ([`run_block`]) over the `taps` (grid offsets) with the packed weights `wb`.
fn run_job(grid: &PairGrid, taps: &[usize], kbs: usize, wb: &[u16], job: TileJob<'_>) {
    let _tiles = TileConfig::load();
    for b in 0..job.positions.div_ceil(POS_BLOCK) {
        let first = job.start + b * POS_BLOCK;
        run_block(grid, taps, kbs, first, wb, job.tile, job.tile_len, b);
    }
}

/// This thread's tile configuration, loaded on creation, released on drop: 8 tiles of 16 rows
/// x 64 bytes (palette 1).
pub(super) struct TileConfig;

impl TileConfig {
    pub(super) fn load() -> Self {
        assert!(Isa::detect().has_amx(), "AMX tiles: not on this CPU");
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
/// from `first` into columns `32 * b ..` of `tile` (32 rows of `tile_len`), over the `taps`
/// (grid offsets) and all `kbs` blocks of 32 input channels. The tile configuration must be
/// loaded.
#[allow(clippy::too_many_arguments)]
fn run_block(
    grid: &PairGrid,
    taps: &[usize],
    kbs: usize,
    first: usize,
    wb: &[u16],
    tile: &mut [f32],
    tile_len: usize,
    b: usize,
) {
    let pairs = kbs * K_TILE / 2;
    let reach = (pairs - 1) * grid.pstride + first + POS_BLOCK - 1;
    assert!(
        taps.iter().all(|&s| s + reach < grid.data.len()),
        "amx: grid bounds"
    );
    assert!(
        wb.len() >= taps.len() * kbs * CO_BLOCK * K_TILE,
        "amx: weight bounds"
    );
    assert!(
        tile.len() >= (CO_BLOCK - 1) * tile_len + (b + 1) * POS_BLOCK,
        "amx: tile bounds"
    );
    assert!(Isa::detect().has_amx(), "amx: not on this CPU");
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
            taps,
            kbs,
            first,
            wb.as_ptr(),
            tile[b * POS_BLOCK..].as_mut_ptr(),
            tile_len,
        )
    };
    #[cfg(not(target_arch = "x86_64"))]
    unreachable!("the AMX kernel needs x86-64 ({taps:?} {kbs} {first} {tile_len} {b} {wb:?})")
}

/// The tile body of [`run_block`].
///
/// # Safety
/// The CPU has AMX with tile-data permission, the tile configuration is loaded, and the reads
/// and writes [`run_block`] checks are in bounds.
#[cfg(target_arch = "x86_64")]
unsafe fn block_amx(
    grid: &PairGrid,
    taps: &[usize],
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
    for &shift in taps {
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
