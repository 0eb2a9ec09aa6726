//! The geometry of a convolution as a gather (input coordinate of each output position
//! and kernel tap), the shared raw output pointer of the parallel kernels, and the kernel
//! layout transform of the stride-1 input gradient.

use burn::backend::ops::ConvOptions;

/// One convolution as a gather: output position `o` (per dimension) reads input coordinate
/// `o * stride + offset` for each kernel tap's offset (out-of-range reads are zero padding).
/// A plain convolution has offsets `t * dilation - padding`. Input `[n, ci, d, h, w]`, kernel matrix
/// `[co, ci * taps]`, output `[n, co, od, oh, ow]`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct Geometry {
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
    pub(crate) fn of_conv(x: [usize; 5], w: [usize; 5], options: &ConvOptions<3>) -> Option<Self> {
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

    pub(crate) fn taps(&self) -> usize {
        self.offsets.iter().map(Vec::len).product()
    }

    /// Rows of the im2col matrix: one per (input channel, kernel tap).
    pub(crate) fn rows(&self) -> usize {
        self.ci * self.taps()
    }

    pub(crate) fn in_len(&self) -> usize {
        self.input.iter().product()
    }

    pub(crate) fn out_len(&self) -> usize {
        self.output.iter().product()
    }

    /// Multiply-accumulates of the forward (the backward's dX and dW cost the same each).
    #[cfg(test)]
    pub(crate) fn macs(&self) -> u64 {
        (self.n * self.co * self.out_len() * self.rows()) as u64
    }

    /// Output positions per im2col block: enough work per GEMM, at least a few blocks per
    /// thread for small volumes.
    pub(crate) fn block(&self) -> usize {
        let threads = rayon::current_num_threads().max(1);
        (self.out_len().div_ceil(4 * threads)).clamp(64, 1024)
    }
}

/// A raw pointer that rayon tasks may share; each task writes a disjoint part.
#[derive(Clone, Copy)]
pub(crate) struct SharedMut(pub(crate) *mut f32);
// SAFETY: every user writes only the rows of its own output block.
unsafe impl Send for SharedMut {}
unsafe impl Sync for SharedMut {}
impl SharedMut {
    pub(crate) fn get(self) -> *mut f32 {
        self.0
    }
}

/// Output indices `[lo, hi)` (of `n_out`) whose input coordinate `o * stride + offset` lies
/// inside `0 .. n_in`.
pub(crate) fn valid_range(
    offset: isize,
    stride: usize,
    n_in: usize,
    n_out: usize,
) -> (usize, usize) {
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

/// The kernel of the stride-1 input gradient: `w'[ci, co, a, b, c] = w[co, ci, ka-1-a, kb-1-b,
/// kc-1-c]`, so that `dX = conv3d(dy, w', padding k-1-p)`.
pub(crate) fn flip_transpose_kernel(w: &[f32], shape: [usize; 5]) -> Vec<f32> {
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
