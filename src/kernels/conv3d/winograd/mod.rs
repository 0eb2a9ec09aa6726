//! Winograd F(4x4x4, 3x3x3) and F(2x2x2, 3x3x3) for the stride-1 3x3x3 convolutions of the
//! cost-volume aggregation, and F(4x4, 3x3) / F(2x2, 3x3) for the stride-1 3x3 ones of the
//! feature extractor (1x3x3 kernels of depth-1 volumes, `layers::conv2d_fast`), also the
//! dilated ones (phase by phase, [`spacing`]): forward, and so the stride-1 input gradient,
//! fp32.
//!
//! Why: the direct kernel ([`super::direct`]) already runs near the CPU's FMA peak, so only
//! less arithmetic makes the aggregation faster. F(m, 3) along each of the three axes gives
//! an m x m x m block of outputs from an (m+2)^3 block of inputs with (m+2)^3
//! multiplications per (input, output channel) pair instead of 27 m^3: F(4, 3) 216 for 64
//! outputs, 8x fewer; F(2, 3) 64 for 8, 3.4x (in 2-D 36 for 16, 4x, and 16 for 4, 2.25x).
//! The transforms cost about the same per output for both tiles, and the products are
//! (m+2)^3 independent small GEMMs, which run at the FMA's rate. [`Tile::for_extent`]
//! chooses the tile: F(4, 3) unless the call has few tiles.
//!
//! How, per batch item:
//! 1. the kernel transform `U[k][ci][co] = G g Gᵀ` along the three axes, once per call
//!    ([`transform_kernel`]);
//! 2. the input copied once into a zero-padded, channel-last grid `[ci/8][Dp][Hp][Wp][8]`
//!    whose coordinate 0 is input coordinate -1 ([`pack_input`]), so that one tile's
//!    (m+2)^3 inputs for 8 channels are as many vector loads;
//! 3. the output tiles taken in blocks that fit L2 ([`Plan::block_tiles`]); per block the
//!    input transform `V[k][tile][ci] = Bᵀ d B` (8 channels a vector), the GEMMs
//!    `M[k] = V[k] U[k]` (6 tiles x 16 output channels in registers), the output transform
//!    `Y = Aᵀ m A`, then the epilogue (folded BatchNorm, residual, ReLU) as `Y` is written
//!    into the `[co, d, h, w]` output.
//!
//! The matrices are the usual ones (Lavin and Gray, "Fast Algorithms for Convolutional
//! Neural Networks", CVPR 2016): for F(2, 3) the points 0, 1, -1, ∞, `Bᵀ = [1 0 -1 0;
//! 0 1 1 0; 0 -1 1 0; 0 1 0 -1]`, `G = [1 0 0; ½ ½ ½; ½ -½ ½; 0 0 1]`, `Aᵀ = [1 1 1 0;
//! 0 1 -1 -1]`, entries 0, ±1 and ±½: against the direct kernel the outputs differ by the
//! sums' rounding (~1e-6 relative); for F(4, 3) the points 0, ±1, ±2, ∞ (matrices at
//! [`input_step`], [`output_step`], [`transform_kernel`]), entries up to 8 and down to 1/24:
//! up to 4e-5 relative per layer, 1.5e-3 px at most on the network's output over Motorcycle
//! (tests and `docs/results/winograd/`).
//!
//! The three primitives (input tile, GEMM tile, output tile) are written once over
//! [`Lanes`], 8 fp32 lanes, and compiled per instruction set: [`portable`] (`[f32; 8]`, any
//! CPU: the tests' second path) and [`avx2`] (`__m256` with FMA). Which one runs and whether
//! Winograd runs at all is [`applies`] ([`crate::kernels::cpu::Conv3dAlgorithm`]).

use std::ops::Range;

use rayon::prelude::*;

use super::{Epilogue, Geometry, SharedMut};
use crate::kernels::cpu::{Conv3dAlgorithm, Isa, Precision};

mod avx2;
mod portable;

/// Channels per vector.
const LANES: usize = 8;
/// Tiles per GEMM micro-kernel tile (rows); with 16 output channels (two vectors) that is
/// 12 accumulators, two weight vectors and one broadcast: 15 of AVX2's 16 registers.
const MR: usize = 6;
/// Bytes of a block's transformed inputs and products together: they stay in L2 (512 KB a
/// core on Zen 1 and 2, 1-2 MB on newer CPUs) between the three stages.
const BLOCK_BYTES: usize = 256 * 1024;

/// Eight fp32 lanes and the operations the three stages use. Implemented per instruction set.
pub(super) trait Lanes: Copy {
    /// All lanes 0.
    fn zero() -> Self;
    /// All lanes `v`.
    fn splat(v: f32) -> Self;
    /// The first 8 values of `s` (panics when `s` is shorter).
    fn load(s: &[f32]) -> Self;
    /// Writes the lanes to the first 8 values of `s` (panics when `s` is shorter).
    fn store(self, s: &mut [f32]);
    /// Lane-wise `self + o`.
    fn add(self, o: Self) -> Self;
    /// Lane-wise `self - o`.
    fn sub(self, o: Self) -> Self;
    /// Lane-wise `self * b + c` (fused where the set has FMA).
    fn mul_add(self, b: Self, c: Self) -> Self;
    /// Lane-wise `self * o`, rounded (never fused: the epilogue's arithmetic is the scalar
    /// one's, [`Epilogue::value`]).
    fn mul(self, o: Self) -> Self;
    /// Lane-wise ReLU that keeps NaN (`v < 0` becomes 0, as [`Epilogue::value`]).
    fn relu(self) -> Self;
    /// The 8 x 8 transpose: lane `j` of output `i` is lane `i` of input `j`.
    fn transpose(rows: [Self; 8]) -> [Self; 8];
    /// Lanes 0-3 from `lo`, 4-7 from `hi` (panics when either is shorter than 4).
    fn load_halves(lo: &[f32], hi: &[f32]) -> Self;
    /// Writes lanes 0-3 to `lo`, 4-7 to `hi` (panics when either is shorter than 4).
    fn store_halves(self, lo: &mut [f32], hi: &mut [f32]);
}

/// Whether Winograd computes `g` with some instruction set: stride 1, a 3x3x3 kernel with
/// padding 1 and dilation 1 (tap offsets -1, 0, 1 on every axis) or a 1x3x3 one (offset 0
/// in depth: a 2-D convolution), also dilated ([`spacing`]), channel counts multiples of 8
/// (PSMNet's are 32 to 128; the 1-channel classifiers take the stencil kernel, the
/// 3-channel first layer im2col).
pub(crate) fn shape_fits(g: &Geometry) -> bool {
    spacing(g).is_some()
        && g.stride == [1; 3]
        && g.ci > 0
        && g.co > 0
        && g.ci.is_multiple_of(LANES)
        && g.co.is_multiple_of(LANES)
        && g.output == g.input
}

/// The spacing `r` of `g`'s taps when they are `-r, 0, r` along h and w and `-r, 0, r` or
/// `0` in depth: 1 for the plain 3x3(x3) convolutions with padding 1; `r > 1` for a 2-D one
/// with dilation and padding `r` (the feature extractor's `layer4`, r = 2) whose height and
/// width `r` divides. Decision: a dilated convolution is `r x r` plain ones, one per phase
/// (the outputs at `(r*y + py, r*x + px)` read only inputs of the same phase, one phase step
/// apart), so [`Plan`] packs one phase's inputs and writes its outputs back in place, and
/// the same F(2x2, 3x3) runs on each (no copies of the input, output or residual).
fn spacing(g: &Geometry) -> Option<usize> {
    let r = *g.offsets[2].last()?;
    let taps = [-r, 0, r];
    if r < 1 || g.offsets[1] != taps || g.offsets[2] != taps {
        return None;
    }
    let r = r as usize;
    let depth = &g.offsets[0];
    match depth.len() {
        3 if r == 1 && *depth == [-1, 0, 1] => Some(1),
        1 if depth[0] == 0 && g.input[1].is_multiple_of(r) && g.input[2].is_multiple_of(r) => {
            Some(r)
        }
        _ => None,
    }
}

