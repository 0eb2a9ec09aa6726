//! Fast CPU 3-D convolutions for the cost-volume aggregation, forward and backward.
//!
//! Why: burn-flex 0.22 has no tuned Conv3d weight gradient. burn's default computes dW as a
//! convolution whose *kernel* is the 48x64x128 output gradient, which runs at ~5 GFLOP/s against
//! ~40 for the forward (`shared/BURN-NOTES.md` §3), so a training step cost ~4x more per FLOP
//! than inference. This module computes
//!
//! - the weight gradient as blocked im2col + GEMM (the `gemm` crate flex itself uses), with the
//!   long reduction over output positions split across rayon threads;
//! - the input gradient of a stride-1 convolution as a forward convolution of the output
//!   gradient with the flipped, transposed kernel;
//! - the forward of stride-1 convolutions (and so the stride-1 dX) with a direct AVX-512
//!   micro-kernel that reads a padded copy of the input instead of an im2col matrix
//!   ([`direct`]); other strides with the same blocked im2col + GEMM, written straight into
//!   the output;
//! - at inference, the BatchNorm folded into a per-channel scale and shift and applied, with
//!   the residual add and the ReLU, as the output is written ([`conv3d_affine`], [`Epilogue`]):
//!   burn's BatchNorm, add and ReLU each made a pass over the volume;
//! - the transposed convolution's gradients through the same kernels (its dX is a strided
//!   convolution, its dW a convolution weight gradient with the roles of input and output
//!   gradient swapped);
//! - 2-D convolutions too, as depth-1 3-D ones (`layers::conv2d_fast`).
//!
//! `guided-stereo bench --conv-ops` times each PSMNet layer against burn-flex's op (README
//! "Speed": dW 2.5-5x faster, stride-1 forward and dX 2-3x, strided forward 1.3-1.4x).
//!
//! It plugs into burn as a backend extension (`Conv3dOps`): Flex runs these kernels, NdArray
//! runs burn's own ops, and the `Autodiff` implementation records a backward step that calls
//! them. Any other backend (wgpu) takes burn's `conv3d` unchanged, so the model runs anywhere.
//! Only f32 and groups 1 take the fast path (stride-1 for the kernels' own dX); anything
//! else falls back to burn.

// burn-ndarray is deprecated in burn 0.22, and the extension must still name it for users who
// build with the `ndarray` feature.
#![allow(deprecated)]

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::NodeId;
use burn::backend::flex::FlexTensor;
use burn::backend::ops::ModuleOps;
use burn::backend::ops::{ConvOptions, ConvTransposeOptions};
use burn::backend::tensor::FloatTensor;
use burn::backend::TensorMetadata;
use burn::backend::{backend_extension, Autodiff, Backend, Dispatch, DispatchDevice, Flex};
use burn::prelude::*;
use burn::tensor::{DType, TensorData};
use rayon::prelude::*;

pub mod direct;
pub use direct::conv3d_forward_direct;

/// One convolution as a gather: output position `o` (per dimension) reads input coordinate
/// `o * stride + offset` for each kernel tap's offset (out-of-range reads are zero padding).
/// A plain convolution has offsets `t * dilation - padding`. Input `[n, ci, d, h, w]`, kernel matrix
/// `[co, ci * taps]`, output `[n, co, od, oh, ow]`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Geometry {
    /// Batch size.
    pub n: usize,
    /// Input channels.
    pub ci: usize,
    /// Output channels.
    pub co: usize,
    /// Input spatial size (d, h, w).
    pub input: [usize; 3],
    /// Output spatial size.
    pub output: [usize; 3],
    /// Stride.
    pub stride: [usize; 3],
    /// Input offset of each kernel tap, per dimension.
    pub offsets: [Vec<isize>; 3],
}

impl Geometry {
    /// The geometry of `conv3d(x, w, options)`, or `None` when the fast path does not apply
    /// (groups other than 1, or an empty output).
    pub fn of_conv(x: [usize; 5], w: [usize; 5], options: &ConvOptions<3>) -> Option<Self> {
        if options.groups != 1 || w[1] != x[1] {
            return None;
        }
        let padding = options.padding_begin();
        let end = options.padding_end();
        let mut output = [0; 3];
        for i in 0..3 {
            let span = x[2 + i] + padding[i] + end[i];
            let reach = options.dilation[i] * (w[2 + i].max(1) - 1) + 1;
            if span < reach || options.stride[i] == 0 || w[2 + i] == 0 {
                return None;
            }
            output[i] = (span - reach) / options.stride[i] + 1;
        }
        let offsets = std::array::from_fn(|i| {
            (0..w[2 + i])
                .map(|t| (t * options.dilation[i]) as isize - padding[i] as isize)
                .collect()
        });
        Some(Self {
            n: x[0],
            ci: x[1],
            co: w[0],
            input: [x[2], x[3], x[4]],
            output,
            stride: options.stride,
            offsets,
        })
    }

    fn taps(&self) -> usize {
        self.offsets.iter().map(Vec::len).product()
    }

    /// Rows of the im2col matrix: one per (input channel, kernel tap).
    fn rows(&self) -> usize {
        self.ci * self.taps()
    }

    fn in_len(&self) -> usize {
        self.input.iter().product()
    }

    fn out_len(&self) -> usize {
        self.output.iter().product()
    }

    /// Multiply-accumulates of the forward (the backward's dX and dW cost the same each).
    pub fn macs(&self) -> u64 {
        (self.n * self.co * self.out_len() * self.rows()) as u64
    }

    /// Output positions per im2col block: enough work per GEMM, at least a few blocks per
    /// thread for small volumes.
    fn block(&self) -> usize {
        let threads = rayon::current_num_threads().max(1);
        (self.out_len().div_ceil(4 * threads)).clamp(64, 1024)
    }
}

/// A raw pointer that rayon tasks may share; each task writes a disjoint part.
#[derive(Clone, Copy)]
struct SharedMut(*mut f32);
// SAFETY: every user writes only the rows of its own output block.
unsafe impl Send for SharedMut {}
unsafe impl Sync for SharedMut {}
impl SharedMut {
    fn get(self) -> *mut f32 {
        self.0
    }
}

/// Output indices `[lo, hi)` (of `n_out`) whose input coordinate `o * stride + offset` lies
/// inside `0 .. n_in`.
fn valid_range(offset: isize, stride: usize, n_in: usize, n_out: usize) -> (usize, usize) {
    let lo = if offset < 0 {
        ((-offset) as usize).div_ceil(stride)
    } else {
        0
    };
    let last = n_in as isize - 1 - offset;
    let hi = if last < 0 {
        0
    } else {
        (last as usize / stride + 1).min(n_out)
    };
    (lo.min(hi), hi)
}

