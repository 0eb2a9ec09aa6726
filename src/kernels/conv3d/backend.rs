//! The burn backend extension [`Conv3dOps`]: burn's own ops as default bodies, this
//! module's kernels on Flex (f32, groups 1), burn's ops on NdArray.

// burn-ndarray is deprecated in burn 0.22, and the extension must still name it for users who
// build with the `ndarray` feature.
#![allow(deprecated)]

use burn::backend::flex::FlexTensor;
use burn::backend::ops::ModuleOps;
use burn::backend::ops::{ConvOptions, ConvTransposeOptions};
use burn::backend::tensor::FloatTensor;
use burn::backend::TensorMetadata;
use burn::backend::{backend_extension, Backend, Flex};
use burn::tensor::{DType, TensorData};

use super::amx_weight_grad;
use super::bf16::{from_bf16, round_run};
use super::{
    direct, flip_transpose_kernel, forward_best, forward_best_with, transpose_best,
    weight_grad_best, Epilogue, Geometry,
};
use half::slice::HalfFloatSliceExt;
use rayon::prelude::*;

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
pub(crate) fn f32_data(t: &FlexTensor) -> Option<(std::borrow::Cow<'_, [f32]>, [usize; 5])> {
    let shape = dims5(t)?;
    Some((flex_f32(t)?, shape))
}

pub(crate) fn flex_tensor(values: Vec<f32>, shape: [usize; 5]) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape))
}

/// Backend operations behind [`conv3d`] and [`conv_transpose3d`]: the default bodies are
/// burn's own ops; Flex overrides them with the kernels above and Autodiff records a
/// backward step that uses them.
#[backend_extension(Flex, NdArray: cfg(feature = "ndarray"), Autodiff)]
pub(crate) trait Conv3dOps: Backend {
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

    /// What the backward of [`Conv3dOps::gs_conv3d`] keeps of its input `x`: `x` itself
    /// (burn's default, every fp32 path); on Flex a bf16 copy where the weight gradient will
    /// round `x` to bf16 anyway ([`bf16_saved_input`]).
    fn gs_conv3d_saved_input(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        options: ConvOptions<3>,
    ) -> FloatTensor<Self> {
        let _ = (weight, options);
        x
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
pub(crate) struct Affine<B: Backend> {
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
pub(crate) fn affine_reference<B: Backend>(y: FloatTensor<B>, affine: Affine<B>) -> FloatTensor<B> {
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
            let x = restored_input(&x).unwrap_or(x);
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
            let x = restored_input(&x).unwrap_or(x);
            <Flex as ModuleOps<Flex>>::conv3d_weight_backward(x, weight, output_grad, options)
        })
    }