/// Whether [`conv3d_forward_winograd`] runs `g` here: it fits ([`shape_fits`]) and
/// [`takes`] its kind.
pub(crate) fn applies(g: &Geometry) -> bool {
    shape_fits(g) && takes(g.offsets[0].len() == 3, g.ci)
}

/// Whether a fitting convolution, 3x3x3 (`three_d`) or 2-D with `ci` input channels, runs
/// Winograd now: the convolutions run fp32, [`Conv3dAlgorithm::current`] chooses Winograd
/// for [`Isa::current`], and under `Auto` it [`pays`]. Also what `bench` counts as executed.
pub(crate) fn takes(three_d: bool, ci: usize) -> bool {
    let algorithm = Conv3dAlgorithm::current();
    Precision::current() == Precision::Fp32
        && algorithm.runs_winograd(Isa::current())
        && (algorithm != Conv3dAlgorithm::Auto || pays(three_d, ci))
}

/// Whether `Auto` takes Winograd for a shape that fits: every 3x3x3 one, and the 2-D ones
/// with at least [`MIN_CHANNELS_2D`] input channels. Decision: on the feature extractor's
/// 32-channel layer (128x256, both views) F(2x2, 3x3) ran 0.97-1.08x the direct kernel's
/// time and F(4x4, 3x3) 0.88-0.96x (64 and more channels: 0.54-0.68x; AMD EPYC Zen 1, AVX2,
/// 2026-12-22, `docs/results/winograd/layers.txt`): no clear gain, so the direct kernel
/// stays there. `--conv3d winograd` runs it there too.
pub(crate) fn pays(three_d: bool, ci: usize) -> bool {
    three_d || ci >= MIN_CHANNELS_2D
}

/// Fewest input channels of a 2-D convolution `Auto` runs by Winograd ([`pays`]).
const MIN_CHANNELS_2D: usize = 64;

/// The Winograd tile: F(2, 3) along each axis (2 outputs from 4 inputs: 64 products per
/// 2x2x2 outputs and channel pair, 16 per 2x2 in 2-D) or F(4, 3) (4 from 6: 216 per 4x4x4,
/// 36 per 4x4: 8x and 4x fewer than direct, against 3.4x and 2.25x).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Tile {
    /// F(2, 3).
    F2,
    /// F(4, 3).
    F4,
}

impl Tile {
    /// Outputs per tile along an axis.
    pub(crate) fn outputs(self) -> usize {
        match self {
            Self::F2 => 2,
            Self::F4 => 4,
        }
    }

    /// The tile `g` runs in ([`Tile::for_extent`]).
    pub(crate) fn for_shape(g: &Geometry) -> Self {
        let r = spacing(g).unwrap_or(1);
        let [d, h, w] = g.output;
        Self::for_extent(g.offsets[0].len() == 3, g.n * r * r, [d, h / r, w / r])
    }

    /// The tile for `items` convolutions (batch items times phases) of extent `dims`, 3x3x3
    /// (`three_d`) or 1x3x3: F(4, 3) when that makes at least [`MIN_F4_TILES`] tiles, else
    /// F(2, 3). Decision: the kernel transform (216 values per channel pair for F(4, 3) in
    /// 3-D, 3.4x F(2, 3)'s) is made once per call, and F(4, 3) wastes the cut tiles at the
    /// edges; on the hourglass's 1/16 volume of a 256x512 frame (96 tiles) F(4, 3) took
    /// 1.09-1.11x the direct kernel's time where F(2, 3) took 0.74x; with 360 tiles (the
    /// same layer at 384x1248) 0.54-0.63x against 0.67-0.79x, on the larger 3-D layers
    /// 0.37-0.44x against 0.62-0.74x (AMD EPYC Zen 1, AVX2, 2026-12-22,
    /// `docs/results/winograd/layers.txt`).
    pub(crate) fn for_extent(three_d: bool, items: usize, dims: [usize; 3]) -> Self {
        let depth = if three_d {
            dims[0].div_ceil(4)
        } else {
            dims[0]
        };
        let tiles = items * depth * dims[1].div_ceil(4) * dims[2].div_ceil(4);
        if tiles >= MIN_F4_TILES {
            Self::F4
        } else {
            Self::F2
        }
    }

    /// The multiplications of one (input, output channel) pair over `dims` in this tile:
    /// transformed values per tile times tiles (`bench`'s executed count).
    #[cfg_attr(not(feature = "cli"), allow(dead_code))] // `bench` (the CLI) counts with it
    pub(crate) fn products(self, three_d: bool, dims: [usize; 3]) -> usize {
        let (m, t) = (self.outputs(), self.outputs() + 2);
        let (depth, kd) = if three_d {
            (dims[0].div_ceil(m), t)
        } else {
            (dims[0], 1)
        };
        depth * dims[1].div_ceil(m) * dims[2].div_ceil(m) * kd * t * t
    }
}

/// Fewest tiles of a call that [`Tile::for_extent`] runs in F(4, 3).
const MIN_F4_TILES: usize = 192;

/// `conv3d(x, w)` (then `epi`) for `g` by Winograd with the widest primitives
/// [`Isa::current`] has.
pub(crate) fn conv3d_forward_winograd(
    g: &Geometry,
    x: &[f32],
    w: &[f32],
    epi: Option<&Epilogue<'_>>,
) -> Vec<f32> {
    conv3d_forward_winograd_with(Isa::current(), g, x, w, epi)
}

/// [`conv3d_forward_winograd`] with the primitives of `isa` ([`Isa::Portable`]: plain Rust;
/// any wider set: AVX2, which must be present) in the tiles [`Tile::for_shape`] picks.
pub(crate) fn conv3d_forward_winograd_with(
    isa: Isa,
    g: &Geometry,
    x: &[f32],
    w: &[f32],
    epi: Option<&Epilogue<'_>>,
) -> Vec<f32> {
    conv3d_forward_winograd_tile(isa, Tile::for_shape(g), g, x, w, epi)
}

/// [`conv3d_forward_winograd_with`] in tiles of `tile`.
pub(crate) fn conv3d_forward_winograd_tile(
    isa: Isa,
    tile: Tile,
    g: &Geometry,
    x: &[f32],
    w: &[f32],
    epi: Option<&Epilogue<'_>>,
) -> Vec<f32> {
    assert!(shape_fits(g), "Winograd does not fit {g:?}");
    assert_eq!(x.len(), g.n * g.ci * g.in_len(), "input length");
    assert_eq!(w.len(), g.co * g.ci * g.taps(), "kernel length");
    let r = spacing(g).expect("shape_fits");
    let u = transform_kernel(g, tile, w);
    let (co, out_len) = (g.co, g.out_len());
    // Not zeroed: every element is written below (each output position lies in one tile
    // of one phase), and zeroing it first cost a pass over the output.
    let total = g.n * co * out_len;
    let mut out: Vec<f32> = Vec::with_capacity(total);
    // In the tests the elements start as NaN, so that one left unwritten fails them.
    #[cfg(test)]
    out.spare_capacity_mut()[..total].fill(std::mem::MaybeUninit::new(f32::NAN));
    // The one dispatch on the instruction set: its packing and its blocks.
    let (slab, block): (SlabFn, BlockFn) = match isa {
        Isa::Portable => (portable::pack_slab, portable::block),
        _ => (avx2::pack_slab, avx2::block),
    };
    for n in 0..g.n {
        // SAFETY: `n * co * out_len < total`, within the allocation.
        let dst = SharedMut(unsafe { out.as_mut_ptr().add(n * co * out_len) });
        for phase in 0..r * r {
            let plan = Plan::new(g, tile, r, [phase / r, phase % r]);
            let grid = pack_input(
                &plan,
                &x[n * g.ci * g.in_len()..][..g.ci * g.in_len()],
                slab,
            );
            let blocks = plan.tiles.div_ceil(plan.block_tiles);
            (0..blocks).into_par_iter().for_each_init(
                || Scratch::new(&plan),
                |s, b| {
                    let tiles = b * plan.block_tiles..((b + 1) * plan.block_tiles).min(plan.tiles);
                    block(&plan, &grid, &u, tiles, s, &Out { dst, n, epi });
                },
            );
        }
    }
    // SAFETY: the writes above went to every one of the `total` elements: the tiles of a
    // phase cover its `dims` (`tile_dims` rounds up, positions past an extent are skipped,
    // not left out), the phases together cover the whole extents, and every batch item ran.
    unsafe { out.set_len(total) };
    out
}