/// Fills `col` (`rows x len`, row-major) with the input values under each kernel tap for the
/// output positions `start .. start + len` (linear over od, oh, ow) of one batch item `x`
/// (`[ci, d, h, w]`). Taps in the padding read 0.
fn im2col(g: &Geometry, x: &[f32], start: usize, len: usize, col: &mut [f32]) {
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
unsafe fn sgemm(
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
pub fn conv3d_forward(g: &Geometry, x: &[f32], w: &[f32]) -> Vec<f32> {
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

/// Forward convolution with one output channel and stride 1 (PSMNet's classifiers, 32 -> 1),
/// as a direct stencil: each output row accumulates `ci x taps` shifted input rows. Through
/// im2col a one-row GEMM reads every im2col value for a single multiply-add (memory-bound,
/// ~10 GFLOP/s measured); here the output row stays in L1. Same contract as
/// [`conv3d_forward`]; callers check `g.co == 1` and `g.stride == [1; 3]`.
pub fn conv3d_forward_single(g: &Geometry, x: &[f32], w: &[f32]) -> Vec<f32> {
    assert!(
        g.co == 1 && g.stride == [1; 3],
        "conv3d_forward_single: co 1, stride 1"
    );
    assert_eq!(x.len(), g.n * g.ci * g.in_len(), "conv3d: input size");
    assert_eq!(w.len(), g.rows(), "conv3d: kernel size");
    let ow_n = g.output[2];
    let mut out = vec![0.0f32; g.n * g.out_len()];
    if ow_n == 0 {
        return out;
    }
    out.par_chunks_mut(ow_n)
        .enumerate()
        .for_each(|(row, dst)| single_row_dispatch(g, x, w, row, dst));
    out
}

/// Runs [`single_row`] with AVX2 + FMA code when the CPU has them (same results up to
/// rounding of the fused multiply-add).
fn single_row_dispatch(g: &Geometry, x: &[f32], w: &[f32], row: usize, dst: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU supports AVX2 and FMA (checked just above); the function only
        // enables them for code generated from the same safe Rust.
        unsafe { single_row_avx2(g, x, w, row, dst) };
        return;
    }
    single_row(g, x, w, row, dst);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn single_row_avx2(g: &Geometry, x: &[f32], w: &[f32], row: usize, dst: &mut [f32]) {
    single_row(g, x, w, row, dst);
}

/// Output row `row` (linear over n, od, oh) of [`conv3d_forward_single`].
#[inline(always)]
fn single_row(g: &Geometry, x: &[f32], w: &[f32], row: usize, dst: &mut [f32]) {
    let [od_n, oh_n, ow_n] = g.output;
    let [id_n, ih_n, iw_n] = g.input;
    let in_len = g.in_len();
    let (nth, ntw) = (g.offsets[1].len(), g.offsets[2].len());
    let taps = g.taps();
    let n = row / (od_n * oh_n);
    let (od, oh) = ((row / oh_n) % od_n, row % oh_n);
    let xn = &x[n * g.ci * in_len..(n + 1) * g.ci * in_len];
    for ci in 0..g.ci {
        let xc = &xn[ci * in_len..(ci + 1) * in_len];
        let wc = &w[ci * taps..(ci + 1) * taps];
        for (a, &fd) in g.offsets[0].iter().enumerate() {
            let id = od as isize + fd;
            if id < 0 || id as usize >= id_n {
                continue;
            }
            for (b, &fh) in g.offsets[1].iter().enumerate() {
                let ih = oh as isize + fh;
                if ih < 0 || ih as usize >= ih_n {
                    continue;
                }
                let src = &xc[(id as usize * ih_n + ih as usize) * iw_n..][..iw_n];
                for (c, &fw) in g.offsets[2].iter().enumerate() {
                    let (lo, hi) = valid_range(fw, 1, iw_n, ow_n);
                    if lo >= hi {
                        continue;
                    }
                    let wt = wc[(a * nth + b) * ntw + c];
                    let first = (lo as isize + fw) as usize;
                    for (o, v) in dst[lo..hi].iter_mut().zip(&src[first..first + (hi - lo)]) {
                        *o += wt * v;
                    }
                }
            }
        }
    }
}

/// Weight gradient of [`conv3d_forward`]: `dW[co, ci, k] = sum over n and output positions of
/// dy[n, co, o] * x[n, ci, o * stride + k - padding]`. `dy` is `[n, co, od, oh, ow]`,
/// contiguous. Each rayon task accumulates its own `co x rows` partial sum; they are added at
/// the end.
pub fn conv3d_weight_grad(g: &Geometry, x: &[f32], dy: &[f32]) -> Vec<f32> {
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

/// The kernel of the stride-1 input gradient: `w'[ci, co, a, b, c] = w[co, ci, ka-1-a, kb-1-b,
/// kc-1-c]`, so that `dX = conv3d(dy, w', padding k-1-p)`.
pub fn flip_transpose_kernel(w: &[f32], shape: [usize; 5]) -> Vec<f32> {
    let [co, ci, kd, kh, kw] = shape;
    let kv = kd * kh * kw;
    let mut out = vec![0.0f32; w.len()];
    for o in 0..co {
        for i in 0..ci {
            for t in 0..kv {
                out[(i * co + o) * kv + (kv - 1 - t)] = w[(o * ci + i) * kv + t];
            }
        }
    }
    out
}

/// The values of an f32 Flex tensor, row-major: a view when it is contiguous, else a copy;
/// `None` for other dtypes. Shared with the fused regression.
pub(crate) fn flex_f32(t: &FlexTensor) -> Option<std::borrow::Cow<'_, [f32]>> {
    if t.dtype() != DType::F32 {
        return None;
    }
    match t.as_slice::<f32>() {
        Some(s) => Some(std::borrow::Cow::Borrowed(s)),
        None => Some(std::borrow::Cow::Owned(
            t.to_contiguous().as_slice::<f32>()?.to_vec(),
        )),
    }
}

/// [`flex_f32`] with the tensor's 5-D shape; `None` for other dtypes or ranks.
fn f32_data(t: &FlexTensor) -> Option<(std::borrow::Cow<'_, [f32]>, [usize; 5])> {
    let shape = dims5(t)?;
    Some((flex_f32(t)?, shape))
}

fn flex_tensor(values: Vec<f32>, shape: [usize; 5]) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape))
}

/// Backend operations behind [`conv3d`] and [`conv_transpose3d`]: the default bodies are
/// burn's own ops; Flex overrides them with the kernels above and Autodiff records a
/// backward step that uses them.
#[backend_extension(Flex, NdArray: cfg(feature = "ndarray"), Autodiff)]
pub trait Conv3dOps: Backend {
    /// 3-D convolution without bias.
    fn gs_conv3d(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        options: ConvOptions<3>,
    ) -> FloatTensor<Self> {
        Self::conv3d(x, weight, None, options)
    }

    /// Gradient of [`Conv3dOps::gs_conv3d`] with respect to its input.
    fn gs_conv3d_x_grad(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        output_grad: FloatTensor<Self>,
        options: ConvOptions<3>,
    ) -> FloatTensor<Self> {
        Self::conv3d_x_backward(x, weight, output_grad, options)
    }

    /// Gradient of [`Conv3dOps::gs_conv3d`] with respect to its kernel.
    fn gs_conv3d_weight_grad(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        output_grad: FloatTensor<Self>,
        options: ConvOptions<3>,
    ) -> FloatTensor<Self> {
        Self::conv3d_weight_backward(x, weight, output_grad, options)
    }

    /// 3-D transposed convolution without bias.
    fn gs_conv_transpose3d(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        options: ConvTransposeOptions<3>,
    ) -> FloatTensor<Self> {
        Self::conv_transpose3d(x, weight, None, options)
    }

    /// Inference `act(conv3d(x, weight) * scale + shift)` with per-channel `scale` and
    /// `shift` `[co]` (a folded BatchNorm): one pass over the output instead of a convolution,
    /// the BatchNorm's elementwise passes and the ReLU. Not differentiable on Flex (callers use
    /// it without autodiff only).
    fn gs_conv3d_affine(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        scale: FloatTensor<Self>,
        shift: FloatTensor<Self>,
        relu: bool,
        options: ConvOptions<3>,
    ) -> FloatTensor<Self> {
        let y = Self::conv3d(x, weight, None, options);
        affine_reference::<Self>(y, Affine::new(scale, shift, None, relu))
    }

