//! bf16 convolutions with AVX512-BF16 dot products ([`Precision::Bf16`] on CPUs without
//! AMX: AMD Zen 4 and 5, Intel Cooper Lake), forward, strided and transposed, and so the
//! input gradients of training: the same convolutions the AMX kernel ([`super::amx`]) runs.
//!
//! Why: `vdpbf16ps` multiplies 16 lanes of two bf16 each and adds both products to the lane's
//! fp32 sum: twice the multiply-adds of an fp32 FMA per instruction, from half the bytes. That
//! pays where it issues at the FMA's rate: on a Zen 4 EPYC a 256x512 eval took 0.59-0.62 of
//! the fp32 one (`docs/results/zen4_bf16/`); on Sapphire Rapids it issues at a quarter of it
//! and these kernels are slower than fp32 ([`applies`], `Precision::auto`).
//!
//! How: the input is the AMX kernel's bf16 pair grid ([`PairGrid`], `[pair][position]`, two
//! consecutive input channels in each 32-bit lane, split into stride phases), so a vector load
//! at a tap's shift is 16 consecutive positions of one channel pair. The micro-kernel is the
//! fp32 direct kernel's 8 output channels x 48 positions ([`super::direct`]): per (pair, tap)
//! 3 loads, 8 broadcast weight pairs and 24 dot products, the 24 accumulators in registers
//! for a chunk of 8 pairs (16 channels: the same bytes per chunk as the fp32 kernel's 8
//! channels, which keeps a tile's inputs in L1 for the next tile), added to the tile between
//! chunks. Weights are packed as pairs too, `[co / 8][pair][tap][8]`.
//!
//! Decisions, as on AMX: inputs and weights rounded to nearest even bf16, sums and output
//! fp32, the [`Epilogue`] applied as rows are written (the same drivers as the AMX kernel,
//! [`forward_on_pairs`], [`transposed_on_pairs`]). Weight gradients stay fp32 on this set (the
//! channel-lane kernel, [`super::weight_grad`]), so a bf16 training step here is bf16
//! forward and input gradients with fp32 weight gradients.

use super::bf16::{forward_on_pairs, to_bf16, transposed_on_pairs, PairGrid, PairTiles};
use super::direct::{TileJob, TransposeGeometry};
use super::{Epilogue, Geometry};
use crate::kernels::cpu::{Isa, Precision};

/// Output channels per micro-kernel tile (broadcast weight pairs).
const CO_BLOCK: usize = 8;
/// Consecutive positions per micro-kernel tile (three 16-lane vectors).
const POS_BLOCK: usize = 48;
/// Channel pairs per pass over a task's tiles (see the module doc).
const PAIR_CHUNK: usize = 8;
/// The grid and tiles the kernel reads: pair planes for every input channel pair.
const TILES: PairTiles = PairTiles {
    channels: 2,
    co_block: CO_BLOCK,
    pos_block: POS_BLOCK,
};

/// Whether [`conv3d_forward_avx512_bf16`] runs `g`: bf16 precision where the kernels' set is
/// AVX512-BF16 without AMX, and more than one output channel (the classifiers keep the
/// single-channel stencil). Decision: on AMX CPUs the convolutions the tile kernel leaves
/// (fewer than 4 input channels, [`super::amx::applies`]) stay fp32, not here: on the
/// Sapphire Rapids this was measured on, a `vdpbf16ps` has a quarter of an FMA's throughput
/// (`docs/results/avx512_bf16/throughput.txt`), so these kernels were slower than fp32 per
/// layer (dres1 32->32 forward 0.145 s against 0.090, `GUIDED_STEREO_ISA=avx512bf16 bench
/// --no-forward --conv-ops`, `docs/results/avx512_bf16/conv_ops_avx512bf16_*.txt`).
pub(crate) fn applies(g: &Geometry) -> bool {
    g.co > 1 && applies_transposed()
}

/// Whether [`conv_transpose3d_avx512_bf16`] runs the transposed convolutions: bf16
/// precision where the kernels' set is AVX512-BF16 without AMX (with AMX the tile kernel
/// runs them).
pub(crate) fn applies_transposed() -> bool {
    Precision::current() == Precision::Bf16 && Isa::current() == Isa::Avx512Bf16
}