/// The tiling of one convolution: sizes of the output, of the tile grid and of the padded
/// channel-last input grid, and the tiles per block.
pub(super) struct Plan {
    /// Outputs per tile along h and w (and d for a 3x3x3 kernel): 2 for F(2, 3), 4 for
    /// F(4, 3) ([`Tile`]).
    m: usize,
    /// Inputs per tile along h and w: `m + 2`.
    t: usize,
    /// Inputs per tile in depth: `t` for a 3x3x3 kernel, 1 for a 1x3x3 one (no transform in
    /// depth, one output per tile).
    kd: usize,
    /// Input (= output) extents (d, h, w) of the phase this plan computes: the whole
    /// convolution's for spacing 1, `1/r` of its h and w for a dilated one ([`spacing`]).
    dims: [usize; 3],
    /// The whole convolution's extents (d, h, w), which [`pack_input`] reads and
    /// [`write_block`] writes.
    full: [usize; 3],
    /// Tap spacing `r` ([`spacing`]) and the phase `(py, px)`: phase coordinate `(y, x)` is
    /// full coordinate `(r*y + py, r*x + px)`.
    spacing: usize,
    phase: [usize; 2],
    /// Tiles per axis (each `m` outputs, the last one cut where `m` does not divide the
    /// extent).
    tile_dims: [usize; 3],
    /// All tiles of one batch item.
    tiles: usize,
    /// Input and output channels.
    ci: usize,
    co: usize,
    /// Padded grid extents: `m * tiles + 2` per axis (in depth `tiles` for a 1x3x3 kernel).
    grid_dims: [usize; 3],
    /// Tiles per block.
    block_tiles: usize,
}

impl Plan {
    /// The plan of phase `phase` of `g` with tap spacing `r` ([`spacing`]) in tiles of
    /// `tile`.
    fn new(g: &Geometry, tile: Tile, r: usize, phase: [usize; 2]) -> Self {
        let full = g.output;
        let dims = [full[0], full[1] / r, full[2] / r];
        let m = tile.outputs();
        let t = m + 2;
        let kd = if g.offsets[0].len() == 3 { t } else { 1 };
        let md = if kd == 1 { 1 } else { m };
        let tile_dims = [
            dims[0].div_ceil(md),
            dims[1].div_ceil(m),
            dims[2].div_ceil(m),
        ];
        let per_tile = kd * t * t * (g.ci + g.co) * 4;
        let block_tiles = (BLOCK_BYTES / per_tile / MR).max(1) * MR;
        let [td, th, tw] = tile_dims;
        Self {
            m,
            t,
            kd,
            dims,
            full,
            spacing: r,
            phase,
            tile_dims,
            tiles: tile_dims.iter().product(),
            ci: g.ci,
            co: g.co,
            grid_dims: [md * td + kd - md, m * th + 2, m * tw + 2],
            block_tiles,
        }
    }

    /// Outputs per tile in depth: `m`, or 1 for a 1x3x3 kernel.
    fn outputs_in_depth(&self) -> usize {
        if self.kd == 1 {
            1
        } else {
            self.m
        }
    }

    /// Transformed values per tile.
    fn values(&self) -> usize {
        self.kd * self.t * self.t
    }

    /// Outputs per tile.
    fn outputs(&self) -> usize {
        self.outputs_in_depth() * self.m * self.m
    }

    /// Padding before the input in depth: 1 for a 3x3x3 kernel, 0 for a 1x3x3 one.
    fn depth_padding(&self) -> usize {
        usize::from(self.kd > 1)
    }

    /// Floats between grid rows (one step in h) and planes (one step in d).
    fn grid_strides(&self) -> (usize, usize) {
        let [_, hp, wp] = self.grid_dims;
        (wp * LANES, hp * wp * LANES)
    }

    /// Floats per 8-channel block of the grid.
    fn channel_block_len(&self) -> usize {
        self.grid_dims.iter().product::<usize>() * LANES
    }

    /// Tile `t`'s coordinates in the tile grid.
    fn tile_coords(&self, t: usize) -> [usize; 3] {
        let [_, th, tw] = self.tile_dims;
        [t / (th * tw), (t / tw) % th, t % tw]
    }

    /// Grid index (in floats, within one 8-channel block) of tile `t`'s first input.
    fn tile_origin(&self, t: usize) -> usize {
        let [a, b, c] = self.tile_coords(t);
        let (row, plane) = self.grid_strides();
        self.outputs_in_depth() * a * plane + self.m * (b * row + c * LANES)
    }
}

/// One block's transformed inputs `v[k][tile][ci]`, products `m[k][tile][co]` and outputs
/// `y[tile][position][co]`: per rayon task, reused across its blocks.
pub(super) struct Scratch {
    v: Vec<f32>,
    m: Vec<f32>,
    y: Vec<f32>,
}

impl Scratch {
    fn new(p: &Plan) -> Self {
        Self {
            v: vec![0.0; p.values() * p.block_tiles * p.ci],
            m: vec![0.0; p.values() * p.block_tiles * p.co],
            y: vec![0.0; p.block_tiles * p.outputs() * p.co],
        }
    }
}

/// Where a block's outputs go: batch item `n` of the output at `dst` (`[n, co, d, h, w]`),
/// through the epilogue `epi` when given.
pub(super) struct Out<'a> {
    dst: SharedMut,
    n: usize,
    epi: Option<&'a Epilogue<'a>>,
}

/// The three stages for the tiles `tiles`, with the primitives of `L`, then their outputs
/// written ([`write_block`]): the per-set entry points ([`portable::block`],
/// [`avx2::block`]) compile this body for their set.
#[inline(always)]
fn block_with<L: Lanes>(
    p: &Plan,
    grid: &[f32],
    u: &[f32],
    tiles: Range<usize>,
    s: &mut Scratch,
    out: &Out<'_>,
) {
    let (count, first) = (tiles.len(), tiles.start);
    match (p.t, p.kd) {
        (4, 4) => block_kd::<L, 4, 4, 64>(p, grid, u, count, first, s),
        (4, _) => block_kd::<L, 1, 4, 16>(p, grid, u, count, first, s),
        (_, 1) => block_kd::<L, 1, 6, 36>(p, grid, u, count, first, s),
        _ => block_kd::<L, 6, 6, 216>(p, grid, u, count, first, s),
    }
    write_block::<L>(p, s, tiles, out);
}

