//! Direct (im2col-free) stride-1 convolution with an AVX-512 or AVX2 micro-kernel: PSMNet's
//! full-resolution 3-D convolutions and its stride-1 2-D ones, forward and (as a forward
//! convolution of the output gradient) the input gradient.
//!
//! Why: through im2col every input value is copied once per kernel tap (27 times for 3x3x3)
//! and the GEMM then packs that copy again. At PSMNet's 32-channel volumes that traffic held
//! the full-resolution convolutions at 80-105 GFLOP/s against a GEMM peak of 220-300 on this
//! CPU (`guided-stereo bench --conv-ops --gemm 2048`, README "Speed").
//!
//! How: the input is copied once into a zero-padded volume `[ci, Dp, Hp, Wp]`. In that padded
//! grid each kernel tap is a constant shift of the flattened index, so the outputs of one
//! depth slice, `(od, oh, 0..Wp)` over a group of rows, are one contiguous run, and a tap's
//! inputs are the same run shifted. The micro-kernel computes 8 output channels x 48
//! consecutive positions: per (input channel, tap) it loads 48 inputs (3 zmm registers)
//! straight from the padded volume and broadcasts 8 weights, 24 FMAs for 11 loads, with the
//! 24 accumulators in registers for the whole `ci x taps` reduction. The `Wp - OW` padding
//! columns of each row are computed too and dropped when the tile is copied out (1.6 % extra
//! work at PSMNet's 128-wide volume).
//!
//! AVX2 has 16 registers of 8 lanes, too few for the 24 x 16-lane accumulators of that tile:
//! its kernel computes the same 8 x 48 tile as four 4-channel x 24-position sub-tiles (12
//! accumulators, 3 loads and 4 broadcasts per 12 FMAs), each over the whole `ci x taps`
//! reduction of its chunk, so packing, tasks and write-out are the same for both.

use super::{Epilogue, Geometry, SharedMut};
use crate::kernels::cpu::Isa;
use rayon::prelude::*;

/// Output channels per micro-kernel tile (broadcast weights).
const CO_BLOCK: usize = 8;
/// Consecutive positions per micro-kernel tile (three 16-lane vectors).
const POS_BLOCK: usize = 48;
/// Input channels per pass over a task's tiles: the inputs of one tile for 8 channels
/// (8 x 9 rows x 4 cache lines, ~23 KB for 3x3x3) stay in L1 while the next tile, which reads
/// mostly the same lines, runs. With all 32 channels at once they spill to L2 and the loads
/// stall (perf annotate: a third of the kernel's samples on its three loads).
const CI_CHUNK: usize = 8;
/// Positions per rayon task, roughly: a few rows of the padded grid.
const TASK_POSITIONS: usize = 512;

/// Whether the direct kernel runs here ([`Isa::current`] AVX2 or wider); elsewhere callers
/// use im2col + GEMM.
pub(crate) fn available() -> bool {
    Isa::current().has_avx2()
}

/// Whether [`conv3d_forward_direct`] handles `g` on this CPU: stride 1 with AVX2 or wider,
/// 3-D and 2-D (depth-1) kernels alike. Why the 2-D ones too: the first version kept them on im2col +
/// GEMM with AVX2 only (1.18-1.25 s against 0.99-1.01 s for the feature stage at 256x512 on an
/// AVX-512 CPU capped to AVX2), when the AVX2 step kept one accumulator on the stack. With the
/// step in `asm!` ([`tile_8x48_avx2`]) the direct kernel wins there as well: feature stage
/// 1.26-1.59 s against 1.81-2.02 s through im2col + GEMM, four alternating runs on the
/// AVX2-only AMD EPYC Zen 2, 2026-12-17 (`docs/results/avx2_asm/`).
pub(crate) fn applies(g: &Geometry) -> bool {
    g.stride == [1; 3] && available()
}

/// The zero-padded copy of one batch item and the shape of its grid (shared with the
/// channel-lane kernels, [`super::weight_grad`] and [`super::strided`]).
pub(super) struct Padded {
    /// `[ci, dp, hp, wp]` values, then slack so that the last tile may read past the end.
    pub(super) data: Vec<f32>,
    /// Padded extents (d, h, w).
    pub(super) dims: [usize; 3],
    /// Input offset of grid coordinate 0, per dimension (the smallest tap offset).
    lo: [isize; 3],
    /// Flattened shift of each kernel tap, in [`Geometry::offsets`] order (d, h, w).
    pub(super) shifts: Vec<usize>,
}

/// Byte offsets of (input channel, tap) pairs in a [`Padded`] grid, with the largest in
/// elements, found once, for the channel-lane kernels' bounds checks.
pub(super) struct PairOffsets {
    /// Byte offset of each pair, in the order the kernels read them.
    pub(super) bytes: Vec<usize>,
    /// The largest offset, in elements.
    pub(super) reach: usize,
}