    /// [`Conv3dOps::gs_conv3d_affine`] with `residual` added before the ReLU.
    #[allow(clippy::too_many_arguments)]
    fn gs_conv3d_affine_residual(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        scale: FloatTensor<Self>,
        shift: FloatTensor<Self>,
        residual: FloatTensor<Self>,
        relu: bool,
        options: ConvOptions<3>,
    ) -> FloatTensor<Self> {
        let y = Self::conv3d(x, weight, None, options);
        affine_reference::<Self>(y, Affine::new(scale, shift, Some(residual), relu))
    }

    /// Inference `act(conv_transpose3d(x, weight) * scale + shift [+ residual])` (a transposed
    /// convolution with its BatchNorm folded); `residual` of the output's shape, or empty for
    /// none (the extension macro cannot route an optional tensor). Not differentiable on Flex.
    #[allow(clippy::too_many_arguments)]
    fn gs_conv_transpose3d_affine(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        scale: FloatTensor<Self>,
        shift: FloatTensor<Self>,
        residual: FloatTensor<Self>,
        relu: bool,
        options: ConvTransposeOptions<3>,
    ) -> FloatTensor<Self> {
        let y = Self::conv_transpose3d(x, weight, None, options);
        let residual = (residual.shape().num_elements() > 0).then_some(residual);
        affine_reference::<Self>(y, Affine::new(scale, shift, residual, relu))
    }
}

/// A folded BatchNorm and what follows it, the arguments of [`Conv3dOps::gs_conv3d_affine`]:
/// `act(y * scale + shift [+ residual])` per output channel.
struct Affine<B: Backend> {
    /// Per-channel factor `[co]` (`gamma / sqrt(running_var + eps)`).
    pub scale: FloatTensor<B>,
    /// Per-channel offset `[co]` (`beta - running_mean * scale`).
    pub shift: FloatTensor<B>,
    /// Added after the affine map, before the ReLU (the output's shape).
    pub residual: Option<FloatTensor<B>>,
    /// Whether a ReLU ends it.
    pub relu: bool,
}

impl<B: Backend> Affine<B> {
    fn new(
        scale: FloatTensor<B>,
        shift: FloatTensor<B>,
        residual: Option<FloatTensor<B>>,
        relu: bool,
    ) -> Self {
        Self {
            scale,
            shift,
            residual,
            relu,
        }
    }
}

/// [`Affine`] with burn's elementwise ops: the definition the fused kernels are tested against.
fn affine_reference<B: Backend>(y: FloatTensor<B>, affine: Affine<B>) -> FloatTensor<B> {
    let co = affine.scale.shape().num_elements();
    let mut dims = vec![1usize; y.shape().num_dims()];
    dims[1] = co;
    let scale = B::float_reshape(affine.scale, dims.clone().into());
    let shift = B::float_reshape(affine.shift, dims.into());
    let mut out = B::float_add(B::float_mul(y, scale), shift);
    if let Some(r) = affine.residual {
        out = B::float_add(out, r);
    }
    if affine.relu {
        out = B::relu(out);
    }
    out
}

impl Conv3dOps for Flex {
    fn gs_conv3d(x: FlexTensor, weight: FlexTensor, options: ConvOptions<3>) -> FlexTensor {
        flex_forward(&x, &weight, &options)
            .unwrap_or_else(|| <Flex as ModuleOps<Flex>>::conv3d(x, weight, None, options))
    }

    fn gs_conv3d_x_grad(
        x: FlexTensor,
        weight: FlexTensor,
        output_grad: FlexTensor,
        options: ConvOptions<3>,
    ) -> FlexTensor {
        flex_x_grad(&x, &weight, &output_grad, &options).unwrap_or_else(|| {
            <Flex as ModuleOps<Flex>>::conv3d_x_backward(x, weight, output_grad, options)
        })
    }

    fn gs_conv3d_weight_grad(
        x: FlexTensor,
        weight: FlexTensor,
        output_grad: FlexTensor,
        options: ConvOptions<3>,
    ) -> FlexTensor {
        flex_weight_grad(&x, &weight, &output_grad, &options).unwrap_or_else(|| {
            <Flex as ModuleOps<Flex>>::conv3d_weight_backward(x, weight, output_grad, options)
        })
    }

    fn gs_conv3d_affine(
        x: FlexTensor,
        weight: FlexTensor,
        scale: FlexTensor,
        shift: FlexTensor,
        relu: bool,
        options: ConvOptions<3>,
    ) -> FlexTensor {
        flex_conv_affine(x, weight, Affine::new(scale, shift, None, relu), options)
    }

    fn gs_conv3d_affine_residual(
        x: FlexTensor,
        weight: FlexTensor,
        scale: FlexTensor,
        shift: FlexTensor,
        residual: FlexTensor,
        relu: bool,
        options: ConvOptions<3>,
    ) -> FlexTensor {
        let affine = Affine::new(scale, shift, Some(residual), relu);
        flex_conv_affine(x, weight, affine, options)
    }

    fn gs_conv_transpose3d(
        x: FlexTensor,
        weight: FlexTensor,
        options: ConvTransposeOptions<3>,
    ) -> FlexTensor {
        flex_transpose(&x, &weight, None, &options).unwrap_or_else(|| {
            <Flex as ModuleOps<Flex>>::conv_transpose3d(x, weight, None, options)
        })
    }

    fn gs_conv_transpose3d_affine(
        x: FlexTensor,
        weight: FlexTensor,
        scale: FlexTensor,
        shift: FlexTensor,
        residual: FlexTensor,
        relu: bool,
        options: ConvTransposeOptions<3>,
    ) -> FlexTensor {
        let residual = (residual.shape().num_elements() > 0).then_some(residual);
        let affine = Affine::new(scale, shift, residual, relu);
        flex_transpose(&x, &weight, Some(&affine), &options).unwrap_or_else(|| {
            let y = <Flex as ModuleOps<Flex>>::conv_transpose3d(x, weight, None, options);
            flex_affine(&y, &affine).unwrap_or_else(|| affine_reference::<Flex>(y, affine))
        })
    }
}

/// The geometry of `conv_transpose3d(x, w, options)` when [`direct::conv_transpose3d_direct`]
/// computes it: an AVX-512 CPU, groups and dilation 1, and an output `stride` times the
/// input (PSMNet's up-sampling); `None` otherwise.
fn transpose_geometry(
    x: [usize; 5],
    w: [usize; 5],
    options: &ConvTransposeOptions<3>,
) -> Option<direct::TransposeGeometry> {
    if !direct::available()
        || options.groups != 1
        || options.dilation != [1; 3]
        || w[0] != x[1]
        || x[0] == 0
    {
        return None;
    }
    let fits = (0..3).all(|i| {
        let (s, k, p, po) = (
            options.stride[i],
            w[2 + i],
            options.padding[i],
            options.padding_out[i],
        );
        // burn's (and PyTorch's) size: (in - 1) * s - 2p + (k - 1) + po + 1.
        s > 0 && k > 0 && x[2 + i] > 0 && (x[2 + i] - 1) * s + k + po == s * x[2 + i] + 2 * p
    });
    fits.then(|| direct::TransposeGeometry {
        n: x[0],
        ci: x[1],
        co: w[1],
        input: [x[2], x[3], x[4]],
        stride: options.stride,
        kernel: [w[2], w[3], w[4]],
        padding: options.padding,
    })
}