/// [`block_with`] for `T` inputs per tile along h and w (4 or 6), `KD` in depth (`T` or 1)
/// and `K = KD * T * T` transformed values: constants for the compiler.
#[inline(always)]
fn block_kd<L: Lanes, const KD: usize, const T: usize, const K: usize>(
    p: &Plan,
    grid: &[f32],
    u: &[f32],
    count: usize,
    first: usize,
    s: &mut Scratch,
) {
    let (ci, co, bt) = (p.ci, p.co, p.block_tiles);
    let (row, plane) = p.grid_strides();
    let cblock = p.channel_block_len();
    for j in 0..count {
        let origin = p.tile_origin(first + j);
        for cb in 0..ci / LANES {
            let src = &grid[cb * cblock + origin..];
            let dst = &mut s.v[j * ci + cb * LANES..];
            input_tile::<L, KD, T, K>(src, row, plane, dst, bt * ci);
        }
    }
    for k in 0..K {
        let v = &s.v[k * bt * ci..][..count * ci];
        let uk = &u[k * ci * co..][..ci * co];
        let m = &mut s.m[k * bt * co..][..count * co];
        gemm::<L>(v, uk, m, count, ci, co);
    }
    let outputs = p.outputs();
    for j in 0..count {
        for ob in 0..co / LANES {
            let (at, to) = (j * co + ob * LANES, j * outputs * co + ob * LANES);
            output_tile::<L, KD, T, K>(&s.m[at..], bt * co, &mut s.y[to..], co);
        }
    }
}

/// Indices `f(0) .. f(T-1)` of one line of a tile (the rest 0, unused).
#[inline(always)]
fn line<const T: usize>(f: impl Fn(usize) -> usize) -> [usize; 6] {
    std::array::from_fn(|q| if q < T { f(q) } else { 0 })
}

/// `Bᵀ` on the `T` values at indices `i`, in place. F(2, 3): `[d0 - d2, d1 + d2, d2 - d1,
/// d1 - d3]`. F(4, 3), `Bᵀ = [4 0 -5 0 1 0; 0 -4 -4 1 1 0; 0 4 -4 -1 1 0; 0 -2 -1 2 1 0;
/// 0 2 -1 -2 1 0; 0 4 0 -5 0 1]`, through the shared terms `d4 - 4 d2`, `d3 - 4 d1`,
/// `d4 - d2` and `d3 - d1`.
#[inline(always)]
fn input_step<L: Lanes, const T: usize, const K: usize>(d: &mut [L; K], i: [usize; 6]) {
    if T == 4 {
        let (a, b, c, e) = (d[i[0]], d[i[1]], d[i[2]], d[i[3]]);
        d[i[0]] = a.sub(c);
        d[i[1]] = b.add(c);
        d[i[2]] = c.sub(b);
        d[i[3]] = b.sub(e);
    } else {
        let x: [L; 6] = std::array::from_fn(|q| d[i[q]]);
        let (four, five, two) = (L::splat(4.0), L::splat(-5.0), L::splat(2.0));
        let t0 = x[2].mul_add(L::splat(-4.0), x[4]);
        let t1 = x[1].mul_add(L::splat(-4.0), x[3]);
        let (t2, t3) = (x[4].sub(x[2]), x[3].sub(x[1]));
        d[i[0]] = x[0].mul_add(four, x[2].mul_add(five, x[4]));
        d[i[1]] = t0.add(t1);
        d[i[2]] = t0.sub(t1);
        d[i[3]] = t3.mul_add(two, t2);
        d[i[4]] = t2.sub(t3.add(t3));
        d[i[5]] = x[1].mul_add(four, x[3].mul_add(five, x[5]));
    }
}

/// The input transform of one tile for 8 channels: the KD x T x T vectors from `src` (grid
/// rows `row` and planes `plane` floats apart), `Bᵀ` along w, h and (KD = T) d, value
/// `k = (z*T + y)*T + x` written to `dst[k * kstride ..]`.
#[inline(always)]
fn input_tile<L: Lanes, const KD: usize, const T: usize, const K: usize>(
    src: &[f32],
    row: usize,
    plane: usize,
    dst: &mut [f32],
    kstride: usize,
) {
    let mut d = [L::zero(); K];
    for z in 0..KD {
        for y in 0..T {
            let r = &src[z * plane + y * row..][..T * LANES];
            let i = (z * T + y) * T;
            for x in 0..T {
                d[i + x] = L::load(&r[x * LANES..]);
            }
            input_step::<L, T, K>(&mut d, line::<T>(|q| i + q));
        }
    }
    for z in 0..KD {
        for x in 0..T {
            input_step::<L, T, K>(&mut d, line::<T>(|q| (z * T + q) * T + x));
        }
    }
    if KD > 1 {
        for y in 0..T {
            for x in 0..T {
                input_step::<L, T, K>(&mut d, line::<T>(|q| (q * T + y) * T + x));
            }
        }
    }
    for (k, v) in d.iter().enumerate() {
        v.store(&mut dst[k * kstride..]);
    }
}

/// `Aᵀ` on the `T` values at indices `i`, the `T - 2` results written to the first indices.
/// F(2, 3): `[m0 + m1 + m2, m1 - m2 - m3]`. F(4, 3), `Aᵀ = [1 1 1 1 1 0; 0 1 -1 2 -2 0;
/// 0 1 1 4 4 0; 0 1 -1 8 -8 1]`, through `m1 ± m2` and `m3 ± m4`.
#[inline(always)]
fn output_step<L: Lanes, const T: usize, const K: usize>(d: &mut [L; K], i: [usize; 6]) {
    if T == 4 {
        let (a, b, c, e) = (d[i[0]], d[i[1]], d[i[2]], d[i[3]]);
        d[i[0]] = a.add(b).add(c);
        d[i[1]] = b.sub(c).sub(e);
    } else {
        let x: [L; 6] = std::array::from_fn(|q| d[i[q]]);
        let (a, b) = (x[1].add(x[2]), x[1].sub(x[2]));
        let (c, e) = (x[3].add(x[4]), x[3].sub(x[4]));
        d[i[0]] = x[0].add(a).add(c);
        d[i[1]] = e.mul_add(L::splat(2.0), b);
        d[i[2]] = c.mul_add(L::splat(4.0), a);
        d[i[3]] = e.mul_add(L::splat(8.0), b).add(x[5]);
    }
}

/// The output transform of one tile for 8 output channels: the K products from
/// `m[k * kstride ..]`, `Aᵀ` along w, h and (KD = T) d, output `(z, y, x)` of the M x M x M
/// block (1 x M x M for KD = 1; M = T - 2) written to `y[((z*M + y)*M + x) * pos_stride ..]`.
#[inline(always)]
fn output_tile<L: Lanes, const KD: usize, const T: usize, const K: usize>(
    m: &[f32],
    kstride: usize,
    out: &mut [f32],
    pos_stride: usize,
) {
    let mo = T - 2;
    let md = if KD > 1 { mo } else { 1 };
    let mut d = [L::zero(); K];
    for (k, v) in d.iter_mut().enumerate() {
        *v = L::load(&m[k * kstride..]);
    }
    for z in 0..KD {
        for y in 0..T {
            let i = (z * T + y) * T;
            output_step::<L, T, K>(&mut d, line::<T>(|q| i + q));
        }
    }
    for z in 0..KD {
        for x in 0..mo {
            output_step::<L, T, K>(&mut d, line::<T>(|q| (z * T + q) * T + x));
        }
    }
    if KD > 1 {
        for y in 0..mo {
            for x in 0..mo {
                output_step::<L, T, K>(&mut d, line::<T>(|q| (q * T + y) * T + x));
            }
        }
    }
    for z in 0..md {
        for y in 0..mo {
            for x in 0..mo {
                let v = d[(z * T + y) * T + x];
                v.store(&mut out[((z * mo + y) * mo + x) * pos_stride..]);
            }
        }
    }
}