/// `weight(o, c, t)` (output channel, input channel, tap) in bf16 pairs of consecutive input
/// channels (channel `2p` in the low half), `[co / 8][pair][tap][8]`, zeros past `co` and
/// `ci`: the order the micro-kernel reads.
fn pack(
    co: usize,
    ci: usize,
    taps: usize,
    weight: impl Fn(usize, usize, usize) -> f32,
) -> Vec<u32> {
    let pairs = ci.div_ceil(2);
    let mut out = vec![0u32; co.div_ceil(CO_BLOCK) * pairs * taps * CO_BLOCK];
    for o in 0..co {
        for p in 0..pairs {
            for t in 0..taps {
                let low = to_bf16(weight(o, 2 * p, t)) as u32;
                let high = if 2 * p + 1 < ci {
                    to_bf16(weight(o, 2 * p + 1, t)) as u32
                } else {
                    0
                };
                out[((o / CO_BLOCK * pairs + p) * taps + t) * CO_BLOCK + o % CO_BLOCK] =
                    low | high << 16;
            }
        }
    }
    out
}

/// bf16 forward convolution (no bias, any stride and dilation), same contract as
/// [`super::conv3d_forward_direct`]: `x` `[n, ci, d, h, w]`, `w` `[co, ci, kd, kh, kw]`,
/// returns the fp32 `[n, co, od, oh, ow]` output with `epi` applied as it is written.
/// Needs AVX512-BF16 ([`Isa::detect`]); callers check [`applies`].
pub(crate) fn conv3d_forward_avx512_bf16(
    g: &Geometry,
    x: &[f32],
    w: &[f32],
    epi: Option<&Epilogue<'_>>,
) -> Vec<f32> {
    assert!(
        Isa::detect().has_avx512_bf16(),
        "conv3d_forward_avx512_bf16: needs a CPU with AVX512-BF16"
    );
    let (taps, pairs) = (g.taps(), g.ci.div_ceil(2));
    let packed = pack(g.co, g.ci, taps, |o, c, t| w[(o * g.ci + c) * taps + t]);
    let k = pairs * taps * CO_BLOCK;
    let run = |grid: &PairGrid, taps: &[usize], job: TileJob<'_>| {
        run_job(grid, taps, pairs, &packed[job.cb * k..][..k], job);
    };
    forward_on_pairs(g, x, w, TILES, run, epi)
}

/// bf16 transposed convolution, same contract and phase decomposition as
/// [`super::direct::conv_transpose3d_direct`]: each output phase a stride-1 convolution of
/// the input with its sub-kernel, all read from one bf16 pair grid. Needs AVX512-BF16;
/// callers check [`applies_transposed`].
pub(crate) fn conv_transpose3d_avx512_bf16(
    t: &TransposeGeometry,
    x: &[f32],
    w: &[f32],
    epi: Option<&Epilogue<'_>>,
) -> Vec<f32> {
    assert!(
        Isa::detect().has_avx512_bf16(),
        "conv_transpose3d_avx512_bf16: needs a CPU with AVX512-BF16"
    );
    t.check_sizes(x, w);
    let pairs = t.ci.div_ceil(2);
    let phases = t.packed_phases(w, |co, ci, taps, weight| pack(co, ci, taps, weight));
    let run = |grid: &PairGrid, taps: &[usize], packed: &[u32], job: TileJob<'_>| {
        let k = pairs * taps.len() * CO_BLOCK;
        run_job(grid, taps, pairs, &packed[job.cb * k..][..k], job);
    };
    transposed_on_pairs(t, x, &phases, TILES, run, epi)
}