/// Transposed convolution on Flex by the direct kernel, with `affine` fused when given;
/// `None` where it does not apply.
fn flex_transpose(
    x: &FlexTensor,
    w: &FlexTensor,
    affine: Option<&Affine<Flex>>,
    options: &ConvTransposeOptions<3>,
) -> Option<FlexTensor> {
    let ((xs, xd), (ws, wd)) = (f32_data(x)?, f32_data(w)?);
    let t = transpose_geometry(xd, wd, options)?;
    let [od, oh, ow] = t.output();
    let len = t.n * t.co * od * oh * ow;
    let values = match affine {
        Some(a) => Some(AffineValues::of(a, t.co, len)?),
        None => None,
    };
    let epi = values.as_ref().map(|v| v.epilogue());
    let out = direct::conv_transpose3d_direct(&t, &xs, &ws, epi.as_ref());
    Some(flex_tensor(out, [t.n, t.co, od, oh, ow]))
}

/// The fused convolution + [`Affine`] on Flex, burn's ops where the fast path does not apply.
fn flex_conv_affine(
    x: FlexTensor,
    weight: FlexTensor,
    affine: Affine<Flex>,
    options: ConvOptions<3>,
) -> FlexTensor {
    flex_forward_affine(&x, &weight, &affine, &options).unwrap_or_else(|| {
        let y = <Flex as ModuleOps<Flex>>::conv3d(x, weight, None, options);
        affine_reference::<Flex>(y, affine)
    })
}

/// The values of an [`Affine`] on Flex (views, or copies of non-contiguous tensors).
struct AffineValues<'a> {
    scale: std::borrow::Cow<'a, [f32]>,
    shift: std::borrow::Cow<'a, [f32]>,
    residual: Option<std::borrow::Cow<'a, [f32]>>,
    relu: bool,
}

impl<'a> AffineValues<'a> {
    /// `None` unless all are f32 and fit `co` channels and an output of `len` values.
    fn of(affine: &'a Affine<Flex>, co: usize, len: usize) -> Option<Self> {
        let (scale, shift) = (flex_f32(&affine.scale)?, flex_f32(&affine.shift)?);
        let residual = match &affine.residual {
            Some(r) => Some(flex_f32(r)?),
            None => None,
        };
        let fits = scale.len() == co
            && shift.len() == co
            && residual.as_ref().is_none_or(|r| r.len() == len);
        fits.then_some(Self {
            scale,
            shift,
            residual,
            relu: affine.relu,
        })
    }

    fn epilogue(&self) -> Epilogue<'_> {
        Epilogue {
            scale: &self.scale,
            shift: &self.shift,
            residual: self.residual.as_deref(),
            relu: self.relu,
        }
    }
}

/// [`Conv3dOps::gs_conv3d_affine`] on Flex; `None` where the fast path does not apply.
fn flex_forward_affine(
    x: &FlexTensor,
    w: &FlexTensor,
    affine: &Affine<Flex>,
    options: &ConvOptions<3>,
) -> Option<FlexTensor> {
    let ((xs, xd), (ws, wd)) = (f32_data(x)?, f32_data(w)?);
    let g = Geometry::of_conv(xd, wd, options)?;
    let [od, oh, ow] = g.output;
    let values = AffineValues::of(affine, g.co, g.n * g.co * g.out_len())?;
    let out = forward_best_with(&g, &xs, &ws, Some(&values.epilogue()));
    Some(flex_tensor(out, [g.n, g.co, od, oh, ow]))
}

/// `act(y * scale + shift [+ residual])` in one pass on Flex (after burn's transposed
/// convolution where the direct one does not apply); `None` where this does not apply.
fn flex_affine(y: &FlexTensor, affine: &Affine<Flex>) -> Option<FlexTensor> {
    let (ys, yd) = f32_data(y)?;
    let (co, len) = (yd[1], ys.len());
    let values = AffineValues::of(affine, co, len)?;
    let mut out = ys.into_owned();
    values
        .epilogue()
        .apply_in_place(&mut out, co, len / (yd[0] * co).max(1));
    Some(flex_tensor(out, yd))
}

/// A folded BatchNorm, an optional residual and an optional ReLU applied to a convolution's
/// output as it is written: `act(y * scale[o] + shift[o] + residual)`.
pub struct Epilogue<'a> {
    /// Per output channel factor.
    pub scale: &'a [f32],
    /// Per output channel offset.
    pub shift: &'a [f32],
    /// Added after the affine map (`[n, co, positions]`, like the output).
    pub residual: Option<&'a [f32]>,
    /// Whether a ReLU follows.
    pub relu: bool,
}

impl Epilogue<'_> {
    /// Maps `row[i] := act(row[i] * scale[o] + shift[o] + residual[at + i])` for output
    /// channel `o`; `at` is the row's offset in the whole output.
    #[inline]
    pub fn apply_row(&self, o: usize, at: usize, row: &mut [f32]) {
        let (s, t, relu) = (self.scale[o], self.shift[o], self.relu);
        let act = |v: f32| if relu { v.max(0.0) } else { v };
        match self.residual {
            Some(r) => {
                let r = &r[at..at + row.len()];
                for (d, &q) in row.iter_mut().zip(r) {
                    *d = act(*d * s + t + q);
                }
            }
            None => row.iter_mut().for_each(|d| *d = act(*d * s + t)),
        }
    }

    /// Applies the epilogue in place to a whole output, `[n, co, p]` with `p` positions per
    /// channel.
    pub fn apply_in_place(&self, out: &mut [f32], co: usize, p: usize) {
        if p == 0 || co == 0 {
            return;
        }
        out.par_chunks_mut(p)
            .enumerate()
            .for_each(|(row, chunk)| self.apply_row(row % co, row * p, chunk));
    }
}

/// [`conv3d_forward`] on Flex tensors; `None` where the fast path does not apply.
fn flex_forward(x: &FlexTensor, w: &FlexTensor, options: &ConvOptions<3>) -> Option<FlexTensor> {
    let ((xs, xd), (ws, wd)) = (f32_data(x)?, f32_data(w)?);
    let g = Geometry::of_conv(xd, wd, options)?;
    let [od, oh, ow] = g.output;
    Some(flex_tensor(
        forward_best(&g, &xs, &ws),
        [g.n, g.co, od, oh, ow],
    ))
}

/// The fastest forward kernel for `g`: the single-channel stencil for the classifiers, the
/// direct AVX-512 kernel for other stride-1 convolutions, im2col + GEMM otherwise.
pub fn forward_best(g: &Geometry, x: &[f32], w: &[f32]) -> Vec<f32> {
    forward_best_with(g, x, w, None)
}

/// [`forward_best`] followed by an [`Epilogue`]: fused into the direct kernel's write-out,
/// one in-place pass after the other kernels.
pub fn forward_best_with(
    g: &Geometry,
    x: &[f32],
    w: &[f32],
    epi: Option<&Epilogue<'_>>,
) -> Vec<f32> {
    if direct::applies(g) && g.co > 1 {
        return conv3d_forward_direct(g, x, w, epi);
    }
    let mut out = if g.co == 1 && g.stride == [1; 3] {
        conv3d_forward_single(g, x, w)
    } else {
        conv3d_forward(g, x, w)
    };
    if let Some(e) = epi {
        e.apply_in_place(&mut out, g.co, g.out_len());
    }
    out
}