/// `m[rows][co] = v[rows][ci] · u[ci][co]` in micro-tiles of up to [`MR`] rows x 16 columns.
#[inline(always)]
fn gemm<L: Lanes>(v: &[f32], u: &[f32], m: &mut [f32], rows: usize, ci: usize, co: usize) {
    let mut r0 = 0;
    while r0 < rows {
        let nr = (rows - r0).min(MR);
        let (vr, mr) = (&v[r0 * ci..][..nr * ci], &mut m[r0 * co..][..nr * co]);
        let mut j = 0;
        while j < co {
            if co - j >= 2 * LANES {
                gemm_rows::<L, 2>(nr, vr, u, mr, ci, co, j);
                j += 2 * LANES;
            } else {
                gemm_rows::<L, 1>(nr, vr, u, mr, ci, co, j);
                j += LANES;
            }
        }
        r0 += nr;
    }
}

/// [`gemm_tile`] for `nr` (1 to [`MR`]) rows, a constant for the compiler.
#[inline(always)]
fn gemm_rows<L: Lanes, const C: usize>(
    nr: usize,
    v: &[f32],
    u: &[f32],
    m: &mut [f32],
    ci: usize,
    co: usize,
    j: usize,
) {
    match nr {
        6 => gemm_tile::<L, 6, C>(v, u, m, ci, co, j),
        5 => gemm_tile::<L, 5, C>(v, u, m, ci, co, j),
        4 => gemm_tile::<L, 4, C>(v, u, m, ci, co, j),
        3 => gemm_tile::<L, 3, C>(v, u, m, ci, co, j),
        2 => gemm_tile::<L, 2, C>(v, u, m, ci, co, j),
        _ => gemm_tile::<L, 1, C>(v, u, m, ci, co, j),
    }
}

/// Columns `j .. j + 8C` of `R` rows of `m = v · u`, the `R x C` accumulators in registers
/// over the whole `ci` reduction.
#[inline(always)]
fn gemm_tile<L: Lanes, const R: usize, const C: usize>(
    v: &[f32],
    u: &[f32],
    m: &mut [f32],
    ci: usize,
    co: usize,
    j: usize,
) {
    let mut acc = [[L::zero(); C]; R];
    let v = &v[..R * ci];
    for c in 0..ci {
        let ur = &u[c * co + j..][..C * LANES];
        let us: [L; C] = std::array::from_fn(|q| L::load(&ur[q * LANES..]));
        for (r, row) in acc.iter_mut().enumerate() {
            // SAFETY: r < R and c < ci, so r * ci + c < R * ci = v.len() (sliced above).
            // Unchecked because the six bounds checks a step, with the six row pointers
            // they need, spilled the micro-kernel's registers to the stack.
            let b = L::splat(unsafe { *v.get_unchecked(r * ci + c) });
            for (a, &uq) in row.iter_mut().zip(&us) {
                *a = b.mul_add(uq, *a);
            }
        }
    }
    for (r, a) in acc.iter().enumerate() {
        for (q, v) in a.iter().enumerate() {
            v.store(&mut m[r * co + j + q * LANES..]);
        }
    }
}

/// `U[k][ci][co]`: each 3x3x3 kernel `g` as `G g Gᵀ` along w, h and d (T x T x T values
/// for tiles of `T - 2` outputs, `k = (z*T + y)*T + x`); a 1x3x3 one along w and h only
/// (T x T values, `k = y*T + x`). F(2, 3): `G = [1 0 0; ½ ½ ½; ½ -½ ½; 0 0 1]`; F(4, 3):
/// `G = [¼ 0 0; -⅙ -⅙ -⅙; -⅙ ⅙ -⅙; 1/24 1/12 ⅙; 1/24 -1/12 ⅙; 0 0 1]`.
fn transform_kernel(g: &Geometry, tile: Tile, w: &[f32]) -> Vec<f32> {
    let (ci, co) = (g.ci, g.co);
    let t = tile.outputs() + 2;
    // Kernel taps and transformed values in depth: 3 -> T, or 1 -> 1 (no transform).
    let depth = g.offsets[0].len();
    let kd = if depth == 3 { t } else { 1 };
    // `G` on three taps, lane by lane: lane `l` is output channel `o + l`'s kernel (the
    // scalar arithmetic per lane, so the values do not depend on the grouping).
    type Taps = [f32; LANES];
    use std::array::from_fn as lanes;
    let gt = |a: [Taps; 3]| -> [Taps; 6] {
        let [a0, a1, a2] = a;
        if t == 4 {
            [
                a0,
                lanes(|l| 0.5 * (a0[l] + a1[l] + a2[l])),
                lanes(|l| 0.5 * (a0[l] - a1[l] + a2[l])),
                a2,
                [0.0; LANES],
                [0.0; LANES],
            ]
        } else {
            [
                lanes(|l| a0[l] / 4.0),
                lanes(|l| -(a0[l] + a1[l] + a2[l]) / 6.0),
                lanes(|l| -(a0[l] - a1[l] + a2[l]) / 6.0),
                lanes(|l| a0[l] / 24.0 + a1[l] / 12.0 + a2[l] / 6.0),
                lanes(|l| a0[l] / 24.0 - a1[l] / 12.0 + a2[l] / 6.0),
                a2,
            ]
        }
    };
    // Decision: in parallel over the input channels, 8 output channels at a time (their
    // values side by side, as `u` holds them), each task writing its channel's rows
    // `u[k][c][..]`. One kernel after another, value by value over all input channels, as
    // before, every value went to a line evicted since: 0.2 s of a guided 256x512 frame's
    // 1.9 s (2-core AVX2 EPYC, 2026-12-23), for arithmetic of a few milliseconds.
    let values = kd * t * t;
    let total = values * ci * co;
    let mut u: Vec<f32> = Vec::with_capacity(total);
    let dst = SharedMut(u.as_mut_ptr());
    (0..ci).into_par_iter().for_each(|c| {
        for o in (0..co).step_by(LANES) {
            let tap = |i: usize| lanes(|l| w[((o + l) * ci + c) * depth * 9 + i]);
            // Along w, then h, per depth tap: v[z][y][x], 3 x 3 -> T x T.
            let mut v = [[[[0f32; LANES]; 6]; 6]; 3];
            for (z, plane) in v.iter_mut().enumerate().take(depth) {
                let rows: [[Taps; 6]; 3] = std::array::from_fn(|h| {
                    let i = (z * 3 + h) * 3;
                    gt([tap(i), tap(i + 1), tap(i + 2)])
                });
                for x in 0..t {
                    let col = gt([rows[0][x], rows[1][x], rows[2][x]]);
                    for (y, row) in plane.iter_mut().enumerate().take(t) {
                        row[x] = col[y];
                    }
                }
            }
            // Then along d (3x3x3 kernels only).
            for (y, x) in (0..t).flat_map(|y| (0..t).map(move |x| (y, x))) {
                let col = if depth == 3 {
                    gt([v[0][y][x], v[1][y][x], v[2][y][x]])
                } else {
                    [v[0][y][x]; 6]
                };
                for (z, value) in col.iter().enumerate().take(kd) {
                    let i = (((z * t + y) * t + x) * ci + c) * co + o;
                    // SAFETY: o + LANES <= co (co is a multiple of LANES, shape_fits), so
                    // i + LANES <= values * ci * co = total, the capacity; this task alone
                    // writes the indices of input channel c.
                    unsafe {
                        std::ptr::copy_nonoverlapping(value.as_ptr(), dst.get().add(i), LANES)
                    };
                }
            }
        }
    });
    // SAFETY: every index was written above: each (k, c, 8 output channels) once, by task c.
    unsafe { u.set_len(total) };
    u
}