    fn gs_conv3d_saved_input(
        x: FlexTensor,
        weight: FlexTensor,
        options: ConvOptions<3>,
    ) -> FlexTensor {
        bf16_saved_input(&x, &weight, &options).unwrap_or(x)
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
pub(crate) fn transpose_geometry(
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
pub(crate) fn flex_transpose(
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
    let out = transpose_best(&t, &xs, &ws, epi.as_ref());
    Some(flex_tensor(out, [t.n, t.co, od, oh, ow]))
}

/// The fused convolution + [`Affine`] on Flex, burn's ops where the fast path does not apply.
pub(crate) fn flex_conv_affine(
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
pub(crate) struct AffineValues<'a> {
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
pub(crate) fn flex_forward_affine(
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
pub(crate) fn flex_affine(y: &FlexTensor, affine: &Affine<Flex>) -> Option<FlexTensor> {
    let (ys, yd) = f32_data(y)?;
    let (co, len) = (yd[1], ys.len());
    let values = AffineValues::of(affine, co, len)?;
    let mut out = ys.into_owned();
    values
        .epilogue()
        .apply_in_place(&mut out, co, len / (yd[0] * co).max(1));
    Some(flex_tensor(out, yd))
}

/// [`conv3d_forward`] on Flex tensors; `None` where the fast path does not apply.
pub(crate) fn flex_forward(
    x: &FlexTensor,
    w: &FlexTensor,
    options: &ConvOptions<3>,
) -> Option<FlexTensor> {
    let ((xs, xd), (ws, wd)) = (f32_data(x)?, f32_data(w)?);
    let g = Geometry::of_conv(xd, wd, options)?;
    let [od, oh, ow] = g.output;
    Some(flex_tensor(
        forward_best(&g, &xs, &ws),
        [g.n, g.co, od, oh, ow],
    ))
}

/// Input gradient: stride 1 as `conv3d(dy, flip_transpose(w), padding k-1-p)`, strided as
/// the direct transposed convolution ([`strided_x_grad`]); `None` for unsupported cases.
pub(crate) fn flex_x_grad(
    x: &FlexTensor,
    w: &FlexTensor,
    dy: &FlexTensor,
    options: &ConvOptions<3>,
) -> Option<FlexTensor> {
    if options.dilation != [1, 1, 1] || options.groups != 1 {
        return None;
    }
    let xd = dims5(x)?;
    let ((ws, wd), (gs, gd)) = (f32_data(w)?, f32_data(dy)?);
    if options.stride != [1, 1, 1] {
        return strided_x_grad(xd, (&ws, wd), (&gs, gd), options);
    }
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

/// [`weight_grad_best`] on Flex tensors; `None` where the fast path does not apply.
pub(crate) fn flex_weight_grad(
    x: &FlexTensor,
    w: &FlexTensor,
    dy: &FlexTensor,
    options: &ConvOptions<3>,
) -> Option<FlexTensor> {
    let ((gs, gd), xd, wd) = (f32_data(dy)?, dims5(x)?, dims5(w)?);
    let g = Geometry::of_conv(xd, wd, options)?;
    if [g.n, g.co, g.output[0], g.output[1], g.output[2]] != gd {
        return None;
    }
    // A saved input of `bf16_saved_input`: the AMX kernel reads its bits as they are; any
    // other kernel gets its f32 values.
    if amx_weight_grad::applies(&g) {
        use amx_weight_grad::{conv3d_weight_grad_amx, Input};
        if let Some(dw) = with_bf16_bits(x, |h| conv3d_weight_grad_amx(&g, Input::Bf16(h), &gs)) {
            return Some(flex_tensor(dw, wd));
        }
    }
    let restored = restored_input(x);
    let xs = flex_f32(restored.as_ref().unwrap_or(x))?;
    Some(flex_tensor(weight_grad_best(&g, &xs, &gs), wd))
}

/// The input gradient of a strided convolution: the transposed convolution of `dy` by the
/// same kernel (`[co, ci, k]` is a transposed kernel `[ci', co', k]` with the roles
/// swapped), with the output padding that gives back the input's size. Runs on the direct
/// transposed kernel when its geometry fits (PSMNet's stride-2 layers: an input `stride`
/// times the output), `None` otherwise (burn's op). Why: burn-flex's scatter ran the
/// hourglasses' stride-2 dX at ~73 GFLOP/s on the AVX2 Zen 2, where the direct transposed
/// kernel runs the up-sampling forward at ~120 (`bench --conv-ops`,
/// `docs/results/avx2_dw/`): conv1 s2 dX 0.070 -> 0.041 s there. On AVX-512 CPUs it is the
/// same operation at the same shapes as the up-sampling forward (conv1's dX is conv6's 64 ->
/// 32 transposed convolution), where the direct kernel replaced that scatter measured faster;
/// the dX itself was not timed there (no AVX-512 CPU was at hand when it was written).
fn strided_x_grad(
    xd: [usize; 5],
    (ws, wd): (&[f32], [usize; 5]),
    (gs, gd): (&[f32], [usize; 5]),
    options: &ConvOptions<3>,
) -> Option<FlexTensor> {
    let (begin, end) = (options.padding_begin(), options.padding_end());
    if begin != end {
        return None;
    }
    let mut padding_out = [0; 3];
    for i in 0..3 {
        let (s, k, p) = (options.stride[i], wd[2 + i], begin[i]);
        // Transposed size without output padding: (in - 1) * s - 2p + k.
        let base = ((gd[2 + i].max(1) - 1) * s + k).checked_sub(2 * p)?;
        padding_out[i] = xd[2 + i].checked_sub(base).filter(|&po| po < s)?;
    }
    let t_opts = ConvTransposeOptions::new(options.stride, begin, padding_out, [1; 3], 1);
    let t = transpose_geometry(gd, wd, &t_opts)?;
    if t.co != xd[1] || t.output() != [xd[2], xd[3], xd[4]] || t.n != xd[0] {
        return None;
    }
    Some(flex_tensor(transpose_best(&t, gs, ws, None), xd))
}

/// A bf16 copy of a convolution's f32 input `x` (nearest even, [`super::bf16::to_bf16`])
/// for its backward to keep, where its weight gradient runs on AMX
/// ([`amx_weight_grad::applies`]): that kernel rounds `x` so itself, so the gradient is the
/// same to the bit, and the copy is half the memory. The input gradient reads only its shape;
/// `flex_weight_grad` reads the bf16 values as they are. Why: a training step's peak RSS is
/// mostly the inputs the backward keeps, and in bf16 training PyTorch's autocast keeps bf16
/// ones (issue 14: peak RSS no higher than PyTorch's). `None` (keep `x`) elsewhere.
pub(crate) fn bf16_saved_input(
    x: &FlexTensor,
    w: &FlexTensor,
    options: &ConvOptions<3>,
) -> Option<FlexTensor> {
    let ((xs, xd), wd) = (f32_data(x)?, dims5(w)?);
    let g = Geometry::of_conv(xd, wd, options)?;
    if !amx_weight_grad::applies(&g) {
        return None;
    }
    Some(bf16_copy(&xs, xd))
}

/// `xs` rounded to bf16 ([`round_run`]) as a bf16 Flex tensor of `shape`.
pub(crate) fn bf16_copy(xs: &[f32], shape: [usize; 5]) -> FlexTensor {
    let mut h = vec![half::bf16::ZERO; xs.len()];
    h.par_chunks_mut(1 << 14)
        .zip(xs.par_chunks(1 << 14))
        .for_each(|(dst, src)| round_run(dst.reinterpret_cast_mut(), src, 1));
    FlexTensor::from_data(TensorData::new(h, shape))
}

/// `f` of the bits of a bf16 tensor (a [`bf16_saved_input`]); `None` for other dtypes.
fn with_bf16_bits<R>(x: &FlexTensor, f: impl FnOnce(&[u16]) -> R) -> Option<R> {
    if x.dtype() != DType::BF16 {
        return None;
    }
    let x = x.to_contiguous();
    Some(f(x.as_slice::<half::bf16>()?.reinterpret_cast()))
}

/// The f32 values of a bf16 tensor from [`bf16_saved_input`] (exact), for the ops that take
/// f32 only; `None` for other dtypes.
pub(crate) fn restored_input(x: &FlexTensor) -> Option<FlexTensor> {
    let shape = dims5(x)?;
    let values = with_bf16_bits(x, |h| {
        let mut values = vec![0f32; h.len()];
        values
            .par_chunks_mut(1 << 14)
            .zip(h.par_chunks(1 << 14))
            .for_each(|(dst, src)| {
                for (d, &s) in dst.iter_mut().zip(src) {
                    *d = from_bf16(s);
                }
            });
        values
    })?;
    Some(flex_tensor(values, shape))
}

/// The 5-D shape of a Flex tensor, `None` for other ranks.
pub(crate) fn dims5(t: &FlexTensor) -> Option<[usize; 5]> {
    let shape = t.shape();
    (shape.num_dims() == 5).then(|| shape.dims::<5>())
}

#[cfg(feature = "ndarray")]
impl Conv3dOps for burn::backend::NdArray {}