/// Stride-1 input gradient as `conv3d(dy, flip_transpose(w), padding k-1-p)`; `None` for
/// strided convolutions (burn's transposed convolution handles those) or unsupported cases.
fn flex_x_grad(
    x: &FlexTensor,
    w: &FlexTensor,
    dy: &FlexTensor,
    options: &ConvOptions<3>,
) -> Option<FlexTensor> {
    if options.dilation != [1, 1, 1] || options.groups != 1 {
        return None;
    }
    let xd = dims5(x)?;
    if options.stride != [1, 1, 1] {
        // burn-flex's transposed convolution computes this one as fast (measured with
        // `bench --conv-ops`), so strided dX stays with burn.
        return None;
    }
    let ((ws, wd), (gs, gd)) = (f32_data(w)?, f32_data(dy)?);
    let [co, ci, kd, kh, kw] = wd;
    let k = [kd, kh, kw];
    let (begin, end) = (options.padding_begin(), options.padding_end());
    // Valid when the forward padding is at most k-1 on each side.
    if !(0..3).all(|i| begin[i] < k[i] && end[i] < k[i]) {
        return None;
    }
    let padding: [(usize, usize); 3] =
        std::array::from_fn(|i| (k[i] - 1 - begin[i], k[i] - 1 - end[i]));
    let opts = ConvOptions::new_with_padding([1; 3], padding, [1; 3], 1);
    let g = Geometry::of_conv(gd, [ci, co, kd, kh, kw], &opts)?;
    if g.output != [xd[2], xd[3], xd[4]] {
        return None;
    }
    let flipped = flip_transpose_kernel(&ws, wd);
    Some(flex_tensor(forward_best(&g, &gs, &flipped), xd))
}

/// [`conv3d_weight_grad`] on Flex tensors; `None` where the fast path does not apply.
fn flex_weight_grad(
    x: &FlexTensor,
    w: &FlexTensor,
    dy: &FlexTensor,
    options: &ConvOptions<3>,
) -> Option<FlexTensor> {
    let ((xs, xd), (gs, gd), wd) = (f32_data(x)?, f32_data(dy)?, dims5(w)?);
    let g = Geometry::of_conv(xd, wd, options)?;
    if [g.n, g.co, g.output[0], g.output[1], g.output[2]] != gd {
        return None;
    }
    Some(flex_tensor(conv3d_weight_grad(&g, &xs, &gs), wd))
}

/// The 5-D shape of a Flex tensor, `None` for other ranks.
fn dims5(t: &FlexTensor) -> Option<[usize; 5]> {
    let shape = t.shape();
    (shape.num_dims() == 5).then(|| shape.dims::<5>())
}

#[cfg(feature = "ndarray")]
impl Conv3dOps for burn::backend::NdArray {}

/// Backward step of [`Conv3dOps::gs_conv3d`] under autodiff.
#[derive(Debug)]
struct Conv3dBackward;

impl<B: Conv3dOps> Backward<B, 2> for Conv3dBackward {
    type State = (NodeId, NodeId, ConvOptions<3>);

    fn backward(
        self,
        ops: Ops<Self::State, 2>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let [node_x, node_weight] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        let (x_state, weight_state, options) = ops.state;
        let x = checkpointer.retrieve_node_output::<FloatTensor<B>>(x_state);
        let weight = checkpointer.retrieve_node_output::<FloatTensor<B>>(weight_state);
        if let Some(node) = node_x {
            let dx = B::gs_conv3d_x_grad(x.clone(), weight.clone(), grad.clone(), options.clone());
            grads.register::<B>(node.id, dx);
        }
        if let Some(node) = node_weight {
            grads.register::<B>(node.id, B::gs_conv3d_weight_grad(x, weight, grad, options));
        }
    }
}

/// Backward step of [`Conv3dOps::gs_conv_transpose3d`] under autodiff. The transposed
/// convolution `y = T(x, W)` is the adjoint of `conv(., W)` with its stride and padding, so
/// `dX = conv(dY, W)` and `dW = conv_weight_grad(input dY, output gradient x)`.
#[derive(Debug)]
struct ConvTranspose3dBackward;

impl<B: Conv3dOps> Backward<B, 2> for ConvTranspose3dBackward {
    type State = (NodeId, NodeId, ConvTransposeOptions<3>);

    fn backward(
        self,
        ops: Ops<Self::State, 2>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let [node_x, node_weight] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        let (x_state, weight_state, options) = ops.state;
        let x = checkpointer.retrieve_node_output::<FloatTensor<B>>(x_state);
        let weight = checkpointer.retrieve_node_output::<FloatTensor<B>>(weight_state);
        let conv = ConvOptions::new(options.stride, options.padding, options.dilation, 1);
        let plain = options.groups == 1;
        if let Some(node) = node_x {
            let direct = B::gs_conv3d(grad.clone(), weight.clone(), conv.clone());
            let dx = if plain && direct.shape() == x.shape() {
                direct
            } else {
                B::conv_transpose3d_x_backward(weight.clone(), grad.clone(), options.clone())
            };
            grads.register::<B>(node.id, dx);
        }
        if let Some(node) = node_weight {
            let dw = if plain {
                B::gs_conv3d_weight_grad(grad, weight, x, conv)
            } else {
                B::conv_transpose3d_weight_backward(x, weight, grad, options)
            };
            grads.register::<B>(node.id, dw);
        }
    }
}