/// One [`TileJob`]: output channels `8 * cb ..` of the job's positions, over the `taps`
/// (grid offsets) and `pairs` channel pairs with the block's packed weights `wb`
/// (`[pair][tap][8]`), in chunks of [`PAIR_CHUNK`] pairs.
fn run_job(grid: &PairGrid, taps: &[usize], pairs: usize, wb: &[u32], job: TileJob<'_>) {
    let blocks = job.positions.div_ceil(POS_BLOCK);
    let (pstride, n_taps) = (grid.pstride, taps.len());
    assert!(
        wb.len() >= pairs * n_taps * CO_BLOCK
            && job.tile.len() >= CO_BLOCK * job.tile_len
            && blocks * POS_BLOCK <= job.tile_len,
        "avx512-bf16: weight or tile bounds"
    );
    let reach =
        job.start + (blocks * POS_BLOCK).saturating_sub(1) + pstride * pairs.saturating_sub(1);
    assert!(
        taps.iter().all(|&s| s + reach < grid.data.len()),
        "avx512-bf16: grid bounds"
    );
    assert!(
        Isa::detect().has_avx512_bf16(),
        "avx512-bf16: not on this CPU"
    );
    for p0 in (0..pairs).step_by(PAIR_CHUNK) {
        let pc = PAIR_CHUNK.min(pairs - p0);
        for b in 0..blocks {
            let first = p0 * pstride + job.start + b * POS_BLOCK;
            let (x, w) = (
                grid.data[first..].as_ptr(),
                wb[p0 * n_taps * CO_BLOCK..].as_ptr(),
            );
            let out = job.tile[b * POS_BLOCK..].as_mut_ptr();
            // SAFETY: the CPU has AVX-512F and AVX512-BF16 (asserted above). The kernel reads
            // `first + shift + pstride * (pc - 1) + 47` at most, inside `data` (asserted
            // above), weights `(p0 .. p0 + pc) x taps x 8` of `wb` and writes 8 rows of 48 at
            // `b * 48` in the tile (both asserted above).
            #[cfg(target_arch = "x86_64")]
            unsafe {
                tile_8x48(x, pstride, taps, pc, w, out, job.tile_len, p0 > 0)
            };
            #[cfg(not(target_arch = "x86_64"))]
            unreachable!("AVX512-BF16 needs x86-64 ({x:?} {w:?} {out:?} {pc})");
        }
    }
}

/// One tile: `out[j * ld + v] (+)= sum over p < pairs, t of dot(w[(p * taps + t) * 8 + j],
/// x[p * pstride + shifts[t] + v])` for 8 output channels `j` and 48 positions `v`, each
/// `dot` the two-term bf16 product of a pair lane summed in fp32, adding to what `out` holds
/// when `accumulate`.
///
/// # Safety
/// The CPU has AVX-512F and AVX512-BF16; `x`, `w` and `out` are valid for those reads and
/// writes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
#[allow(clippy::too_many_arguments)]
unsafe fn tile_8x48(
    x: *const u32,
    pstride: usize,
    shifts: &[usize],
    pairs: usize,
    w: *const u32,
    out: *mut f32,
    ld: usize,
    accumulate: bool,
) {
    use std::arch::x86_64::*;
    // SAFETY (of the transmutes): `__m512i` and `__m512bh` are both 64 bytes of plain lanes.
    let bh = |v: __m512i| -> __m512bh { std::mem::transmute(v) };
    let mut acc = [[_mm512_setzero_ps(); 3]; CO_BLOCK];
    let mut wk = w;
    for p in 0..pairs {
        let xp = x.add(p * pstride);
        for &s in shifts {
            let a = xp.add(s);
            let v = [
                bh(_mm512_loadu_si512(a as *const __m512i)),
                bh(_mm512_loadu_si512(a.add(16) as *const __m512i)),
                bh(_mm512_loadu_si512(a.add(32) as *const __m512i)),
            ];
            for (j, row) in acc.iter_mut().enumerate() {
                let b = bh(_mm512_set1_epi32(*wk.add(j) as i32));
                row[0] = _mm512_dpbf16_ps(row[0], v[0], b);
                row[1] = _mm512_dpbf16_ps(row[1], v[1], b);
                row[2] = _mm512_dpbf16_ps(row[2], v[2], b);
            }
            wk = wk.add(CO_BLOCK);
        }
    }
    super::direct::store_8x48(&acc, out, ld, accumulate);
}
