//! Direct (im2col-free) stride-1 convolution with an AVX-512 micro-kernel: PSMNet's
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

use super::{Epilogue, Geometry, SharedMut};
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

/// Whether this CPU runs the direct kernel (AVX-512F); elsewhere callers use im2col + GEMM.
pub fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether [`conv3d_forward_direct`] handles `g` (stride 1) on this CPU.
pub fn applies(g: &Geometry) -> bool {
    g.stride == [1; 3] && available()
}

/// The zero-padded copy of one batch item and the shape of its grid.
struct Padded {
    /// `[ci, dp, hp, wp]` values, then slack so that the last tile may read past the end.
    data: Vec<f32>,
    /// Padded extents (d, h, w).
    dims: [usize; 3],
    /// Flattened shift of each kernel tap, in [`Geometry::offsets`] order (d, h, w).
    shifts: Vec<usize>,
}

impl Padded {
    /// Copies `x` (`[ci, d, h, w]`) into the padded grid of `g`: grid coordinate `e` holds input
    /// coordinate `e + min(offsets)` per dimension (0 outside the input).
    fn new(g: &Geometry, x: &[f32]) -> Self {
        let lo: [isize; 3] = std::array::from_fn(|i| *g.offsets[i].iter().min().unwrap_or(&0));
        let hi: [isize; 3] = std::array::from_fn(|i| *g.offsets[i].iter().max().unwrap_or(&0));
        let dims: [usize; 3] = std::array::from_fn(|i| g.output[i] + (hi[i] - lo[i]) as usize);
        let [dp, hp, wp] = dims;
        let plane = dp * hp * wp;
        let [id_n, ih_n, iw_n] = g.input;
        let in_len = id_n * ih_n * iw_n;
        // Slack: the last tile of a run may start up to POS_BLOCK - 1 positions past the last
        // valid output, and a garbage column reads up to one row further.
        // Grid columns `e0 .. e1` hold input columns (the others are padding).
        let e0 = (-lo[2]).max(0) as usize;
        let e1 = ((iw_n as isize - lo[2]).max(0) as usize).clamp(e0, wp);
        let mut data = vec![0.0f32; g.ci * plane + POS_BLOCK + wp];
        data[..g.ci * plane]
            .par_chunks_mut(wp)
            .enumerate()
            .for_each(|(row, dst)| {
                let (c, rest) = (row / (dp * hp), row % (dp * hp));
                let (id, ih) = ((rest / hp) as isize + lo[0], (rest % hp) as isize + lo[1]);
                if id < 0 || ih < 0 || id as usize >= id_n || ih as usize >= ih_n {
                    return;
                }
                let src = &x[c * in_len + (id as usize * ih_n + ih as usize) * iw_n..][..iw_n];
                dst[e0..e1].copy_from_slice(&src[(e0 as isize + lo[2]) as usize..][..e1 - e0]);
            });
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
        Self { data, dims, shifts }
    }

    fn channel_stride(&self) -> usize {
        self.dims.iter().product()
    }
}

/// The kernel `[co, ci, taps]` regrouped into tiles of [`CO_BLOCK`] output channels,
/// `[co_block][ci][tap][CO_BLOCK]` (zero rows past `co`), the order the micro-kernel reads.
fn pack_weights(g: &Geometry, w: &[f32]) -> Vec<f32> {
    let (taps, k) = (g.taps(), g.rows());
    let blocks = g.co.div_ceil(CO_BLOCK);
    let mut out = vec![0.0f32; blocks * k * CO_BLOCK];
    for o in 0..g.co {
        let (b, j) = (o / CO_BLOCK, o % CO_BLOCK);
        for c in 0..g.ci {
            for t in 0..taps {
                out[(b * k + c * taps + t) * CO_BLOCK + j] = w[(o * g.ci + c) * taps + t];
            }
        }
    }
    out
}

/// Forward stride-1 convolution (no bias), same contract as [`super::conv3d_forward`]:
/// `x` `[n, ci, d, h, w]` and `w` `[co, ci, kd, kh, kw]` contiguous, returns the contiguous
/// `[n, co, od, oh, ow]` output, with `epi` applied to each row as it is written (while the
/// tile is in cache). Callers check [`applies`].
pub fn conv3d_forward_direct(
    g: &Geometry,
    x: &[f32],
    w: &[f32],
    epi: Option<&Epilogue<'_>>,
) -> Vec<f32> {
    assert!(
        applies(g),
        "conv3d_forward_direct: stride 1 on an AVX-512 CPU"
    );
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
    let packed = pack_weights(g, w);
    let co_blocks = g.co.div_ceil(CO_BLOCK);
    let k = g.rows();
    let x_item = g.ci * g.in_len();
    let dst = SharedMut(out.as_mut_ptr());
    for n in 0..g.n {
        let padded = Padded::new(g, &x[n * x_item..(n + 1) * x_item]);
        let [_, hp, wp] = padded.dims;
        let cstride = padded.channel_stride();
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
                let taps = padded.shifts.len();
                for cb in 0..co_blocks {
                    let wb = &packed[cb * k * CO_BLOCK..(cb + 1) * k * CO_BLOCK];
                    for c0 in (0..g.ci).step_by(CI_CHUNK) {
                        let cc = CI_CHUNK.min(g.ci - c0);
                        for b in 0..blocks {
                            let first = c0 * cstride + start + b * POS_BLOCK;
                            // SAFETY: `applies` checked AVX-512F. The tile reads
                            // `first + shift + cstride * (cc - 1) + 47` at most, inside `data`
                            // thanks to its slack (see `Padded::new`), and weights
                            // `(c0 .. c0 + cc) x taps x 8` of this block; it reads and writes
                            // 8 rows of 48 at `b * 48` in a tile of `8 x tile_len`.
                            unsafe {
                                tile_8x48(
                                    padded.data.as_ptr().add(first),
                                    cstride,
                                    &padded.shifts,
                                    cc,
                                    wb.as_ptr().add(c0 * taps * CO_BLOCK),
                                    tile.as_mut_ptr().add(b * POS_BLOCK),
                                    tile_len,
                                    c0 > 0,
                                );
                            }
                        }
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
    // SAFETY: the tasks above wrote all `total` elements (rows (n, o, od, oh) for every n,
    // o < co, od < OD, oh < OH, each `ow_n` long).
    unsafe { out.set_len(total) };
    out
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