impl Padded {
    /// Copies `x` (`[ci, d, h, w]`) into the padded grid of `g`: grid coordinate `e` holds input
    /// coordinate `e + min(offsets)` per dimension (0 outside the input). The grid spans every
    /// input an output reads: `(output - 1) * stride + 1` plus the taps' reach.
    pub(super) fn new(g: &Geometry, x: &[f32]) -> Self {
        let lo: [isize; 3] = std::array::from_fn(|i| *g.offsets[i].iter().min().unwrap_or(&0));
        let hi: [isize; 3] = std::array::from_fn(|i| *g.offsets[i].iter().max().unwrap_or(&0));
        let dims: [usize; 3] = std::array::from_fn(|i| {
            (g.output[i].max(1) - 1) * g.stride[i] + 1 + (hi[i] - lo[i]) as usize
        });
        let [dp, hp, wp] = dims;
        let plane = dp * hp * wp;
        let [id_n, ih_n, iw_n] = g.input;
        let in_len = id_n * ih_n * iw_n;
        // Slack: the last tile of a run may start up to POS_BLOCK - 1 positions past the last
        // valid output, and a garbage column reads up to one row further.
        // Grid columns `e0 .. e1` hold input columns (the others are padding).
        let e0 = (-lo[2]).max(0) as usize;
        let e1 = ((iw_n as isize - lo[2]).max(0) as usize).clamp(e0, wp);
        // Every element is written exactly once (zeros only where there is padding: zeroing
        // the whole grid first was a second full pass, ~3 % of a forward in `memset`).
        let len = g.ci * plane + POS_BLOCK + wp;
        let mut data: Vec<f32> = Vec::with_capacity(len);
        let (grid, slack) = data.spare_capacity_mut()[..len].split_at_mut(g.ci * plane);
        slack.fill(std::mem::MaybeUninit::new(0.0));
        let zero = |d: &mut [std::mem::MaybeUninit<f32>]| d.fill(std::mem::MaybeUninit::new(0.0));
        // One (channel, depth) plane of the grid per task.
        grid.par_chunks_mut(hp * wp)
            .enumerate()
            .for_each(|(slab, rows)| {
                let (c, id) = (slab / dp, (slab % dp) as isize + lo[0]);
                for (r, dst) in rows.chunks_exact_mut(wp).enumerate() {
                    let ih = r as isize + lo[1];
                    if id < 0 || ih < 0 || id as usize >= id_n || ih as usize >= ih_n {
                        zero(dst);
                        continue;
                    }
                    let src = &x[c * in_len + (id as usize * ih_n + ih as usize) * iw_n..][..iw_n];
                    let src = &src[(e0 as isize + lo[2]) as usize..][..e1 - e0];
                    zero(&mut dst[..e0]);
                    for (d, &v) in dst[e0..e1].iter_mut().zip(src) {
                        d.write(v);
                    }
                    zero(&mut dst[e1..]);
                }
            });
        // SAFETY: the grid (every row of every plane) and the slack were written above.
        unsafe { data.set_len(len) };
        let mut shifts = Vec::with_capacity(g.offsets.iter().map(Vec::len).product());
        for &fd in &g.offsets[0] {
            for &fh in &g.offsets[1] {
                for &fw in &g.offsets[2] {
                    let (a, b, c) = (
                        (fd - lo[0]) as usize,
                        (fh - lo[1]) as usize,
                        (fw - lo[2]) as usize,
                    );
                    shifts.push((a * hp + b) * wp + c);
                }
            }
        }
        Self {
            data,
            dims,
            lo,
            shifts,
        }
    }

    fn channel_stride(&self) -> usize {
        self.dims.iter().product()
    }

    /// Grid index of the first input (tap shift 0) of output position `o` of a convolution
    /// with `stride`: the channel-lane kernels add the taps' shifts to it.
    pub(super) fn origin(&self, stride: [usize; 3], o: [usize; 3]) -> usize {
        let [_, hp, wp] = self.dims;
        (o[0] * stride[0] * hp + o[1] * stride[1]) * wp + o[2] * stride[2]
    }

    /// The grid offsets of the (input channel, tap) pairs `kk = c * taps + t` for
    /// `kk < len`: channel `c`'s plane plus tap `t`'s shift. Pairs at or past `ci * taps`
    /// (a kernel tile's spare slots) repeat pair 0, so that every offset is a valid read.
    pub(super) fn pair_offsets(&self, ci: usize, len: usize) -> PairOffsets {
        let (taps, cstride) = (self.shifts.len(), self.channel_stride());
        let bytes: Vec<usize> = (0..len)
            .map(|kk| if kk < ci * taps { kk } else { 0 })
            .map(|kk| 4 * ((kk / taps) * cstride + self.shifts[kk % taps]))
            .collect();
        let reach = bytes.iter().max().copied().unwrap_or(0) / 4;
        PairOffsets { bytes, reach }
    }

    /// Flattened grid shift of a tap with input offsets `(d, h, w)` (within the offsets the
    /// grid was built for).
    fn shift(&self, offset: [isize; 3]) -> usize {
        let [_, hp, wp] = self.dims;
        let e: [usize; 3] = std::array::from_fn(|i| (offset[i] - self.lo[i]) as usize);
        (e[0] * hp + e[1]) * wp + e[2]
    }