impl<B: Backend + Conv3dOps, C: CheckpointStrategy> Conv3dOps for Autodiff<B, C> {
    fn gs_conv3d(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        options: ConvOptions<3>,
    ) -> FloatTensor<Self> {
        match Conv3dBackward
            .prepare::<C>([x.node(), weight.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let x_state = prep.checkpoint(&x);
                let weight_state = prep.checkpoint(&weight);
                let out =
                    B::gs_conv3d(x.into_primitive(), weight.into_primitive(), options.clone());
                prep.finish((x_state, weight_state, options), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::gs_conv3d(
                x.into_primitive(),
                weight.into_primitive(),
                options,
            )),
        }
    }

    fn gs_conv_transpose3d(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        options: ConvTransposeOptions<3>,
    ) -> FloatTensor<Self> {
        match ConvTranspose3dBackward
            .prepare::<C>([x.node(), weight.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let x_state = prep.checkpoint(&x);
                let weight_state = prep.checkpoint(&weight);
                let out = B::gs_conv_transpose3d(
                    x.into_primitive(),
                    weight.into_primitive(),
                    options.clone(),
                );
                prep.finish((x_state, weight_state, options), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::gs_conv_transpose3d(
                x.into_primitive(),
                weight.into_primitive(),
                options,
            )),
        }
    }
}

/// Whether tensors on `device` take this module's kernels (Flex, NdArray, and autodiff over
/// them); other backends use burn's ops.
pub fn accelerated(device: &Device) -> bool {
    let plain = device.clone().inner();
    match plain.as_dispatch() {
        DispatchDevice::Flex(_) => true,
        #[cfg(feature = "ndarray")]
        DispatchDevice::NdArray(_) => true,
        _ => false,
    }
}

/// Whether [`conv3d_affine`] and [`affine`] run fused kernels on `device`: burn-flex without
/// autodiff. Elsewhere their default bodies are burn's unfused ops, so callers keep their own
/// unfused path (burn's BatchNorm) there.
pub fn fuses_inference(device: &Device) -> bool {
    if device.is_autodiff() {
        return false;
    }
    matches!(
        device.clone().inner().as_dispatch(),
        DispatchDevice::Flex(_)
    )
}

/// `conv3d(x, weight)` without bias, through [`Conv3dOps`] on CPU backends (fast weight
/// gradient) and burn's op elsewhere. Same result as `burn::tensor::module::conv3d`.
pub fn conv3d(x: Tensor<5>, weight: Tensor<5>, options: ConvOptions<3>) -> Tensor<5> {
    if accelerated(&x.device()) {
        Tensor::from_dispatch(<Dispatch as Conv3dOps>::gs_conv3d(
            x.into_dispatch(),
            weight.into_dispatch(),
            options,
        ))
    } else {
        burn::tensor::module::conv3d(x, weight, None, options)
    }
}

/// `conv_transpose3d(x, weight)` without bias, through [`Conv3dOps`] on CPU backends (fast
/// gradients) and burn's op elsewhere.
pub fn conv_transpose3d(
    x: Tensor<5>,
    weight: Tensor<5>,
    options: ConvTransposeOptions<3>,
) -> Tensor<5> {
    if accelerated(&x.device()) {
        Tensor::from_dispatch(<Dispatch as Conv3dOps>::gs_conv_transpose3d(
            x.into_dispatch(),
            weight.into_dispatch(),
            options,
        ))
    } else {
        burn::tensor::module::conv_transpose3d(x, weight, None, options)
    }
}

/// Inference `act(conv3d(x, weight) * scale + shift [+ residual])` (a convolution with its
/// BatchNorm folded to per-channel `scale`, `shift` `[co]`): fused on Flex, burn's ops
/// elsewhere. Not for autodiff tensors on Flex (no backward is recorded; callers check).
pub fn conv3d_affine(
    x: Tensor<5>,
    weight: Tensor<5>,
    scale: Tensor<1>,
    shift: Tensor<1>,
    residual: Option<Tensor<5>>,
    relu: bool,
    options: ConvOptions<3>,
) -> Tensor<5> {
    let (x, w) = (x.into_dispatch(), weight.into_dispatch());
    let (s, t) = (scale.into_dispatch(), shift.into_dispatch());
    Tensor::from_dispatch(match residual {
        Some(r) => <Dispatch as Conv3dOps>::gs_conv3d_affine_residual(
            x,
            w,
            s,
            t,
            r.into_dispatch(),
            relu,
            options,
        ),
        None => <Dispatch as Conv3dOps>::gs_conv3d_affine(x, w, s, t, relu, options),
    })
}

/// Inference `act(conv_transpose3d(x, weight) * scale + shift [+ residual])`: the folded
/// BatchNorm, residual and ReLU applied while the direct kernel writes the output on Flex
/// (burn's ops elsewhere). Not for autodiff tensors on Flex (callers check).
pub fn conv_transpose3d_affine(
    x: Tensor<5>,
    weight: Tensor<5>,
    scale: Tensor<1>,
    shift: Tensor<1>,
    residual: Option<Tensor<5>>,
    relu: bool,
    options: ConvTransposeOptions<3>,
) -> Tensor<5> {
    let residual = residual.unwrap_or_else(|| Tensor::empty([0, 0, 0, 0, 0], &x.device()));
    Tensor::from_dispatch(<Dispatch as Conv3dOps>::gs_conv_transpose3d_affine(
        x.into_dispatch(),
        weight.into_dispatch(),
        scale.into_dispatch(),
        shift.into_dispatch(),
        residual.into_dispatch(),
        relu,
        options,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    /// Max |a - b| relative to max |b|.
    fn rel_err(a: Tensor<5>, b: Tensor<5>) -> f32 {
        let scale: f32 = b.clone().abs().max().into_scalar();
        let diff: f32 = (a - b).abs().max().into_scalar();
        diff / scale.max(1e-6)
    }

    /// `act(y * scale + shift [+ residual])` per channel with burn's elementwise ops: what the
    /// fused kernels must give.
    fn affine_expected(
        y: Tensor<5>,
        scale: &Tensor<1>,
        shift: &Tensor<1>,
        residual: Option<&Tensor<5>>,
        relu: bool,
    ) -> Tensor<5> {
        let co = scale.dims()[0] as i32;
        let mut out =
            y * scale.clone().reshape([1, co, 1, 1, 1]) + shift.clone().reshape([1, co, 1, 1, 1]);
        if let Some(r) = residual {
            out = out + r.clone();
        }
        if relu {
            out = burn::tensor::activation::relu(out);
        }
        out
    }

    /// Output, dX and dW of `f` for a fixed input, kernel and output weighting `g`
    /// (loss = sum(f(x, w) * g)).
    fn value_and_grads(
        device: &Device,
        x: &Tensor<5>,
        w: &Tensor<5>,
        g: &Tensor<5>,
        f: impl Fn(Tensor<5>, Tensor<5>) -> Tensor<5>,
    ) -> (Tensor<5>, Tensor<5>, Tensor<5>) {
        let xa = Tensor::<5>::from_data(x.to_data(), device).require_grad();
        let wa = Tensor::<5>::from_data(w.to_data(), device).require_grad();
        let y = f(xa.clone(), wa.clone());
        let grads = (y.clone() * Tensor::from_data(g.to_data(), device))
            .sum()
            .backward();
        let plain = Device::flex();
        let back = |t: Tensor<5>| Tensor::<5>::from_data(t.to_data(), &plain);
        (
            back(y),
            back(xa.grad(&grads).expect("dX")),
            back(wa.grad(&grads).expect("dW")),
        )
    }

    fn check_conv(x_shape: [usize; 5], w_shape: [usize; 5], stride: usize) {
        check_conv_dilated(x_shape, w_shape, stride, 1, 1);
    }

    fn check_conv_dilated(
        x_shape: [usize; 5],
        w_shape: [usize; 5],
        stride: usize,
        padding: usize,
        dilation: usize,
    ) {
        let plain = Device::flex();
        let x = Tensor::<5>::random(x_shape, Distribution::Uniform(-1.0, 1.0), &plain);
        let w = Tensor::<5>::random(w_shape, Distribution::Uniform(-1.0, 1.0), &plain);
        let options = ConvOptions::new([stride; 3], [padding; 3], [dilation; 3], 1);
        let reference = burn::tensor::module::conv3d(x.clone(), w.clone(), None, options.clone());
        let g = reference.random_like(Distribution::Uniform(-1.0, 1.0));
        let device = Device::flex().autodiff();
        let ours = value_and_grads(&device, &x, &w, &g, |x, w| conv3d(x, w, options.clone()));
        let theirs = value_and_grads(&device, &x, &w, &g, |x, w| {
            burn::tensor::module::conv3d(x, w, None, options.clone())
        });
        assert_eq!(ours.0.dims(), theirs.0.dims());
        // The kernels themselves, called directly on the raw values.
        let values = |t: &Tensor<5>| t.to_data().try_into_vec::<f32>().unwrap();
        let geometry = Geometry::of_conv(x_shape, w_shape, &options).expect("fast path applies");
        let direct_y = conv3d_forward(&geometry, &values(&x), &values(&w));
        let direct_dw = conv3d_weight_grad(&geometry, &values(&x), &values(&g));
        let as_tensor = |v: Vec<f32>, like: &Tensor<5>| {
            Tensor::<5>::from_data(TensorData::new(v, like.dims()), &plain)
        };
        let e = rel_err(as_tensor(direct_y, &theirs.0), theirs.0.clone());
        assert!(e < 2e-5, "conv3d_forward {x_shape:?}: rel err {e}");
        let e = rel_err(as_tensor(direct_dw, &theirs.2), theirs.2.clone());
        assert!(e < 2e-5, "conv3d_weight_grad {x_shape:?}: rel err {e}");
        for (name, a, b) in [
            ("y", ours.0, theirs.0),
            ("dX", ours.1, theirs.1),
            ("dW", ours.2, theirs.2),
        ] {
            let e = rel_err(a, b);
            assert!(
                e < 2e-5,
                "conv {x_shape:?} * {w_shape:?} s{stride}: {name} rel err {e}"
            );
        }
    }

    #[test]
    fn single_output_stencil_equals_im2col_gemm() {
        let plain = Device::flex();
        for (xs, ws, pad, dil) in [
            ([2, 3, 5, 6, 7], [1, 3, 3, 3, 3], 1, 1),
            ([1, 4, 6, 9, 40], [1, 4, 3, 3, 3], 1, 1),
            ([1, 3, 5, 8, 9], [1, 3, 3, 3, 3], 2, 2),
            ([1, 2, 1, 8, 9], [1, 2, 1, 3, 3], 0, 1),
        ] {
            let x = Tensor::<5>::random(xs, Distribution::Uniform(-1.0, 1.0), &plain);
            let w = Tensor::<5>::random(ws, Distribution::Uniform(-1.0, 1.0), &plain);
            let options = ConvOptions::new([1; 3], [pad; 3], [dil; 3], 1);
            let g = Geometry::of_conv(xs, ws, &options).unwrap();
            let values = |t: &Tensor<5>| t.to_data().try_into_vec::<f32>().unwrap();
            let (xv, wv) = (values(&x), values(&w));
            let (a, b) = (
                conv3d_forward_single(&g, &xv, &wv),
                conv3d_forward(&g, &xv, &wv),
            );
            assert_eq!(a.len(), b.len());
            let scale = b.iter().fold(0f32, |m, v| m.max(v.abs()));
            let diff = a
                .iter()
                .zip(&b)
                .fold(0f32, |m, (p, q)| m.max((p - q).abs()));
            assert!(
                diff <= 2e-5 * scale,
                "{xs:?} * {ws:?}: max diff {diff} of {scale}"
            );
        }
    }

    #[test]
    fn direct_kernel_equals_im2col_gemm() {
        if !direct::available() {
            eprintln!("skipped: this CPU has no AVX-512F, the direct kernel never runs here");
            return;
        }
        let plain = Device::flex();
        // (input, kernel, padding, dilation): batch 2, channel counts off the 8-channel tile,
        // runs shorter than a 48-position tile, a row wider than a task, 2-D (1x3x3) and 1x1x1
        // kernels, dilation 2, no padding, padding larger than the kernel reach.
        for (xs, ws, pad, dil) in [
            ([2, 3, 5, 6, 7], [4, 3, 3, 3, 3], 1, 1),
            ([1, 16, 6, 9, 40], [12, 16, 3, 3, 3], 1, 1),
            ([1, 8, 4, 5, 6], [32, 8, 3, 3, 3], 1, 1),
            ([1, 3, 5, 8, 9], [5, 3, 3, 3, 3], 2, 2),
            ([1, 2, 1, 8, 9], [9, 2, 1, 3, 3], 0, 1),
            ([1, 4, 1, 3, 600], [8, 4, 1, 3, 3], 1, 1),
            ([2, 6, 3, 4, 5], [7, 6, 1, 1, 1], 0, 1),
            ([1, 3, 3, 4, 5], [8, 3, 3, 3, 3], 3, 1),
        ] {
            let x = Tensor::<5>::random(xs, Distribution::Uniform(-1.0, 1.0), &plain);
            let w = Tensor::<5>::random(ws, Distribution::Uniform(-1.0, 1.0), &plain);
            let pad = if ws[2] == 1 { [0, pad, pad] } else { [pad; 3] };
            let dil = if ws[2] == 1 { [1, dil, dil] } else { [dil; 3] };
            let options = ConvOptions::new([1; 3], pad, dil, 1);
            let g = Geometry::of_conv(xs, ws, &options).unwrap();
            let values = |t: &Tensor<5>| t.to_data().try_into_vec::<f32>().unwrap();
            let (xv, wv) = (values(&x), values(&w));
            let (a, b) = (
                conv3d_forward_direct(&g, &xv, &wv, None),
                conv3d_forward(&g, &xv, &wv),
            );
            assert_eq!(a.len(), b.len());
            let scale = b.iter().fold(0f32, |m, v| m.max(v.abs()));
            assert!(scale > 0.1, "{xs:?} * {ws:?}: degenerate reference");
            let diff = a
                .iter()
                .zip(&b)
                .fold(0f32, |m, (p, q)| m.max((p - q).abs()));
            assert!(
                diff <= 2e-5 * scale,
                "{xs:?} * {ws:?} pad {pad:?} dil {dil:?}: max diff {diff} of {scale}"
            );
        }
    }

    #[test]
    fn fused_affine_equals_conv_then_elementwise_ops() {
        let plain = Device::flex();
        let u = |shape: [usize; 5]| {
            Tensor::<5>::random(shape, Distribution::Uniform(-1.0, 1.0), &plain)
        };
        // Stride 1 (direct kernel, fused write-out), stride 2 (im2col + GEMM, then one pass),
        // one output channel (stencil, then one pass); with and without residual and ReLU.
        for (xs, ws, stride) in [
            ([2, 3, 5, 6, 7], [10, 3, 3, 3, 3], 1),
            ([1, 4, 6, 7, 9], [8, 4, 3, 3, 3], 2),
            ([1, 4, 4, 5, 6], [1, 4, 3, 3, 3], 1),
        ] {
            let (x, w) = (u(xs), u(ws));
            let options = ConvOptions::new([stride; 3], [1; 3], [1; 3], 1);
            let y = burn::tensor::module::conv3d(x.clone(), w.clone(), None, options.clone());
            let co = ws[0];
            let scale = Tensor::<1>::random([co], Distribution::Uniform(0.5, 2.0), &plain);
            let shift = Tensor::<1>::random([co], Distribution::Uniform(-0.5, 0.5), &plain);
            let r = y.random_like(Distribution::Uniform(-1.0, 1.0));
            for (residual, relu) in [
                (None, false),
                (None, true),
                (Some(r.clone()), false),
                (Some(r), true),
            ] {
                let want = affine_expected(y.clone(), &scale, &shift, residual.as_ref(), relu);
                let fused = conv3d_affine(
                    x.clone(),
                    w.clone(),
                    scale.clone(),
                    shift.clone(),
                    residual.clone(),
                    relu,
                    options.clone(),
                );
                let e = rel_err(fused, want);
                assert!(
                    e < 2e-5,
                    "conv3d_affine {xs:?} s{stride} relu {relu}: rel err {e}"
                );
            }
        }
    }

    #[test]
    fn direct_transposed_convolution_equals_burn_and_fuses_its_affine() {
        let plain = Device::flex();
        let u = |shape: [usize; 5]| {
            Tensor::<5>::random(shape, Distribution::Uniform(-1.0, 1.0), &plain)
        };
        // PSMNet's up-sampling (k3 s2 p1 po1) with output channels off the 8-channel tile,
        // more than one 8-channel input chunk, rows wider than a 48-position tile, a batch
        // of 2; then other geometries whose output is stride x input (k4 s2 p1, k2 s2, k3 s1).
        for (xs, ws, stride, pad, pad_out) in [
            ([2, 3, 2, 3, 4], [3, 5, 3, 3, 3], 2, 1, 1),
            ([1, 12, 3, 2, 30], [12, 10, 3, 3, 3], 2, 1, 1),
            ([1, 4, 2, 3, 5], [4, 17, 3, 3, 3], 2, 1, 1),
            ([1, 3, 3, 4, 5], [3, 8, 4, 4, 4], 2, 1, 0),
            ([1, 3, 2, 3, 4], [3, 9, 2, 2, 2], 2, 0, 0),
            ([1, 5, 3, 4, 6], [5, 6, 3, 3, 3], 1, 1, 0),
        ] {
            let (x, w) = (u(xs), u(ws));
            let options = ConvTransposeOptions::new([stride; 3], [pad; 3], [pad_out; 3], [1; 3], 1);
            if direct::available() {
                assert!(
                    transpose_geometry(xs, ws, &options).is_some(),
                    "{xs:?} {ws:?}"
                );
            }
            let want =
                burn::tensor::module::conv_transpose3d(x.clone(), w.clone(), None, options.clone());
            let got = conv_transpose3d(x.clone(), w.clone(), options.clone());
            assert_eq!(got.dims(), want.dims());
            let e = rel_err(got, want.clone());
            assert!(
                e < 2e-5,
                "conv_transpose3d {xs:?} * {ws:?} s{stride}: rel err {e}"
            );
            let co = ws[1];
            let scale = Tensor::<1>::random([co], Distribution::Uniform(0.5, 2.0), &plain);
            let shift = Tensor::<1>::random([co], Distribution::Uniform(-0.5, 0.5), &plain);
            let r = want.random_like(Distribution::Uniform(-1.0, 1.0));
            for (residual, relu) in [(None, true), (Some(r), false)] {
                let expect = affine_expected(want.clone(), &scale, &shift, residual.as_ref(), relu);
                let fused = conv_transpose3d_affine(
                    x.clone(),
                    w.clone(),
                    scale.clone(),
                    shift.clone(),
                    residual,
                    relu,
                    options.clone(),
                );
                let e = rel_err(fused, expect);
                assert!(
                    e < 2e-5,
                    "conv_transpose3d_affine {xs:?} relu {relu}: rel err {e}"
                );
            }
        }
        // Output padding that breaks "stride x input" takes burn's kernel, then the affine
        // map in one pass.
        let odd = ConvTransposeOptions::new([2; 3], [1; 3], [0; 3], [1; 3], 1);
        assert!(transpose_geometry([1, 3, 2, 3, 4], [3, 4, 3, 3, 3], &odd).is_none());
        let (x, w) = (u([1, 3, 2, 3, 4]), u([3, 4, 3, 3, 3]));
        let y = burn::tensor::module::conv_transpose3d(x.clone(), w.clone(), None, odd.clone());
        let scale = Tensor::<1>::random([4], Distribution::Uniform(0.5, 2.0), &plain);
        let shift = Tensor::<1>::random([4], Distribution::Uniform(-0.5, 0.5), &plain);
        let r = y.random_like(Distribution::Uniform(-1.0, 1.0));
        let expect = affine_expected(y, &scale, &shift, Some(&r), true);
        let fused = conv_transpose3d_affine(x, w, scale, shift, Some(r), true, odd);
        let e = rel_err(fused, expect);
        assert!(
            e < 1e-5,
            "conv_transpose3d_affine through burn: rel err {e}"
        );
    }

    #[test]
    fn conv3d_and_its_gradients_match_burn() {
        // Odd sizes, a batch of 2, more output blocks than threads, both strides PSMNet uses.
        check_conv([2, 3, 5, 6, 7], [4, 3, 3, 3, 3], 1);
        check_conv([1, 4, 6, 9, 40], [5, 4, 3, 3, 3], 1);
        check_conv([2, 3, 6, 7, 9], [4, 3, 3, 3, 3], 2);
        check_conv([1, 2, 4, 5, 6], [1, 2, 3, 3, 3], 1);
        // Dilation 2 (PSMNet's layer4 in 2-D), a 1x3x3 kernel (how 2-D convolutions run here).
        check_conv_dilated([1, 3, 5, 8, 9], [4, 3, 3, 3, 3], 1, 2, 2);
        check_conv_dilated([1, 3, 1, 8, 9], [4, 3, 1, 3, 3], 2, 0, 1);
    }

    #[test]
    fn conv_transpose3d_and_its_gradients_match_burn() {
        let plain = Device::flex();
        let x = Tensor::<5>::random([2, 4, 3, 4, 5], Distribution::Uniform(-1.0, 1.0), &plain);
        let w = Tensor::<5>::random([4, 3, 3, 3, 3], Distribution::Uniform(-1.0, 1.0), &plain);
        let options = ConvTransposeOptions::new([2; 3], [1; 3], [1; 3], [1; 3], 1);
        let reference =
            burn::tensor::module::conv_transpose3d(x.clone(), w.clone(), None, options.clone());
        assert_eq!(reference.dims(), [2, 3, 6, 8, 10]);
        let g = reference.random_like(Distribution::Uniform(-1.0, 1.0));
        let device = Device::flex().autodiff();
        let ours = value_and_grads(&device, &x, &w, &g, |x, w| {
            conv_transpose3d(x, w, options.clone())
        });
        let theirs = value_and_grads(&device, &x, &w, &g, |x, w| {
            burn::tensor::module::conv_transpose3d(x, w, None, options.clone())
        });
        for (name, a, b) in [
            ("y", ours.0, theirs.0),
            ("dX", ours.1, theirs.1),
            ("dW", ours.2, theirs.2),
        ] {
            let e = rel_err(a, b);
            assert!(e < 2e-5, "conv_transpose3d: {name} rel err {e}");
        }
    }

    #[test]
    fn geometry_rejects_what_the_kernels_do_not_handle() {
        let x = [1, 3, 5, 6, 7];
        let w = [4, 3, 3, 3, 3];
        let ok = Geometry::of_conv(x, w, &ConvOptions::new([2; 3], [1; 3], [1; 3], 1)).unwrap();
        assert_eq!(ok.output, [3, 3, 4]);
        assert_eq!(ok.macs(), 4 * 36 * 81);
        assert_eq!(ok.offsets[0], vec![-1, 0, 1]);
        let dilated =
            Geometry::of_conv(x, w, &ConvOptions::new([1; 3], [2; 3], [2; 3], 1)).unwrap();
        assert_eq!(dilated.output, [5, 6, 7]);
        assert_eq!(dilated.offsets[2], vec![-2, 0, 2]);
        assert!(Geometry::of_conv(
            x,
            [4, 1, 3, 3, 3],
            &ConvOptions::new([1; 3], [1; 3], [1; 3], 3)
        )
        .is_none());
        // A kernel larger than the padded input has no output.
        assert!(Geometry::of_conv(
            [1, 3, 1, 1, 1],
            w,
            &ConvOptions::new([1; 3], [0; 3], [1; 3], 1)
        )
        .is_none());
    }
}