/// One instruction set's [`pack_slab_with`]: slab `slab` of the grid from `x`.
type SlabFn = fn(&Plan, &[f32], usize, &mut [f32]);

/// One instruction set's [`block_with`]: the tiles `tiles` computed and written.
type BlockFn = fn(&Plan, &[f32], &[f32], Range<usize>, &mut Scratch, &Out<'_>);

/// The plan's phase of one batch item `x` (`[ci, d, h, w]`, the whole extents) as the
/// zero-padded channel-last grid `[ci/8][Dp][Hp][Wp][8]`, grid coordinate `e` holding phase
/// coordinate `e - 1` along h and w, and along d for a 3x3x3 kernel (`e` for a 1x3x3 one):
/// one `[Hp][Wp][8]` slab a task, by `slab` ([`pack_slab_with`] of the set).
fn pack_input(p: &Plan, x: &[f32], slab: SlabFn) -> Vec<f32> {
    let [_, hp, wp] = p.grid_dims;
    crate::kernels::par_zeroed(
        (p.ci / LANES) * p.channel_block_len(),
        hp * wp * LANES,
        |i, dst| slab(p, x, i, dst),
    )
}

/// Slab `slab` (channel block `slab / Dp`, grid plane `slab % Dp`) of [`pack_input`]'s grid
/// into `dst` (zeroed: the padding stays 0). **Decision**: undilated rows go 8 positions
/// at a time, 8 channels' runs transposed into 8 channel vectors ([`Lanes::transpose`]),
/// the rest value by value.
#[inline(always)]
fn pack_slab_with<L: Lanes>(p: &Plan, x: &[f32], slab: usize, dst: &mut [f32]) {
    let [d, h, w] = p.dims;
    let [_, fh, fw] = p.full;
    let (r, [py, px]) = (p.spacing, p.phase);
    let [dp, _, wp] = p.grid_dims;
    let pd = p.depth_padding();
    let (cb, z) = (slab / dp, slab % dp);
    if z < pd || z - pd >= d {
        return;
    }
    let plane = |l: usize| &x[((cb * LANES + l) * d + z - pd) * fh * fw..][..fh * fw];
    let planes: [&[f32]; LANES] = std::array::from_fn(plane);
    for yy in 0..h {
        let row = &mut dst[((yy + 1) * wp + 1) * LANES..][..w * LANES];
        let lines: [&[f32]; LANES] =
            std::array::from_fn(|l| &planes[l][(r * yy + py) * fw..][..fw]);
        let mut xx = 0;
        if r == 1 {
            while xx + LANES <= w {
                let runs: [L; 8] = std::array::from_fn(|l| L::load(&lines[l][xx..]));
                for (k, v) in L::transpose(runs).into_iter().enumerate() {
                    v.store(&mut row[(xx + k) * LANES..]);
                }
                xx += LANES;
            }
        }
        for xx in xx..w {
            for (l, line) in lines.iter().enumerate() {
                row[xx * LANES + l] = line[r * xx + px];
            }
        }
    }
}

/// Writes the block's outputs `s.y` (tiles `tiles`) into the output `[co, d, h, w]` of
/// `out` (the whole extents, at the plan's phase positions), through its epilogue when given.
///
/// **Decision**: whole F(4, 3) tiles of an undilated convolution go 8 channels x 8 outputs
/// at a time: eight vectors of `s.y` (8 positions of the tile, 8 channels each) transposed
/// into one vector per channel, two rows of 4 consecutive outputs, the epilogue applied to
/// the vector (the same rounded multiply and adds as [`Epilogue::value`], so the outputs are
/// the same bits) and stored as two halves. Tiles cut by an extent, F(2, 3) tiles and the
/// phases of a dilated convolution take [`write_values`], value by value. Measured on the
/// 2-core AVX2 EPYC, 2026-12-22: the value-by-value write was 10 % of a guided 256x512 frame.
#[inline(always)]
fn write_block<L: Lanes>(p: &Plan, s: &Scratch, tiles: Range<usize>, out: &Out<'_>) {
    let [d, h, w] = p.dims;
    let (co, outputs, md) = (p.co, p.outputs(), p.outputs_in_depth());
    if p.m != 4 || p.spacing != 1 {
        return write_values(p, s, tiles, 0, out);
    }
    let len = d * h * w;
    for (j, t) in tiles.clone().enumerate() {
        let [a, b, c] = p.tile_coords(t);
        let (z0, y0, x0) = (md * a, 4 * b, 4 * c);
        if z0 + md > d || y0 + 4 > h || x0 + 4 > w {
            write_values(p, s, t..t + 1, j, out);
            continue;
        }
        // Positions `8 q .. 8 q + 8` of the tile: rows y0 + 2 (q % 2) and the next one of
        // plane z0 + q / 2 (position = (z * 4 + y) * 4 + x within the tile).
        for q in 0..outputs / 8 {
            let (z, y) = (z0 + q / 2, y0 + 2 * (q % 2));
            let at = (z * h + y) * w + x0;
            let first = (j * outputs + 8 * q) * co;
            for ob in 0..co / LANES {
                let rows: [L; 8] =
                    std::array::from_fn(|k| L::load(&s.y[first + k * co + ob * LANES..]));
                let channels = L::transpose(rows);
                for (l, mut v) in channels.into_iter().enumerate() {
                    let o = ob * LANES + l;
                    if let Some(e) = out.epi {
                        v = v.mul(L::splat(e.scale[o])).add(L::splat(e.shift[o]));
                        if let Some(r) = e.residual {
                            let r = &r[(out.n * co + o) * len + at..];
                            v = v.add(L::load_halves(&r[..4], &r[w..w + 4]));
                        }
                        if e.relu {
                            v = v.relu();
                        }
                    }
                    // SAFETY: `out.dst` points at this batch item's `co * len` outputs;
                    // `o * len + at + w + 4 <= co * len` (o < co, rows y and y + 1 < h,
                    // x0 + 4 <= w: the tile is whole). The two runs of 4 belong to this
                    // tile alone and each tile to one block, so no other task touches them
                    // while these slices live.
                    let (lo, hi) = unsafe {
                        let base = out.dst.get().add(o * len + at);
                        (
                            std::slice::from_raw_parts_mut(base, 4),
                            std::slice::from_raw_parts_mut(base.add(w), 4),
                        )
                    };
                    v.store_halves(lo, hi);
                }
            }
        }
    }
}

/// [`write_block`] value by value for the tiles `tiles`, whose outputs start at tile row
/// `row` of `s.y`: channel by channel, so that consecutive tiles of a row write consecutive
/// outputs (tile by tile, all channels at once, each tile wrote 8 bytes into each of 4 x co
/// rows: 3x slower); positions past an odd extent are dropped.
fn write_values(p: &Plan, s: &Scratch, tiles: Range<usize>, row: usize, out: &Out<'_>) {
    let [d, h, w] = p.dims;
    let [_, fh, fw] = p.full;
    let (r, [py, px]) = (p.spacing, p.phase);
    let (co, len, outputs) = (p.co, d * fh * fw, p.outputs());
    let (m, md) = (p.m, p.outputs_in_depth());
    // Each tile's output offsets (`usize::MAX`: past an odd extent) and outputs' rows in `s.y`.
    let mut places = Vec::with_capacity(tiles.len() * outputs);
    for t in tiles {
        let [a, b, c] = p.tile_coords(t);
        for pos in 0..outputs {
            let (z, y, x) = (
                md * a + pos / (m * m),
                m * b + (pos / m) % m,
                m * c + pos % m,
            );
            places.push(if z < d && y < h && x < w {
                (z * fh + r * y + py) * fw + r * x + px
            } else {
                usize::MAX
            });
        }
    }
    for o in 0..co {
        let residual_at = (out.n * co + o) * len;
        for (i, &at) in places.iter().enumerate() {
            if at == usize::MAX {
                continue;
            }
            let v = s.y[(row * outputs + i) * co + o];
            let v = out.epi.map_or(v, |e| e.value(o, residual_at + at, v));
            // SAFETY: `out.dst` points at this batch item's `co * len` outputs, and
            // `o * len + at < co * len` (o < co, at < len: positions past an extent were
            // marked above). Each output position belongs to exactly one tile and each tile
            // to one block (of one phase: the phases run one after another), so no other
            // task writes this element.
            unsafe { *out.dst.get().add(o * len + at) = v };
        }
    }
}

/// Eight rows of `v` (64 values) loaded in halves, transposed and stored in halves: the
/// moves of [`write_block`], for the tests of each set's primitives.
#[cfg(test)]
#[inline(always)]
fn moves<L: Lanes>(v: &[f32]) -> Vec<f32> {
    let rows: [L; 8] = std::array::from_fn(|i| L::load_halves(&v[8 * i..], &v[8 * i + 4..]));
    let mut out = vec![0.0; 64];
    for (i, c) in L::transpose(rows).into_iter().enumerate() {
        let (lo, hi) = out[8 * i..8 * i + 8].split_at_mut(4);
        c.store_halves(lo, hi);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::super::{conv3d_forward, Epilogue, Geometry};
    use super::*;
    use burn::backend::ops::ConvOptions;

    /// A deterministic pseudo-random vector in [-1, 1).
    fn values(len: usize, seed: u64) -> Vec<f32> {
        let mut rng = crate::rng::SplitMix64(seed);
        (0..len)
            .map(|_| (2.0 * crate::rng::unit(&mut rng) - 1.0) as f32)
            .collect()
    }

    /// A 3x3x3 convolution with padding 1, or a 1x3x3 one (padding 0 in depth) when the
    /// input has depth 1.
    fn geometry(x: [usize; 5], co: usize) -> Geometry {
        let kd = if x[2] == 1 { 1 } else { 3 };
        let options = ConvOptions::new([1; 3], [kd / 2, 1, 1], [1; 3], 1);
        Geometry::of_conv(x, [co, x[1], kd, 3, 3], &options).unwrap()
    }

    /// The primitives this CPU can run: plain Rust always, AVX2 where the CPU has it.
    fn isas() -> Vec<Isa> {
        let mut v = vec![Isa::Portable];
        if Isa::detect().has_avx2() {
            v.push(Isa::Avx2);
        } else {
            crate::kernels::cpu::test_skipped(
                "this CPU has no AVX2: the AVX2 Winograd primitives never run here",
            );
        }
        v
    }

    /// Every instruction set of [`isas`] with each tile.
    fn isas_and_tiles() -> Vec<(Isa, Tile)> {
        isas()
            .into_iter()
            .flat_map(|isa| [(isa, Tile::F2), (isa, Tile::F4)])
            .collect()
    }

    /// Largest and mean |Winograd - im2col| allowed, relative to the output's largest
    /// magnitude: rounding only (a wrong tap or transform entry is off by O(1)). F(4, 3)'s
    /// transforms have entries up to 8 and 1/24, so it rounds more.
    fn tolerance(tile: Tile) -> (f32, f32) {
        match tile {
            Tile::F2 => (2e-5, 2e-6),
            Tile::F4 => (2e-4, 2e-5),
        }
    }

    #[test]
    fn winograd_equals_im2col_gemm_on_every_set() {
        // (input [n, ci, d, h, w], co): odd and even extents, one-voxel axes, a block
        // boundary inside a row (w 40: 20 tiles a row), more tiles than a block, 8-wide
        // column remainders (co 8, 24), PSMNet's 64 -> 32 and 64 -> 64; depth 1: the 2-D
        // (1x3x3) form, batch 2, PSMNet's 128 and 320 -> 128 channels.
        for (xs, co) in [
            ([1, 8, 3, 5, 7], 8),
            ([2, 16, 4, 4, 4], 24),
            ([1, 8, 2, 1, 1], 16),
            ([2, 8, 1, 5, 7], 16),
            ([1, 128, 1, 9, 12], 128),
            ([1, 320, 1, 4, 6], 128),
            ([1, 32, 5, 6, 40], 32),
            ([1, 64, 3, 9, 11], 32),
            ([1, 64, 4, 5, 6], 64),
        ] {
            let g = geometry(xs, co);
            assert!(shape_fits(&g), "{g:?}");
            let x = values(g.n * g.ci * g.in_len(), 7);
            let w = values(co * g.ci * g.taps(), 11);
            let want = conv3d_forward(&g, &x, &w);
            let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
            assert!(scale > 1.0, "{xs:?}: degenerate reference");
            for (isa, tile) in isas_and_tiles() {
                let got = conv3d_forward_winograd_tile(isa, tile, &g, &x, &w, None);
                assert_eq!(got.len(), want.len());
                let (max, mean) = diff(&got, &want);
                // Rounding only: a wrong tap, tile or transform entry is off by O(1).
                let (tmax, tmean) = tolerance(tile);
                assert!(
                    max <= tmax * scale && mean <= tmean * scale,
                    "{isa:?} {tile:?} {xs:?} -> {co}: max {max} mean {mean} of {scale}"
                );
            }
        }
    }

    #[test]
    fn dilated_winograd_equals_im2col_gemm_phase_by_phase() {
        // (input, co, dilation): PSMNet's layer4 (dilation 2, 128 channels) at a small
        // size, batch 2 with few channels, dilation 3; each with a residual, BatchNorm and
        // ReLU, which must land on the same output positions as the products.
        for (xs, co, r) in [
            ([1, 128, 1, 6, 10], 128, 2),
            ([2, 16, 1, 8, 4], 8, 2),
            ([1, 8, 1, 9, 6], 16, 3),
        ] {
            let options = ConvOptions::new([1; 3], [0, r, r], [1, r, r], 1);
            let g = Geometry::of_conv(xs, [co, xs[1], 1, 3, 3], &options).unwrap();
            assert!(shape_fits(&g), "{g:?}");
            assert_eq!(spacing(&g), Some(r));
            let x = values(g.n * g.ci * g.in_len(), 13);
            let w = values(co * g.ci * 9, 17);
            let residual = values(g.n * co * g.out_len(), 19);
            let scale: Vec<f32> = (0..co).map(|o| 0.5 + o as f32 / 64.0).collect();
            let shift: Vec<f32> = (0..co).map(|o| o as f32 / 32.0 - 1.0).collect();
            let epi = Epilogue {
                scale: &scale,
                shift: &shift,
                residual: Some(&residual),
                relu: true,
            };
            let mut want = conv3d_forward(&g, &x, &w);
            epi.apply_in_place(&mut want, co, g.out_len());
            let top = want.iter().fold(0f32, |m, v| m.max(v.abs()));
            assert!(top > 1.0, "{xs:?}: degenerate reference");
            for (isa, tile) in isas_and_tiles() {
                let got = conv3d_forward_winograd_tile(isa, tile, &g, &x, &w, Some(&epi));
                assert_eq!(got.len(), want.len());
                let (max, mean) = diff(&got, &want);
                let (tmax, tmean) = tolerance(tile);
                assert!(
                    max <= tmax * top && mean <= tmean * top,
                    "{isa:?} {tile:?} {xs:?} dilation {r}: max {max} mean {mean} of {top}"
                );
            }
        }
    }

    #[test]
    fn winograd_applies_the_epilogue_as_the_direct_kernel_does() {
        // Bit for bit as the epilogue applied afterwards: whole F(4, 3) tiles (the vector
        // write, `write_block`) and tiles cut by every extent (value by value), 3-D and 2-D,
        // with and without a residual, and a NaN in the residual kept through the ReLU.
        for (x, co) in [
            ([2, 8, 3, 4, 5], 16),
            ([1, 8, 9, 8, 13], 16),
            ([1, 16, 4, 12, 8], 8),
            ([2, 8, 1, 9, 16], 24),
        ] {
            let g = geometry(x, co);
            let x = values(g.n * g.ci * g.in_len(), 3);
            let w = values(g.co * g.ci * g.taps(), 5);
            let mut residual = values(g.n * g.co * g.out_len(), 9);
            residual[g.out_len() + 1] = f32::NAN;
            let scale: Vec<f32> = (0..g.co).map(|o| 0.5 + o as f32 / 8.0).collect();
            let shift: Vec<f32> = (0..g.co).map(|o| o as f32 / 4.0 - 2.0).collect();
            for (residual, relu) in [(Some(&residual[..]), true), (None, false), (None, true)] {
                let epi = Epilogue {
                    scale: &scale,
                    shift: &shift,
                    residual,
                    relu,
                };
                for (isa, tile) in isas_and_tiles() {
                    let mut want = conv3d_forward_winograd_tile(isa, tile, &g, &x, &w, None);
                    epi.apply_in_place(&mut want, g.co, g.out_len());
                    let got = conv3d_forward_winograd_tile(isa, tile, &g, &x, &w, Some(&epi));
                    let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
                    assert!(
                        bits(&got) == bits(&want),
                        "{isa:?} {tile:?} {:?} residual {} relu {relu}",
                        g.output,
                        residual.is_some()
                    );
                    assert_eq!(got.contains(&0.0), relu);
                    assert_eq!(got.iter().any(|v| v.is_nan()), residual.is_some());
                }
            }
        }
    }

    #[test]
    fn the_transpose_and_half_moves_of_every_set_equal_the_portable_ones() {
        let rows: [[f32; 8]; 8] =
            std::array::from_fn(|i| std::array::from_fn(|j| (8 * i + j) as f32));
        let flat: Vec<f32> = rows.iter().flatten().copied().collect();
        let want: Vec<f32> = (0..64).map(|k| flat[(k % 8) * 8 + k / 8]).collect();
        assert_eq!(portable::check_moves(&flat), want);
        #[cfg(target_arch = "x86_64")]
        if isas().contains(&Isa::Avx2) {
            assert_eq!(avx2::check_moves(&flat), want);
        }
    }

    #[test]
    fn winograd_takes_only_what_it_computes() {
        let fits = |x: [usize; 5], w: [usize; 5], stride, pad: [usize; 3], dil| {
            let options = ConvOptions::new([stride; 3], pad, [dil; 3], 1);
            shape_fits(&Geometry::of_conv(x, w, &options).unwrap())
        };
        let (x, k) = ([1, 32, 8, 8, 8], [32, 32, 3, 3, 3]);
        assert!(fits(x, k, 1, [1; 3], 1));
        assert!(!fits(x, k, 2, [1; 3], 1), "stride 2");
        assert!(!fits(x, k, 1, [0; 3], 1), "no padding");
        assert!(!fits(x, k, 1, [2; 3], 2), "3-D dilation 2");
        assert!(!fits(x, [1, 32, 3, 3, 3], 1, [1; 3], 1), "one output");
        assert!(
            !fits([1, 3, 8, 8, 8], [32, 3, 3, 3, 3], 1, [1; 3], 1),
            "3 inputs"
        );
        let (x2, k2) = ([1, 32, 1, 8, 8], [32, 32, 1, 3, 3]);
        assert!(fits(x2, k2, 1, [0, 1, 1], 1), "2-D kernel");
        assert!(!fits(x2, k2, 1, [1; 3], 1), "depth padding");
        assert!(!fits(x2, [32, 32, 1, 1, 1], 1, [0; 3], 1), "1x1x1 kernel");
        let dilated = |x: [usize; 5], pad: usize, dil: usize| {
            let options = ConvOptions::new([1; 3], [0, pad, pad], [1, dil, dil], 1);
            shape_fits(&Geometry::of_conv(x, k2, &options).unwrap())
        };
        assert!(dilated(x2, 2, 2), "2-D dilation 2");
        assert!(
            !dilated([1, 32, 1, 8, 7], 2, 2),
            "odd width: phases of two sizes"
        );
        assert!(!dilated(x2, 1, 2), "dilation 2 with padding 1");
        // `auto` leaves the 32-channel 2-D layers to the direct kernel (measured slower).
        let pays_for = |x, w, pad| {
            let options = ConvOptions::new([1; 3], pad, [1; 3], 1);
            let g = Geometry::of_conv(x, w, &options).unwrap();
            pays(g.offsets[0].len() == 3, g.ci)
        };
        assert!(pays_for(x, k, [1; 3]), "3x3x3, 32 channels");
        assert!(!pays_for(x2, k2, [0, 1, 1]), "2-D, 32 channels");
        let (x64, k64) = ([1, 64, 1, 8, 8], [64, 64, 1, 3, 3]);
        assert!(pays_for(x64, k64, [0, 1, 1]), "2-D, 64 channels");
        // The tile: F(4, 3) from 192 tiles a call (hourglass volumes of 256x512 and
        // 384x1248 at 1/16, the 1/4 volume; 2-D: both views' 1/4 features, 4 phases of
        // layer4), with its products per channel pair (cut edge tiles counted whole).
        assert_eq!(Tile::for_extent(true, 1, [12, 16, 32]), Tile::F2);
        assert_eq!(Tile::for_extent(true, 1, [12, 24, 78]), Tile::F4);
        assert_eq!(Tile::for_extent(true, 1, [48, 64, 128]), Tile::F4);
        assert_eq!(Tile::for_extent(false, 8, [1, 32, 64]), Tile::F4);
        assert_eq!(Tile::for_extent(false, 1, [1, 52, 52]), Tile::F2);
        assert_eq!(Tile::F4.products(true, [48, 64, 128]), 12 * 16 * 32 * 216);
        assert_eq!(Tile::F2.products(true, [3, 5, 8]), 2 * 3 * 4 * 64);
        assert_eq!(Tile::F4.products(false, [1, 6, 9]), 2 * 3 * 36);
        // The switch: `direct` never, `winograd` on any set with a kernel, `auto` on AVX2 and
        // AVX-512 without AMX (measured faster there), not on AMX CPUs (unmeasured).
        assert!(!Conv3dAlgorithm::Direct.runs_winograd(Isa::Avx2));
        assert!(Conv3dAlgorithm::Auto.runs_winograd(Isa::Avx2));
        assert!(Conv3dAlgorithm::Auto.runs_winograd(Isa::Avx512));
        assert!(Conv3dAlgorithm::Auto.runs_winograd(Isa::Avx512Bf16));
        assert!(!Conv3dAlgorithm::Auto.runs_winograd(Isa::Amx));
        assert!(!Conv3dAlgorithm::Auto.runs_winograd(Isa::Portable));
        assert!(Conv3dAlgorithm::Winograd.runs_winograd(Isa::Avx512));
        assert!(!Conv3dAlgorithm::Winograd.runs_winograd(Isa::Portable));
        let err = "fast".parse::<Conv3dAlgorithm>().unwrap_err().to_string();
        assert!(err.contains("'fast'") && err.contains("direct"), "{err}");
    }

    /// Max and mean |a - b|.
    fn diff(a: &[f32], b: &[f32]) -> (f32, f32) {
        let (mut max, mut sum) = (0f32, 0f64);
        for (p, q) in a.iter().zip(b) {
            let d = (p - q).abs();
            max = max.max(d);
            sum += d as f64;
        }
        (max, (sum / a.len() as f64) as f32)
    }
}