    /// Output channels `8 * cb ..` of the grid run `start .. start + 48 * blocks` into `tile`
    /// (8 rows of `tile_len`): the taps `shifts`, the block's packed weights `wb`
    /// (`[ci][tap][8]`), `ci` input channels in chunks of [`CI_CHUNK`], with the micro-kernel
    /// of `isa` (AVX2 or wider).
    #[allow(clippy::too_many_arguments)]
    fn run_block(
        &self,
        isa: Isa,
        shifts: &[usize],
        wb: &[f32],
        ci: usize,
        start: usize,
        blocks: usize,
        tile: &mut [f32],
        tile_len: usize,
    ) {
        let (taps, cstride) = (shifts.len(), self.channel_stride());
        assert!(wb.len() >= ci * taps * CO_BLOCK && tile.len() >= CO_BLOCK * tile_len);
        assert!(blocks * POS_BLOCK <= tile_len);
        let reach = start + (blocks * POS_BLOCK).saturating_sub(1) + cstride * ci.saturating_sub(1);
        assert!(
            shifts.iter().all(|&t| t + reach < self.data.len()),
            "direct: grid bounds"
        );
        assert!(
            isa.has_avx2() && isa.within(Isa::detect()),
            "the direct convolution needs AVX2 + FMA or AVX-512 on this CPU, got {isa:?}"
        );
        for c0 in (0..ci).step_by(CI_CHUNK) {
            let cc = CI_CHUNK.min(ci - c0);
            for b in 0..blocks {
                let first = c0 * cstride + start + b * POS_BLOCK;
                let (x, w) = (
                    self.data[first..].as_ptr(),
                    wb[c0 * taps * CO_BLOCK..].as_ptr(),
                );
                let out = tile[b * POS_BLOCK..].as_mut_ptr();
                // SAFETY: the CPU has the set `isa` names (asserted above: AVX-512F for the
                // first, AVX2 + FMA for the second). Either kernel reads
                // `first + shift + cstride * (cc - 1) + 47` at most, inside `data` (asserted
                // above), weights `(c0 .. c0 + cc) x taps x 8` of `wb` and writes 8 rows of
                // 48 at `b * 48` in `tile` (both asserted above).
                unsafe {
                    if isa.has_avx512() {
                        tile_8x48(x, cstride, shifts, cc, w, out, tile_len, c0 > 0);
                    } else {
                        tile_8x48_avx2(x, cstride, shifts, cc, w, out, tile_len, c0 > 0);
                    }
                }
            }
        }
    }
}

/// The kernel `[co, ci, taps]` regrouped into tiles of [`CO_BLOCK`] output channels,
/// `[co_block][ci][tap][CO_BLOCK]` (zero rows past `co`), the order the micro-kernel reads.
fn pack_weights(g: &Geometry, w: &[f32]) -> Vec<f32> {
    let taps = g.taps();
    pack(g.co, g.ci, taps, |o, c, t| w[(o * g.ci + c) * taps + t])
}

/// The packing of [`pack_weights`] for any kernel layout: `weight(o, c, t)` is output
/// channel `o`, input channel `c`, tap `t`.
fn pack(
    co: usize,
    ci: usize,
    taps: usize,
    weight: impl Fn(usize, usize, usize) -> f32,
) -> Vec<f32> {
    let k = ci * taps;
    let mut out = vec![0.0f32; co.div_ceil(CO_BLOCK) * k * CO_BLOCK];
    for o in 0..co {
        let (b, j) = (o / CO_BLOCK, o % CO_BLOCK);
        for c in 0..ci {
            for t in 0..taps {
                out[(b * k + c * taps + t) * CO_BLOCK + j] = weight(o, c, t);
            }
        }
    }
    out
}

/// Forward stride-1 convolution (no bias), same contract as [`super::conv3d_forward`]:
/// `x` `[n, ci, d, h, w]` and `w` `[co, ci, kd, kh, kw]` contiguous, returns the contiguous
/// `[n, co, od, oh, ow]` output, with `epi` applied to each row as it is written (while the
/// tile is in cache). Callers check [`applies`].
pub(crate) fn conv3d_forward_direct(
    g: &Geometry,
    x: &[f32],
    w: &[f32],
    epi: Option<&Epilogue<'_>>,
) -> Vec<f32> {
    conv3d_forward_direct_with(Isa::current(), g, x, w, epi)
}

/// [`conv3d_forward_direct`] with the micro-kernel of `isa` (the tests run each one).
pub(crate) fn conv3d_forward_direct_with(
    isa: Isa,
    g: &Geometry,
    x: &[f32],
    w: &[f32],
    epi: Option<&Epilogue<'_>>,
) -> Vec<f32> {
    assert!(
        g.stride == [1; 3] && isa.has_avx2(),
        "conv3d_forward_direct: stride 1 on an AVX2 or AVX-512 CPU"
    );
    let packed = pack_weights(g, w);
    let k = g.rows();
    let x_item = g.ci * g.in_len();
    let item = |n: usize| Padded::new(g, &x[n * x_item..(n + 1) * x_item]);
    let run = |padded: &Padded, job: TileJob<'_>| {
        let wb = &packed[job.cb * k * CO_BLOCK..(job.cb + 1) * k * CO_BLOCK];
        let blocks = job.positions.div_ceil(POS_BLOCK);
        let (start, shifts) = (job.start, &padded.shifts);
        padded.run_block(isa, shifts, wb, g.ci, start, blocks, job.tile, job.tile_len);
    };
    forward_tasks(g, x, w, CO_BLOCK, POS_BLOCK, |p| p.dims, item, run, epi)
}

/// One piece of work of [`forward_tasks`] and [`transposed_tasks`]: output channels
/// `co_block * cb ..` of output phase `phase` (d, h, w order; 0 for a forward convolution)
/// for the `positions` grid positions from `start`, into `tile` (`co_block` rows of
/// `tile_len`).
pub(super) struct TileJob<'a> {
    pub(super) phase: usize,
    pub(super) cb: usize,
    pub(super) start: usize,
    pub(super) positions: usize,
    pub(super) tile: &'a mut [f32],
    pub(super) tile_len: usize,
}

/// The task loop every forward convolution kernel on a padded grid shares: per batch item
/// `item(n)` builds the grid (its extents by `dims`, output `(od, oh, ow)` at grid position
/// `(od * hp + oh) * wp + ow`); the output rows are split into rayon tasks; per task and block
/// of `co_block` output channels, `run` fills one tile ([`TileJob`]), then its rows are
/// copied out (padding columns dropped) with `epi` applied. Tiles hold runs rounded up to
/// `pos_block` positions. Checks the sizes of `x` (`[n, ci, d, h, w]`) and `w`.
#[allow(clippy::too_many_arguments)]
pub(super) fn forward_tasks<G: Sync>(
    g: &Geometry,
    x: &[f32],
    w: &[f32],
    co_block: usize,
    pos_block: usize,
    dims: impl Fn(&G) -> [usize; 3],
    item: impl Fn(usize) -> G,
    run: impl Fn(&G, TileJob<'_>) + Sync,
    epi: Option<&Epilogue<'_>>,
) -> Vec<f32> {
    assert_eq!(x.len(), g.n * g.ci * g.in_len(), "conv3d: input size");
    assert_eq!(w.len(), g.co * g.rows(), "conv3d: kernel size");
    let [od_n, oh_n, ow_n] = g.output;
    let p = g.out_len();
    let total = g.n * g.co * p;
    if total == 0 {
        return Vec::new();
    }
    // Every element is written exactly once below (each task copies out its rows of every
    // channel), so the output is not zeroed first.
    let mut out: Vec<f32> = Vec::with_capacity(total);
    let co_blocks = g.co.div_ceil(co_block);
    let dst = SharedMut(out.as_mut_ptr());
    for n in 0..g.n {
        let grid = item(n);
        let [_, hp, wp] = dims(&grid);
        let rows_per_task = (TASK_POSITIONS / wp).clamp(1, oh_n);
        let groups = oh_n.div_ceil(rows_per_task);
        let tile_len = (rows_per_task * wp).div_ceil(pos_block) * pos_block;
        (0..od_n * groups).into_par_iter().for_each_init(
            || vec![0.0f32; co_block * tile_len],
            |tile, task| {
                let (od, group) = (task / groups, task % groups);
                let oh0 = group * rows_per_task;
                let rows = rows_per_task.min(oh_n - oh0);
                let start = (od * hp + oh0) * wp;
                for cb in 0..co_blocks {
                    let job = TileJob {
                        phase: 0,
                        cb,
                        start,
                        positions: rows * wp,
                        tile,
                        tile_len,
                    };
                    run(&grid, job);
                    for j in 0..co_block.min(g.co - cb * co_block) {
                        let o = cb * co_block + j;
                        for r in 0..rows {
                            let src = &mut tile[j * tile_len + r * wp..][..ow_n];
                            let at = (n * g.co + o) * p + (od * oh_n + oh0 + r) * ow_n;
                            if let Some(e) = epi {
                                e.apply_row(o, at, src);
                            }
                            // SAFETY: output row (n, o, od, oh0 + r) belongs to this task
                            // alone and lies inside `out`'s capacity.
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
    // SAFETY: the tasks above wrote all `total` elements (rows (n, o, od, oh) for every n,
    // o < co, od < OD, oh < OH, each `ow_n` long).
    unsafe { out.set_len(total) };
    out
}

/// A transposed convolution whose output is `stride` times its input in every dimension
/// (PSMNet's x2 up-sampling: kernel 3, stride 2, padding 1, output padding 1), groups 1,
/// dilation 1.
///
/// How: output `o = s * m + phase` only receives taps `k` with `(phase + p - k) % s == 0`,
/// from input `m + (phase + p - k) / s`. So each of the `s³` output phases is a stride-1
/// convolution of the input with a sub-kernel (1 or 2 taps per dimension for PSMNet), all
/// read from one zero-padded copy of the input by the micro-kernel of
/// [`conv3d_forward_direct`]; the phases along W are interleaved while the rows are
/// written. burn-flex's transposed convolution scatters each input's contributions instead
/// (63-106 GFLOP/s on PSMNet's 64 -> 32 up-sampling over three `bench --conv-ops` runs).
#[derive(Debug, Clone)]
pub struct TransposeGeometry {
    /// Batch size.
    pub n: usize,
    /// Input channels.
    pub ci: usize,
    /// Output channels.
    pub co: usize,
    /// Input spatial size (d, h, w); the output is `stride` times it.
    pub input: [usize; 3],
    /// Stride.
    pub stride: [usize; 3],
    /// Kernel size.
    pub kernel: [usize; 3],
    /// Padding (removed from the start of each dimension of the full output).
    pub padding: [usize; 3],
}

/// The taps of one output phase of a transposed convolution: (index into the kernel's taps,
/// input offsets `[d, h, w]`).
pub(super) type PhaseTaps = Vec<(usize, [isize; 3])>;

impl TransposeGeometry {
    /// The output size.
    pub(crate) fn output(&self) -> [usize; 3] {
        std::array::from_fn(|i| self.stride[i] * self.input[i])
    }

    /// Per output phase (d, h, w order), its taps: (index into the kernel's taps, input
    /// offsets `[d, h, w]`). Each phase is a stride-1 convolution of the input.
    pub(super) fn phases(&self) -> Vec<PhaseTaps> {
        let phases = self.phase_taps();
        let [_, kh_n, kw_n] = self.kernel;
        let mut list = Vec::new();
        for pd in &phases[0] {
            for ph in &phases[1] {
                for pw in &phases[2] {
                    let mut taps = Vec::new();
                    for &(kd, od) in pd {
                        for &(kh, oh) in ph {
                            for &(kw, ow) in pw {
                                taps.push(((kd * kh_n + kh) * kw_n + kw, [od, oh, ow]));
                            }
                        }
                    }
                    list.push(taps);
                }
            }
        }
        list
    }

    /// Asserts the sizes of `x` and `w` (`[n, ci, d, h, w]`, `[ci, co, k]`); returns the
    /// kernel's taps.
    pub(super) fn check_sizes(&self, x: &[f32], w: &[f32]) -> usize {
        let taps: usize = self.kernel.iter().product();
        let in_len: usize = self.input.iter().product();
        assert_eq!(
            x.len(),
            self.n * self.ci * in_len,
            "conv_transpose3d: input size"
        );
        assert_eq!(
            w.len(),
            self.ci * self.co * taps,
            "conv_transpose3d: kernel size"
        );
        taps
    }

    /// Per output phase ([`TransposeGeometry::phases`]) its taps and its sub-kernel packed
    /// by `pack(co, ci, taps, weight(o, c, tap))` for a kernel, from the transposed kernel
    /// `w` (`[ci, co, k]`).
    pub(super) fn packed_phases<T>(
        &self,
        w: &[f32],
        pack: impl Fn(usize, usize, usize, &dyn Fn(usize, usize, usize) -> f32) -> Vec<T>,
    ) -> Vec<(PhaseTaps, Vec<T>)> {
        let taps_all: usize = self.kernel.iter().product();
        self.phases()
            .into_iter()
            .map(|taps| {
                let weight =
                    |o: usize, c: usize, tap: usize| w[(c * self.co + o) * taps_all + taps[tap].0];
                let packed = pack(self.co, self.ci, taps.len(), &weight);
                (taps, packed)
            })
            .collect()
    }

    /// The stride-1 geometry of the one padded grid every phase reads: input-sized output,
    /// offsets from the smallest to the largest of all phases.
    pub(super) fn grid(&self) -> Geometry {
        let phases = self.phase_taps();
        let span = |i: usize| {
            let offs = phases[i].iter().flatten().map(|&(_, o)| o);
            let (lo, hi) = (offs.clone().min().unwrap_or(0), offs.max().unwrap_or(0));
            (lo..=hi).collect::<Vec<isize>>()
        };
        Geometry {
            n: 1,
            ci: self.ci,
            co: self.co,
            input: self.input,
            output: self.input,
            stride: [1; 3],
            offsets: [span(0), span(1), span(2)],
        }
    }

    /// Per dimension and output phase, the taps `(k, input offset)`.
    fn phase_taps(&self) -> [Vec<Vec<(usize, isize)>>; 3] {
        std::array::from_fn(|i| {
            let (s, p) = (self.stride[i] as isize, self.padding[i] as isize);
            (0..s)
                .map(|phase| {
                    (0..self.kernel[i])
                        .filter(|&k| (phase + p - k as isize).rem_euclid(s) == 0)
                        .map(|k| (k, (phase + p - k as isize).div_euclid(s)))
                        .collect()
                })
                .collect()
        })
    }
}

/// Transposed convolution of `x` `[n, ci, d, h, w]` by `w` `[ci, co, kd, kh, kw]` (no bias)
/// for the geometry `t` (see [`TransposeGeometry`]), with `epi` applied to each output row as
/// it is written. Returns `[n, co, s*d, s*h, s*w]`. Callers check [`available`] (and take
/// the AMX kernel first with bf16 precision: `super::transpose_best`).
pub(crate) fn conv_transpose3d_direct(
    t: &TransposeGeometry,
    x: &[f32],
    w: &[f32],
    epi: Option<&Epilogue<'_>>,
) -> Vec<f32> {
    conv_transpose3d_direct_with(Isa::current(), t, x, w, epi)
}

/// [`conv_transpose3d_direct`] with the micro-kernel of `isa` (the tests run each one).
pub(crate) fn conv_transpose3d_direct_with(
    isa: Isa,
    t: &TransposeGeometry,
    x: &[f32],
    w: &[f32],
    epi: Option<&Epilogue<'_>>,
) -> Vec<f32> {
    assert!(
        isa.has_avx2(),
        "conv_transpose3d_direct: AVX2 or AVX-512 CPU"
    );
    t.check_sizes(x, w);
    let grid = t.grid();
    // Per phase: its taps and packed weights `[co_block][ci][tap][8]`.
    let phase_list = t.packed_phases(w, |co, ci, taps, weight| pack(co, ci, taps, weight));
    let x_item = t.ci * t.input.iter().product::<usize>();
    let item = |n: usize| {
        let padded = Padded::new(&grid, &x[n * x_item..(n + 1) * x_item]);
        let shifts: Vec<Vec<usize>> = phase_list
            .iter()
            .map(|(taps, _)| taps.iter().map(|&(_, o)| padded.shift(o)).collect())
            .collect();
        (padded, shifts)
    };
    let run = |(padded, shifts): &(Padded, Vec<Vec<usize>>), job: TileJob<'_>| {
        let (taps, packed) = &phase_list[job.phase];
        if taps.is_empty() {
            job.tile.fill(0.0);
            return;
        }
        let k = t.ci * taps.len();
        let wb = &packed[job.cb * k * CO_BLOCK..(job.cb + 1) * k * CO_BLOCK];
        let (start, blocks) = (job.start, job.positions.div_ceil(POS_BLOCK));
        let shifts = &shifts[job.phase];
        padded.run_block(isa, shifts, wb, t.ci, start, blocks, job.tile, job.tile_len);
    };
    transposed_tasks(t, CO_BLOCK, POS_BLOCK, |g| g.0.dims, item, run, epi)
}

/// The task loop every transposed convolution kernel shares: per batch item `item(n)` builds
/// the grid (its extents by `dims`); the input's rows are split into rayon tasks; per task,
/// output phase (d, h) and block of `co_block` output channels, `run` fills one tile per W
/// phase ([`TileJob`]), then the rows are written with the W phases interleaved and `epi`
/// applied ([`write_phase_row`]). Tiles hold runs rounded up to `pos_block` positions.
pub(super) fn transposed_tasks<G: Sync>(
    t: &TransposeGeometry,
    co_block: usize,
    pos_block: usize,
    dims: impl Fn(&G) -> [usize; 3],
    item: impl Fn(usize) -> G,
    run: impl Fn(&G, TileJob<'_>) + Sync,
    epi: Option<&Epilogue<'_>>,
) -> Vec<f32> {
    let [id_n, ih_n, iw_n] = t.input;
    let [sd, sh, sw] = t.stride;
    let [od_n, oh_n, ow_n] = t.output();
    let p = od_n * oh_n * ow_n;
    let total = t.n * t.co * p;
    if total == 0 {
        return Vec::new();
    }
    let co_blocks = t.co.div_ceil(co_block);
    let mut out: Vec<f32> = Vec::with_capacity(total);
    let dst = SharedMut(out.as_mut_ptr());
    for n in 0..t.n {
        let grid = item(n);
        let [_, hp, wp] = dims(&grid);
        let rows_per_task = (TASK_POSITIONS / wp).clamp(1, ih_n);
        let groups = ih_n.div_ceil(rows_per_task);
        let tile_len = (rows_per_task * wp).div_ceil(pos_block) * pos_block;
        (0..id_n * groups).into_par_iter().for_each_init(
            || vec![0.0f32; sw * co_block * tile_len],
            |tiles, task| {
                let (md, group) = (task / groups, task % groups);
                let mh0 = group * rows_per_task;
                let rows = rows_per_task.min(ih_n - mh0);
                let start = (md * hp + mh0) * wp;
                for pd in 0..sd {
                    for ph in 0..sh {
                        for cb in 0..co_blocks {
                            for (pw, tile) in
                                tiles.chunks_exact_mut(co_block * tile_len).enumerate()
                            {
                                let job = TileJob {
                                    phase: (pd * sh + ph) * sw + pw,
                                    cb,
                                    start,
                                    positions: rows * wp,
                                    tile,
                                    tile_len,
                                };
                                run(&grid, job);
                            }
                            for j in 0..co_block.min(t.co - cb * co_block) {
                                let o = cb * co_block + j;
                                for r in 0..rows {
                                    let (od, oh) = (sd * md + pd, sh * (mh0 + r) + ph);
                                    let at = (n * t.co + o) * p + (od * oh_n + oh) * ow_n;
                                    let phase_row = |pw: usize| {
                                        &tiles[pw * co_block * tile_len + j * tile_len + r * wp..]
                                            [..iw_n]
                                    };
                                    // SAFETY: output row (n, o, od, oh) belongs to this task
                                    // alone (od = s*md + pd, oh = s*(mh0 + r) + ph) and lies
                                    // inside `out`'s capacity.
                                    unsafe { write_phase_row(dst, at, sw, phase_row, o, epi) };
                                }
                            }
                        }
                    }
                }
            },
        );
    }
    // SAFETY: the tasks above wrote every row (n, o, od, oh) of the output: each (md, mh)
    // with each phase (pd, ph) once, each row `ow_n` long.
    unsafe { out.set_len(total) };
    out
}

/// Writes output row `at` of a transposed convolution, `sw * iw` values, from the rows of its
/// `sw` W phases (`phase_row(pw)`, `iw` values each: output column `sw * m + pw`), then
/// applies `epi` for output channel `o`.
///
/// # Safety
/// `dst + at .. + sw * iw` lies inside the output's capacity and no other task writes it.
unsafe fn write_phase_row<'a>(
    dst: SharedMut,
    at: usize,
    sw: usize,
    phase_row: impl Fn(usize) -> &'a [f32],
    o: usize,
    epi: Option<&Epilogue<'_>>,
) {
    let iw = phase_row(0).len();
    // SAFETY: the caller gives the row to this call alone.
    let slots = unsafe {
        std::slice::from_raw_parts_mut(
            dst.get().add(at).cast::<std::mem::MaybeUninit<f32>>(),
            sw * iw,
        )
    };
    // Interleave the W phases: output column s * m + phase.
    if sw == 2 {
        let (even, odd) = (phase_row(0), phase_row(1));
        for ((d, &a), &b) in slots.chunks_exact_mut(2).zip(even).zip(odd) {
            d[0].write(a);
            d[1].write(b);
        }
    } else {
        for pw in 0..sw {
            for (m, &v) in phase_row(pw).iter().enumerate() {
                slots[sw * m + pw].write(v);
            }
        }
    }
    // SAFETY: every element of the row was written just above (each column s * m + phase
    // once).
    let row = unsafe { &mut *(slots as *mut [std::mem::MaybeUninit<f32>] as *mut [f32]) };
    if let Some(e) = epi {
        e.apply_row(o, at, row);
    }
}

/// One tile: `out[j * ld + v] (+)= sum over c < ci, t of w[(c * taps + t) * 8 + j] *
/// x[c * cstride + shifts[t] + v]` for 8 output channels `j` and 48 positions `v`, adding to
/// what `out` holds when `accumulate`.
///
/// # Safety
/// The CPU has AVX-512F; `x`, `w` and `out` are valid for those reads and writes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn tile_8x48(
    x: *const f32,
    cstride: usize,
    shifts: &[usize],
    ci: usize,
    w: *const f32,
    out: *mut f32,
    ld: usize,
    accumulate: bool,
) {
    use std::arch::x86_64::*;
    let mut acc = [[_mm512_setzero_ps(); 3]; CO_BLOCK];
    let mut wk = w;
    for c in 0..ci {
        let xc = x.add(c * cstride);
        for &s in shifts {
            let a = xc.add(s);
            let v = [
                _mm512_loadu_ps(a),
                _mm512_loadu_ps(a.add(16)),
                _mm512_loadu_ps(a.add(32)),
            ];
            for (j, row) in acc.iter_mut().enumerate() {
                let b = _mm512_set1_ps(*wk.add(j));
                row[0] = _mm512_fmadd_ps(v[0], b, row[0]);
                row[1] = _mm512_fmadd_ps(v[1], b, row[1]);
                row[2] = _mm512_fmadd_ps(v[2], b, row[2]);
            }
            wk = wk.add(CO_BLOCK);
        }
    }
    // Each chunk of channels is summed from zero and then added to the previous chunks' sum
    // (rounding error grows with ~216 terms, not ~ci x 27).
    store_8x48(&acc, out, ld, accumulate);
}

/// The end of an 8 x 48 AVX-512 tile (the fp32 one above and the AVX512-BF16 one,
/// `avx512_bf16.rs`): `acc[j]` (3 x 16 sums) written to `out + j * ld`, or added to what it
/// holds when `accumulate`.
///
/// # Safety
/// The CPU has AVX-512F; `out` is valid for 8 rows of 48 values `ld` apart.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn store_8x48(
    acc: &[[std::arch::x86_64::__m512; 3]; CO_BLOCK],
    out: *mut f32,
    ld: usize,
    accumulate: bool,
) {
    use std::arch::x86_64::*;
    for (j, row) in acc.iter().enumerate() {
        let o = out.add(j * ld);
        for (v, &a) in row.iter().enumerate() {
            let at = o.add(16 * v);
            let sum = if accumulate {
                _mm512_add_ps(_mm512_loadu_ps(at), a)
            } else {
                a
            };
            _mm512_storeu_ps(at, sum);
        }
    }
}

/// [`tile_8x48`] with AVX2: the same 8 x 48 tile, same contract, as four sub-tiles of 4
/// output channels x 24 positions (12 accumulators in the 16 ymm registers), each reducing
/// over every channel and tap of the chunk before the next starts (its inputs are in L1 from
/// the previous sub-tile).
///
/// # Safety
/// The CPU has AVX2 and FMA; `x`, `w` and `out` are valid for the reads and writes of
/// [`tile_8x48`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn tile_8x48_avx2(
    x: *const f32,
    cstride: usize,
    shifts: &[usize],
    ci: usize,
    w: *const f32,
    out: *mut f32,
    ld: usize,
    accumulate: bool,
) {
    use std::arch::x86_64::*;
    for j0 in [0, 4] {
        for p0 in [0, 24] {
            let mut acc = [[_mm256_setzero_ps(); 3]; 4];
            let mut wk = w.add(j0);
            for c in 0..ci {
                let xc = x.add(c * cstride + p0);
                for &s in shifts {
                    let a = xc.add(s);
                    // One (channel, tap) step: 3 loads, 4 broadcasts, 12 FMAs. In `asm!` so
                    // that the 12 accumulators stay in registers: the same step in intrinsics
                    // needs 17 ymm registers as LLVM schedules it (two broadcasts in flight),
                    // so it kept one accumulator on the stack, and the store and reload in
                    // that FMA chain held the kernel to 23-28 GFLOP/s per core on the Zen 2
                    // of `docs/results/avx2_asm/`, 37-43 with this block; PSMNet's stride-1 layers 1.5-2.1x
                    // faster (`docs/results/avx2_asm/`).
                    // Same FMAs in the same order per accumulator: the same bits.
                    // SAFETY: reads 96 bytes at `a` and 16 at `wk`, inside the extents the
                    // caller guarantees (this function's contract); writes only registers.
                    std::arch::asm!(
                        "vmovups {v0}, [{a}]",
                        "vmovups {v1}, [{a} + 32]",
                        "vmovups {v2}, [{a} + 64]",
                        "vbroadcastss {b}, [{w}]",
                        "vfmadd231ps {c00}, {v0}, {b}",
                        "vfmadd231ps {c01}, {v1}, {b}",
                        "vfmadd231ps {c02}, {v2}, {b}",
                        "vbroadcastss {b}, [{w} + 4]",
                        "vfmadd231ps {c10}, {v0}, {b}",
                        "vfmadd231ps {c11}, {v1}, {b}",
                        "vfmadd231ps {c12}, {v2}, {b}",
                        "vbroadcastss {b}, [{w} + 8]",
                        "vfmadd231ps {c20}, {v0}, {b}",
                        "vfmadd231ps {c21}, {v1}, {b}",
                        "vfmadd231ps {c22}, {v2}, {b}",
                        "vbroadcastss {b}, [{w} + 12]",
                        "vfmadd231ps {c30}, {v0}, {b}",
                        "vfmadd231ps {c31}, {v1}, {b}",
                        "vfmadd231ps {c32}, {v2}, {b}",
                        a = in(reg) a,
                        w = in(reg) wk,
                        v0 = out(ymm_reg) _,
                        v1 = out(ymm_reg) _,
                        v2 = out(ymm_reg) _,
                        b = out(ymm_reg) _,
                        c00 = inout(ymm_reg) acc[0][0],
                        c01 = inout(ymm_reg) acc[0][1],
                        c02 = inout(ymm_reg) acc[0][2],
                        c10 = inout(ymm_reg) acc[1][0],
                        c11 = inout(ymm_reg) acc[1][1],
                        c12 = inout(ymm_reg) acc[1][2],
                        c20 = inout(ymm_reg) acc[2][0],
                        c21 = inout(ymm_reg) acc[2][1],
                        c22 = inout(ymm_reg) acc[2][2],
                        c30 = inout(ymm_reg) acc[3][0],
                        c31 = inout(ymm_reg) acc[3][1],
                        c32 = inout(ymm_reg) acc[3][2],
                        options(pure, readonly, nostack, preserves_flags),
                    );
                    wk = wk.add(CO_BLOCK);
                }
            }
            for (j, row) in acc.iter().enumerate() {
                let o = out.add((j0 + j) * ld + p0);
                for (v, &a) in row.iter().enumerate() {
                    let at = o.add(8 * v);
                    let sum = if accumulate {
                        _mm256_add_ps(_mm256_loadu_ps(at), a)
                    } else {
                        a
                    };
                    _mm256_storeu_ps(at, sum);
                }
            }
        }
    }
}

/// Never called: [`available`] is false off x86-64.
#[cfg(not(target_arch = "x86_64"))]
#[allow(clippy::too_many_arguments)]
unsafe fn tile_8x48_avx2(
    _x: *const f32,
    _cstride: usize,
    _shifts: &[usize],
    _ci: usize,
    _w: *const f32,
    _out: *mut f32,
    _ld: usize,
    _accumulate: bool,
) {
    unreachable!("the direct convolution needs x86-64 AVX2")
}

/// Never called: [`available`] is false off x86-64.
#[cfg(not(target_arch = "x86_64"))]
#[allow(clippy::too_many_arguments)]
unsafe fn tile_8x48(
    _x: *const f32,
    _cstride: usize,
    _shifts: &[usize],
    _ci: usize,
    _w: *const f32,
    _out: *mut f32,
    _ld: usize,
    _accumulate: bool,
) {
    unreachable!("the direct convolution needs x86-64 AVX-512")
}
