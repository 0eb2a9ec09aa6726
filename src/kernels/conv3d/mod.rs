//! Fast CPU 3-D convolutions for the cost-volume aggregation, forward and backward.
//!
//! Why: burn-flex 0.22 has no tuned Conv3d weight gradient. burn's default computes dW as a
//! convolution whose *kernel* is the 48x64x128 output gradient, which runs at ~5 GFLOP/s against
//! ~40 for the forward (`shared/BURN-NOTES.md` §3), so a training step cost ~4x more per FLOP
//! than inference. This module computes
//!
//! - the weight gradient on AVX2 and AVX-512 CPUs with a direct channel-lane micro-kernel that reduces
//!   over output positions with 16 output channels x 6 (channel, tap) pairs in registers
//!   ([`weight_grad`]), elsewhere as blocked im2col + GEMM ([`im2col`]) (the `gemm` crate
//!   flex itself uses), the long reduction over output positions split across rayon threads;
//! - the input gradient of a stride-1 convolution as a forward convolution of the output
//!   gradient with the flipped, transposed kernel, of a strided one as the direct transposed
//!   convolution of the output gradient (`backend::strided_x_grad`);
//! - the forward of stride-1 convolutions (and so the stride-1 dX) with a direct AVX-512 or
//!   AVX2 micro-kernel that reads a padded copy of the input instead of an im2col matrix
//!   ([`direct`]); strided ones on AVX2 with the weight gradient's tile turned around, 16
//!   output channels x 6 positions ([`strided`]), elsewhere with blocked im2col + GEMM
//!   written straight into the output;
//! - with bf16 precision ([`crate::kernels::cpu::Precision::Bf16`]) on AMX CPUs, the forward
//!   (and so the input gradient) of every convolution with more than one output and more
//!   than 3 input channels, stride 1, strided and transposed, on AMX tiles ([`amx`]), and
//!   the weight gradients of those with more than one output channel ([`amx_weight_grad`]);
//!   on CPUs with AVX512-BF16 but no AMX, the same forwards with `vdpbf16ps` dot products
//!   ([`avx512_bf16`]; weight gradients fp32 there); the bf16 rounding and the channel-pair
//!   layout both read are one module ([`bf16`]);
//! - at inference, the BatchNorm folded into a per-channel scale and shift and applied, with
//!   the residual add and the ReLU, as the output is written ([`conv3d_affine`], [`Epilogue`]):
//!   burn's BatchNorm, add and ReLU each made a pass over the volume;
//! - the transposed convolution's gradients through the same kernels (its dX is a strided
//!   convolution, its dW a convolution weight gradient with the roles of input and output
//!   gradient swapped);
//! - 2-D convolutions too, as depth-1 3-D ones (`layers::conv2d_fast`).
//!
//! `guided-stereo bench --conv-ops` times each PSMNet layer against burn-flex's op (README
//! "Speed": on AVX-512 dW 2.5-5x faster, stride-1 forward and dX 2-3x, strided forward
//! 1.3-1.4x; on the AVX2 Zen 2 the lane kernels made dW 2.2-3.4x and strided forward 1.5x
//! faster than im2col + GEMM, `docs/results/avx2_dw/`).
//!
//! It plugs into burn as a backend extension (`Conv3dOps`): Flex runs these kernels, NdArray
//! runs burn's own ops, and the `Autodiff` implementation records a backward step that calls
//! them. Any other backend (wgpu) takes burn's `conv3d` unchanged, so the model runs anywhere.
//! Only f32 and groups 1 take the fast path (dilation 1 for the kernels' own dX); anything
//! else falls back to burn.

use burn::backend::ops::{ConvOptions, ConvTransposeOptions};
use burn::backend::{Dispatch, DispatchDevice};
use burn::prelude::*;

mod amx;
mod amx_weight_grad;
mod avx512_bf16;
mod backend;
mod backward;
mod bf16;
pub(crate) mod direct;
pub(crate) use direct::conv3d_forward_direct;
mod epilogue;
mod geometry;
mod im2col;
mod single;
mod strided;
mod weight_grad;
pub(crate) mod winograd;

pub(crate) use backend::{flex_f32, Conv3dOps};
pub(crate) use epilogue::Epilogue;
pub(crate) use geometry::{flip_transpose_kernel, valid_range, Geometry, SharedMut};
pub(crate) use im2col::{conv3d_forward, conv3d_weight_grad};
pub(crate) use single::conv3d_forward_single;

/// The fastest forward kernel for `g`: with bf16 precision on AMX the tile kernel
/// ([`amx::applies`]), on AVX512-BF16 without AMX the dot-product kernel
/// ([`avx512_bf16::applies`]); Winograd for fp32 stride-1 3x3x3 ones where
/// [`crate::kernels::cpu::Conv3dAlgorithm`] chooses it ([`winograd::applies`]); the
/// single-channel stencil for the classifiers, the direct kernel (AVX-512 or AVX2) for other stride-1 convolutions, the channel-lane kernel
/// for strided ones on AVX2 ([`strided::applies`]), im2col + GEMM otherwise.
pub(crate) fn forward_best(g: &Geometry, x: &[f32], w: &[f32]) -> Vec<f32> {
    forward_best_with(g, x, w, None)
}

/// [`forward_best`] followed by an [`Epilogue`]: fused into the direct kernel's write-out,
/// one in-place pass after the other kernels.
pub(crate) fn forward_best_with(
    g: &Geometry,
    x: &[f32],
    w: &[f32],
    epi: Option<&Epilogue<'_>>,
) -> Vec<f32> {
    if amx::applies(g) {
        return amx::conv3d_forward_amx(g, x, w, epi);
    }
    if avx512_bf16::applies(g) {
        return avx512_bf16::conv3d_forward_avx512_bf16(g, x, w, epi);
    }
    if winograd::applies(g) {
        return winograd::conv3d_forward_winograd(g, x, w, epi);
    }
    if direct::applies(g) && g.co > 1 {
        return conv3d_forward_direct(g, x, w, epi);
    }
    let mut out = if g.co == 1 && g.stride == [1; 3] {
        conv3d_forward_single(g, x, w)
    } else if strided::applies(g) {
        strided::conv3d_forward_strided(g, x, w)
    } else {
        conv3d_forward(g, x, w)
    };
    if let Some(e) = epi {
        e.apply_in_place(&mut out, g.co, g.out_len());
    }
    out
}

/// The fastest transposed-convolution kernel for `t`: with bf16 precision on AMX the tile
/// kernel ([`amx::applies_transposed`]), on AVX512-BF16 without AMX the dot-product one
/// ([`avx512_bf16::applies_transposed`]), else the direct one (callers check
/// [`direct::available`]).
pub(crate) fn transpose_best(
    t: &direct::TransposeGeometry,
    x: &[f32],
    w: &[f32],
    epi: Option<&Epilogue<'_>>,
) -> Vec<f32> {
    if amx::applies_transposed() {
        return amx::conv_transpose3d_amx(t, x, w, epi);
    }
    if avx512_bf16::applies_transposed() {
        return avx512_bf16::conv_transpose3d_avx512_bf16(t, x, w, epi);
    }
    direct::conv_transpose3d_direct(t, x, w, epi)
}

/// The fastest weight-gradient kernel for `g`: under bf16 the AMX one
/// ([`amx_weight_grad::applies`]), else the direct one on AVX2 and AVX-512 CPUs
/// ([`weight_grad::applies`]), im2col + GEMM otherwise.
pub(crate) fn weight_grad_best(g: &Geometry, x: &[f32], dy: &[f32]) -> Vec<f32> {
    if amx_weight_grad::applies(g) {
        amx_weight_grad::conv3d_weight_grad_amx(g, amx_weight_grad::Input::F32(x), dy)
    } else if weight_grad::applies(g) {
        weight_grad::conv3d_weight_grad_direct(g, x, dy)
    } else {
        conv3d_weight_grad(g, x, dy)
    }
}

/// Whether tensors on `device` take this module's kernels (Flex, NdArray, and autodiff over
/// them); other backends use burn's ops.
pub(crate) fn accelerated(device: &Device) -> bool {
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
pub(crate) fn fuses_inference(device: &Device) -> bool {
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
pub(crate) fn conv3d(x: Tensor<5>, weight: Tensor<5>, options: ConvOptions<3>) -> Tensor<5> {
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
pub(crate) fn conv_transpose3d(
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
pub(crate) fn conv3d_affine(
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
pub(crate) fn conv_transpose3d_affine(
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
    use super::backend::transpose_geometry;
    use super::*;
    use crate::kernels::cpu::Isa;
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
        let options = ConvOptions::new([stride; 3], [padding; 3], [dilation; 3], 1);
        check_conv_options(x_shape, w_shape, options);
    }

    fn check_conv_options(x_shape: [usize; 5], w_shape: [usize; 5], options: ConvOptions<3>) {
        let stride = options.stride;
        let plain = Device::flex();
        let x = Tensor::<5>::random(x_shape, Distribution::Uniform(-1.0, 1.0), &plain);
        let w = Tensor::<5>::random(w_shape, Distribution::Uniform(-1.0, 1.0), &plain);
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
                "conv {x_shape:?} * {w_shape:?} s{stride:?}: {name} rel err {e}"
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

    /// The geometry of a bf16 test case: kernels of depth 1 are 2-D (padding, dilation and
    /// stride in H and W only), the others 3-D.
    fn bf16_case(
        xs: [usize; 5],
        ws: [usize; 5],
        stride: usize,
        pad: usize,
        dil: usize,
    ) -> Geometry {
        let d = ws[2] == 1;
        let pad = if d { [0, pad, pad] } else { [pad; 3] };
        let dil = if d { [1, dil, dil] } else { [dil; 3] };
        let stride = if d { [1, stride, stride] } else { [stride; 3] };
        Geometry::of_conv(xs, ws, &ConvOptions::new(stride, pad, dil, 1)).unwrap()
    }

    /// `v` rounded to bf16 and back.
    fn bf16_rounded(v: &[f32]) -> Vec<f32> {
        v.iter()
            .map(|&q| bf16::from_bf16(bf16::to_bf16(q)))
            .collect()
    }

    /// A bf16 kernel's result `got` equals `want`, the fp32 sums of products of bf16-rounded
    /// values (what the tiles and dot products compute), to 2e-5 of its scale, and is bf16, not fp32: it differs from
    /// `exact` (the unrounded sums) by a bf16 amount.
    fn assert_bf16_sums(label: &str, got: &[f32], want: &[f32], exact: &[f32]) {
        let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
        assert!(scale > 0.1, "{label}: degenerate reference");
        assert_eq!(got.len(), want.len(), "{label}");
        let max_diff =
            |a: &[f32], b: &[f32]| a.iter().zip(b).fold(0f32, |m, (p, q)| m.max((p - q).abs()));
        let diff = max_diff(got, want);
        assert!(diff <= 2e-5 * scale, "{label}: max diff {diff} of {scale}");
        let rounding = max_diff(got, exact);
        assert!(
            rounding > 1e-4 * scale && rounding < 2e-2 * scale,
            "{label}: bf16 rounding {rounding} of {scale}"
        );
    }

    /// A forward-convolution kernel's signature.
    type ForwardKernel = fn(&Geometry, &[f32], &[f32], Option<&Epilogue<'_>>) -> Vec<f32>;

    /// A transposed-convolution kernel's signature.
    type TransposedKernel =
        fn(&direct::TransposeGeometry, &[f32], &[f32], Option<&Epilogue<'_>>) -> Vec<f32>;

    /// Of a bf16 kernel's two versions, the ones this CPU can run, by name: AVX512-BF16 dot
    /// products and AMX tiles (whatever GUIDED_STEREO_ISA says).
    fn bf16_kernels<K>(avx512bf16: K, amx: K) -> Vec<(&'static str, K)> {
        let mut kernels = Vec::new();
        if Isa::detect().has_avx512_bf16() {
            kernels.push(("avx512bf16", avx512bf16));
        }
        if Isa::detect().has_amx() {
            kernels.push(("amx", amx));
        }
        if kernels.is_empty() {
            crate::kernels::cpu::test_skipped(
                "this CPU has neither AVX512-BF16 nor AMX (with tile permission): the bf16 kernels never run here",
            );
        }
        kernels
    }

    #[test]
    fn bf16_kernels_equal_fp32_of_bf16_rounded_values() {
        let plain = Device::flex();
        // (input, kernel, padding, dilation): PSMNet's 32 -> 32 and 64 -> 32 3-D layers and a
        // 2-D 32 -> 64 one; input channels off the 32-channel tile and off the pairs (3, 5,
        // 33, 40: a zero-padded last pair, a second partial block), output channels off the
        // 32- and 8-channel blocks (48, 2, 17), batch 2, a row wider than a task (W 600),
        // 1x1x1, dilation 2, padding past the reach. Strided: PSMNet's hourglass 32 -> 64
        // (3-D, stride 2, odd and even sizes), its 2-D stride-2 3 -> 32 first convolution and
        // 1x1 stride-2 shortcut, stride 3.
        let cases = [
            ([1, 32, 4, 6, 20], [32, 32, 3, 3, 3], 1, 1, 1),
            ([2, 64, 3, 5, 9], [32, 64, 3, 3, 3], 1, 1, 1),
            ([1, 32, 1, 7, 37], [64, 32, 1, 3, 3], 1, 1, 1),
            ([1, 3, 3, 4, 5], [48, 3, 3, 3, 3], 1, 1, 1),
            ([1, 40, 2, 3, 600], [2, 40, 1, 3, 3], 1, 1, 1),
            ([2, 33, 3, 4, 5], [17, 33, 1, 1, 1], 1, 0, 1),
            ([1, 8, 5, 8, 9], [32, 8, 3, 3, 3], 1, 2, 2),
            ([1, 5, 3, 4, 5], [32, 5, 3, 3, 3], 1, 3, 1),
            ([1, 32, 6, 8, 20], [64, 32, 3, 3, 3], 2, 1, 1),
            ([2, 32, 5, 7, 9], [64, 32, 3, 3, 3], 2, 1, 1),
            ([1, 3, 1, 9, 40], [32, 3, 1, 3, 3], 2, 1, 1),
            ([1, 32, 1, 8, 10], [64, 32, 1, 1, 1], 2, 0, 1),
            ([1, 16, 7, 8, 11], [32, 16, 3, 3, 3], 3, 1, 2),
        ];
        let values = |t: &Tensor<5>| t.to_data().try_into_vec::<f32>().unwrap();
        let kernels: [ForwardKernel; 2] = [
            avx512_bf16::conv3d_forward_avx512_bf16,
            amx::conv3d_forward_amx,
        ];
        for (name, kernel) in bf16_kernels(kernels[0], kernels[1]) {
            for (xs, ws, stride, pad, dil) in cases {
                let g = bf16_case(xs, ws, stride, pad, dil);
                let x = Tensor::<5>::random(xs, Distribution::Uniform(-1.0, 1.0), &plain);
                let w = Tensor::<5>::random(ws, Distribution::Uniform(-1.0, 1.0), &plain);
                let (xv, wv) = (values(&x), values(&w));
                let label = format!("{name} {xs:?} * {ws:?} stride {stride} pad {pad} dil {dil}");
                assert_bf16_sums(
                    &label,
                    &kernel(&g, &xv, &wv, None),
                    &conv3d_forward(&g, &bf16_rounded(&xv), &bf16_rounded(&wv)),
                    &conv3d_forward(&g, &xv, &wv),
                );
            }
            // The epilogue is applied as the output is written, as in the direct kernel.
            let (xs, ws) = ([1, 32, 3, 4, 18], [32, 32, 3, 3, 3]);
            let x = Tensor::<5>::random(xs, Distribution::Uniform(-1.0, 1.0), &plain);
            let w = Tensor::<5>::random(ws, Distribution::Uniform(-1.0, 1.0), &plain);
            let options = ConvOptions::new([1; 3], [1; 3], [1; 3], 1);
            let g = Geometry::of_conv(xs, ws, &options).unwrap();
            let (xv, wv) = (values(&x), values(&w));
            let scale: Vec<f32> = (0..32).map(|o| 0.5 + o as f32 / 32.0).collect();
            let shift: Vec<f32> = (0..32).map(|o| o as f32 / 8.0 - 2.0).collect();
            let residual: Vec<f32> = (0..g.co * g.out_len())
                .map(|i| (i % 7) as f32 - 3.0)
                .collect();
            let epi = Epilogue {
                scale: &scale,
                shift: &shift,
                residual: Some(&residual),
                relu: true,
            };
            let mut want = kernel(&g, &xv, &wv, None);
            epi.apply_in_place(&mut want, g.co, g.out_len());
            let got = kernel(&g, &xv, &wv, Some(&epi));
            assert_eq!(got, want, "{name}: epilogue");
            assert!(got.contains(&0.0) && got.iter().any(|&v| v > 1.0));
        }
    }

    #[test]
    fn amx_weight_gradient_equals_fp32_of_bf16_rounded_values() {
        if !Isa::detect().has_amx() {
            crate::kernels::cpu::test_skipped(
                "this CPU has no AMX (or no tile permission): the AMX weight gradient never runs here",
            );
            return;
        }
        let plain = Device::flex();
        // (input, kernel, stride, padding, dilation): PSMNet's 64 -> 32 and 32 -> 32 3-D
        // layers, its hourglass 32 -> 64 stride 2 (odd and even sizes), a 2-D 32 -> 64 and its
        // stride-2 3 -> 32 first layer; channels off the 32-blocks (3, 5, 33, 40 in; 2, 17, 48
        // out), batch 2, a row wider than a chunk (W 600), 1x1x1, dilation 2, stride 3, and an
        // output range shorter than one tile multiply.
        for (xs, ws, stride, pad, dil) in [
            ([2, 64, 3, 5, 9], [32, 64, 3, 3, 3], 1, 1, 1),
            ([1, 32, 4, 6, 20], [32, 32, 3, 3, 3], 1, 1, 1),
            ([1, 32, 6, 8, 20], [64, 32, 3, 3, 3], 2, 1, 1),
            ([2, 32, 5, 7, 9], [64, 32, 3, 3, 3], 2, 1, 1),
            ([1, 32, 1, 7, 37], [64, 32, 1, 3, 3], 1, 1, 1),
            ([1, 3, 1, 9, 40], [32, 3, 1, 3, 3], 2, 1, 1),
            ([1, 3, 3, 4, 5], [48, 3, 3, 3, 3], 1, 1, 1),
            ([1, 40, 2, 3, 600], [2, 40, 1, 3, 3], 1, 1, 1),
            ([2, 33, 3, 4, 5], [17, 33, 1, 1, 1], 1, 0, 1),
            ([1, 8, 5, 8, 9], [32, 8, 3, 3, 3], 1, 2, 2),
            ([1, 16, 7, 8, 11], [32, 16, 3, 3, 3], 3, 1, 2),
            ([1, 5, 1, 2, 3], [32, 5, 1, 1, 1], 1, 0, 1),
        ] {
            let g = bf16_case(xs, ws, stride, pad, dil);
            let ys = [xs[0], ws[0], g.output[0], g.output[1], g.output[2]];
            let x = Tensor::<5>::random(xs, Distribution::Uniform(-1.0, 1.0), &plain);
            let dy = Tensor::<5>::random(ys, Distribution::Uniform(-1.0, 1.0), &plain);
            let values = |t: &Tensor<5>| t.to_data().try_into_vec::<f32>().unwrap();
            let (xv, dyv) = (values(&x), values(&dy));
            let label = format!("dW {xs:?} * {ws:?} stride {stride} pad {pad} dil {dil}");
            assert_bf16_sums(
                &label,
                &amx_weight_grad::conv3d_weight_grad_amx(
                    &g,
                    amx_weight_grad::Input::F32(&xv),
                    &dyv,
                ),
                &conv3d_weight_grad(&g, &bf16_rounded(&xv), &bf16_rounded(&dyv)),
                &conv3d_weight_grad(&g, &xv, &dyv),
            );
        }
    }

    #[test]
    fn saved_bf16_inputs_give_the_gradients_of_their_rounded_values() {
        use backend::{bf16_copy, bf16_saved_input, dims5, flex_f32, flex_tensor, restored_input};
        use burn::backend::Flex;
        use burn::tensor::DType;
        let value = |i: usize| ((i * 7919 % 1000) as f32 / 500.0 - 1.0) * 1.37;
        for (xs, ws, stride) in [
            ([2, 32, 3, 4, 9], [32, 32, 3, 3, 3], 1),
            ([1, 32, 5, 6, 9], [64, 32, 3, 3, 3], 2),
        ] {
            let options = ConvOptions::new([stride; 3], [1; 3], [1; 3], 1);
            let g = Geometry::of_conv(xs, ws, &options).unwrap();
            let ys = [xs[0], ws[0], g.output[0], g.output[1], g.output[2]];
            let xv: Vec<f32> = (0..xs.iter().product()).map(value).collect();
            let wv: Vec<f32> = (0..ws.iter().product()).map(|i| value(i + 3)).collect();
            let dyv: Vec<f32> = (0..ys.iter().product()).map(|i| value(i + 11)).collect();
            let (x, w, dy) = (
                flex_tensor(xv.clone(), xs),
                flex_tensor(wv.clone(), ws),
                flex_tensor(dyv.clone(), ys),
            );
            // fp32 precision (the tests'): the backward keeps the f32 input itself.
            assert!(bf16_saved_input(&x, &w, &options).is_none());
            let rounded = bf16_rounded(&xv);
            let saved = bf16_copy(&xv, xs);
            assert_eq!((saved.dtype(), dims5(&saved)), (DType::BF16, Some(xs)));
            let back = restored_input(&saved).unwrap();
            assert_eq!(flex_f32(&back).unwrap().as_ref(), &rounded[..]);
            // The AMX weight gradient reads the bits as they are: the gradient of the f32
            // values, to the bit (it rounds them so itself).
            if !Isa::detect().has_amx() {
                crate::kernels::cpu::test_skipped(
                    "this CPU has no AMX: the AMX weight gradient of the saved bf16 input is not checked",
                );
            } else {
                let bits: Vec<u16> = xv.iter().map(|&v| bf16::to_bf16(v)).collect();
                use amx_weight_grad::{conv3d_weight_grad_amx, Input};
                assert_eq!(
                    conv3d_weight_grad_amx(&g, Input::Bf16(&bits), &dyv),
                    conv3d_weight_grad_amx(&g, Input::F32(&xv), &dyv),
                    "stride {stride}"
                );
            }
            // Where it does not run (fp32 here), the f32 values are restored for the kernel
            // that does; the input gradient reads only the input's shape.
            let dw =
                Flex::gs_conv3d_weight_grad(saved.clone(), w.clone(), dy.clone(), options.clone());
            assert_eq!(
                flex_f32(&dw).unwrap().as_ref(),
                &weight_grad_best(&g, &rounded, &dyv)[..]
            );
            let dx = Flex::gs_conv3d_x_grad(saved, w.clone(), dy.clone(), options.clone());
            let want = Flex::gs_conv3d_x_grad(x, w, dy, options);
            assert_eq!(flex_f32(&dx).unwrap(), flex_f32(&want).unwrap());
        }
    }

    #[test]
    fn bf16_transposed_convolutions_equal_fp32_of_bf16_rounded_values() {
        let kernels: [TransposedKernel; 2] = [
            avx512_bf16::conv_transpose3d_avx512_bf16,
            amx::conv_transpose3d_amx,
        ];
        let plain = Device::flex();
        // PSMNet's up-sampling 64 -> 32 and 64 -> 64 (k3 s2 p1 po1), channels off the 32-channel
        // blocks (40 in, 17 out), a row wider than a task, a batch of 2, k4 s2 p1 and k2 s2.
        for (name, kernel) in bf16_kernels(kernels[0], kernels[1]) {
            for (xs, ws, stride, pad, pad_out) in [
                ([1, 64, 3, 4, 9], [64, 32, 3, 3, 3], 2, 1, 1),
                ([2, 64, 2, 3, 5], [64, 64, 3, 3, 3], 2, 1, 1),
                ([1, 40, 2, 3, 300], [40, 17, 3, 3, 3], 2, 1, 1),
                ([1, 32, 3, 4, 5], [32, 32, 4, 4, 4], 2, 1, 0),
                ([1, 32, 2, 3, 4], [32, 33, 2, 2, 2], 2, 0, 0),
            ] {
                let options =
                    ConvTransposeOptions::new([stride; 3], [pad; 3], [pad_out; 3], [1; 3], 1);
                let t = transpose_geometry(xs, ws, &options).expect("a direct geometry");
                let x = Tensor::<5>::random(xs, Distribution::Uniform(-1.0, 1.0), &plain);
                let w = Tensor::<5>::random(ws, Distribution::Uniform(-1.0, 1.0), &plain);
                let values = |t: &Tensor<5>| t.to_data().try_into_vec::<f32>().unwrap();
                let (xv, wv) = (values(&x), values(&w));
                let (rx, rw) = (bf16_rounded(&xv), bf16_rounded(&wv));
                assert_bf16_sums(
                    &format!("{name} transposed {xs:?} * {ws:?}"),
                    &kernel(&t, &xv, &wv, None),
                    &direct::conv_transpose3d_direct_with(Isa::Avx2, &t, &rx, &rw, None),
                    &direct::conv_transpose3d_direct_with(Isa::Avx2, &t, &xv, &wv, None),
                );
            }
        }
    }

    #[test]
    fn bf16_rounding_is_to_nearest_even() {
        // 1 + 2^-8 is halfway between bf16 1.0 and 1 + 2^-7: ties go to the even mantissa.
        assert_eq!(bf16::to_bf16(1.0), 0x3F80);
        assert_eq!(bf16::to_bf16(1.0 + 1.0 / 256.0), 0x3F80);
        assert_eq!(bf16::to_bf16(1.0 + 3.0 / 256.0), 0x3F82);
        assert_eq!(bf16::to_bf16(1.0 + 1.5 / 256.0), 0x3F81);
        assert_eq!(bf16::to_bf16(-2.5), 0xC020);
        assert!(bf16::from_bf16(bf16::to_bf16(f32::NAN)).is_nan());
        assert_eq!(bf16::from_bf16(bf16::to_bf16(f32::INFINITY)), f32::INFINITY);
        assert_eq!(bf16::from_bf16(bf16::to_bf16(f32::MAX)), f32::INFINITY);
        // The vector conversions (AVX-512 on this CPU if it has it, the scalar loop
        // otherwise, and for strided runs) round every value as `to_bf16`: ties, NaNs,
        // infinities, overflow, subnormals, signed zeros, and lengths off the 16 lanes.
        let special = [
            1.0 + 1.0 / 256.0,
            1.0 + 3.0 / 256.0,
            -2.5,
            f32::NAN,
            -f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MAX,
            f32::MIN,
            1e-40,
            -1e-40,
            0.0,
            -0.0,
        ];
        let values: Vec<f32> = (0..83)
            .map(|i| {
                special
                    .get(i % 20)
                    .copied()
                    .unwrap_or((i as f32 * 0.737).sin() * 1e3)
            })
            .collect();
        let bits = |v: &[f32]| v.iter().map(|&x| bf16::to_bf16(x)).collect::<Vec<u16>>();
        for len in [0, 5, 16, 37, 83] {
            for step in [1, 2] {
                let n = if step == 1 { len } else { len / 2 };
                let src: Vec<f32> = values[..len].iter().step_by(step).copied().collect();
                let want = bits(&src[..n]);
                let mut got = vec![0u16; n];
                bf16::round_run(&mut got, &values, step);
                assert_eq!(got, want, "round_run len {n} step {step}");
                let high: Vec<f32> = values.iter().rev().copied().collect();
                let mut pairs = vec![0u32; n];
                bf16::pair_run(&mut pairs, &values, Some(&high), step);
                let want_high = bits(&high.iter().step_by(step).copied().collect::<Vec<_>>()[..n]);
                let expect: Vec<u32> = want
                    .iter()
                    .zip(&want_high)
                    .map(|(&l, &h)| l as u32 | (h as u32) << 16)
                    .collect();
                assert_eq!(pairs, expect, "pair_run len {n} step {step}");
                bf16::pair_run(&mut pairs, &values, None, step);
                assert_eq!(pairs, want.iter().map(|&l| l as u32).collect::<Vec<_>>());
            }
        }
    }

    #[test]
    fn direct_kernel_equals_im2col_gemm() {
        // Every micro-kernel this CPU can run (AVX2, AVX-512), whatever GUIDED_STEREO_ISA says.
        let isas: Vec<Isa> = Isa::available()
            .into_iter()
            .filter(|i| i.has_avx2())
            .collect();
        if isas.is_empty() {
            crate::kernels::cpu::test_skipped(
                "this CPU has no AVX2: the direct kernel never runs here",
            );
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
            let b = conv3d_forward(&g, &xv, &wv);
            let scale = b.iter().fold(0f32, |m, v| m.max(v.abs()));
            assert!(scale > 0.1, "{xs:?} * {ws:?}: degenerate reference");
            let mut outputs = Vec::new();
            for &isa in &isas {
                let a = direct::conv3d_forward_direct_with(isa, &g, &xv, &wv, None);
                assert_eq!(a.len(), b.len());
                let diff = a
                    .iter()
                    .zip(&b)
                    .fold(0f32, |m, (p, q)| m.max((p - q).abs()));
                assert!(
                    diff <= 2e-5 * scale,
                    "{isa:?} {xs:?} * {ws:?} pad {pad:?} dil {dil:?}: max diff {diff} of {scale}"
                );
                outputs.push(a);
            }
            // The AVX2 sub-tiles add in the AVX-512 tile's order: the same bits.
            assert!(outputs.windows(2).all(|w| w[0] == w[1]), "{xs:?} * {ws:?}");
        }
        if isas.len() < 2 {
            crate::kernels::cpu::test_skipped(
                "this CPU has no AVX-512: the AVX2 and AVX-512 micro-kernels' same-bits check compares nothing",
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
        if !direct::available() {
            crate::kernels::cpu::test_skipped(
                "this CPU has no AVX2: the direct transposed kernels never run here (burn's path only)",
            );
        } else if !Isa::detect().has_avx512() {
            crate::kernels::cpu::test_skipped(
                "this CPU has no AVX-512: the AVX-512 transposed micro-kernel never runs here",
            );
        }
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
            let want =
                burn::tensor::module::conv_transpose3d(x.clone(), w.clone(), None, options.clone());
            if direct::available() {
                let t = transpose_geometry(xs, ws, &options);
                assert!(t.is_some(), "{xs:?} {ws:?}");
                // Each micro-kernel this CPU has, directly.
                let values = |t: &Tensor<5>| t.to_data().try_into_vec::<f32>().unwrap();
                let (xv, wv, wantv) = (values(&x), values(&w), values(&want));
                let scale = wantv.iter().fold(0f32, |m, v| m.max(v.abs()));
                for isa in Isa::available().into_iter().filter(|i| i.has_avx2()) {
                    let got = direct::conv_transpose3d_direct_with(
                        isa,
                        t.as_ref().unwrap(),
                        &xv,
                        &wv,
                        None,
                    );
                    let diff = got
                        .iter()
                        .zip(&wantv)
                        .fold(0f32, |m, (p, q)| m.max((p - q).abs()));
                    assert!(diff <= 2e-5 * scale, "{isa:?} {xs:?} * {ws:?}: {diff}");
                }
            }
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
        // 8 or more output channels: the direct weight gradient on AVX2 and AVX-512 CPUs.
        check_conv([1, 3, 4, 5, 6], [12, 3, 3, 3, 3], 1);
        check_conv([2, 5, 6, 7, 9], [20, 5, 3, 3, 3], 2);
        // Even sizes at stride 2: the input gradient takes the direct transposed kernel.
        check_conv([2, 4, 6, 8, 10], [12, 4, 3, 3, 3], 2);
        check_conv_options(
            [1, 3, 1, 8, 10],
            [16, 3, 1, 3, 3],
            ConvOptions::new([1, 2, 2], [0, 1, 1], [1; 3], 1),
        );
    }

    #[test]
    fn channel_lane_kernels_equal_im2col_gemm() {
        // The direct weight gradient and the strided forward (any stride works for both).
        if !Isa::detect().has_avx2() {
            crate::kernels::cpu::test_skipped(
                "this CPU has no AVX2: the channel-lane kernels never run here",
            );
            return;
        }
        let plain = Device::flex();
        // (input, kernel, stride, padding, dilation): output channels off the 16-lane tile
        // (8, 12, 20) and on it (32), (channel, tap) pairs off the 6-pair group (3 x 27, 2 x 9,
        // 5 x 1), runs longer than one call (W 600), a batch of 2, the strides PSMNet uses
        // (2 in all dimensions, 2 in H and W only for 2-D), dilation 2, no padding, padding
        // past the kernel's reach, 1x1x1.
        for (xs, ws, stride, pad, dil) in [
            ([2, 3, 5, 6, 7], [12, 3, 3, 3, 3], 1, 1, 1),
            ([1, 16, 6, 9, 40], [32, 16, 3, 3, 3], 1, 1, 1),
            ([1, 4, 1, 3, 600], [8, 4, 1, 3, 3], 1, 1, 1),
            ([1, 3, 5, 8, 9], [20, 3, 3, 3, 3], 1, 2, 2),
            ([1, 2, 1, 8, 9], [9, 2, 1, 3, 3], 1, 0, 1),
            ([2, 5, 3, 4, 5], [16, 5, 1, 1, 1], 1, 0, 1),
            ([1, 3, 3, 4, 5], [8, 3, 3, 3, 3], 1, 3, 1),
            ([2, 6, 7, 9, 12], [20, 6, 3, 3, 3], 2, 1, 1),
            ([1, 3, 1, 17, 33], [32, 3, 1, 3, 3], 2, 1, 1),
            ([1, 4, 6, 7, 8], [12, 4, 3, 3, 3], 2, 2, 2),
        ] {
            let x = Tensor::<5>::random(xs, Distribution::Uniform(-1.0, 1.0), &plain);
            let w = Tensor::<5>::random(ws, Distribution::Uniform(-1.0, 1.0), &plain);
            let d = ws[2] == 1;
            let stride = if d { [1, stride, stride] } else { [stride; 3] };
            let pad = if d { [0, pad, pad] } else { [pad; 3] };
            let dil = if d { [1, dil, dil] } else { [dil; 3] };
            let options = ConvOptions::new(stride, pad, dil, 1);
            let g = Geometry::of_conv(xs, ws, &options).unwrap();
            let y = burn::tensor::module::conv3d(x.clone(), w.clone(), None, options);
            let values = |t: &Tensor<5>| t.to_data().try_into_vec::<f32>().unwrap();
            let dy = values(&y.random_like(Distribution::Uniform(-1.0, 1.0)));
            let (xv, wv) = (values(&x), values(&w));
            let pairs = [
                (
                    "dW",
                    weight_grad::conv3d_weight_grad_direct(&g, &xv, &dy),
                    conv3d_weight_grad(&g, &xv, &dy),
                ),
                (
                    "forward",
                    strided::conv3d_forward_strided(&g, &xv, &wv),
                    conv3d_forward(&g, &xv, &wv),
                ),
            ];
            for (name, a, b) in pairs {
                assert_eq!(a.len(), b.len());
                let scale = b.iter().fold(0f32, |m, v| m.max(v.abs()));
                assert!(scale > 0.1, "{xs:?} * {ws:?}: degenerate reference");
                let diff = a
                    .iter()
                    .zip(&b)
                    .fold(0f32, |m, (p, q)| m.max((p - q).abs()));
                assert!(
                    diff <= 2e-5 * scale,
                    "{name} {xs:?} * {ws:?} stride {stride:?} pad {pad:?} dil {dil:?}: max diff {diff} of {scale}"
                );
            }
        }
    }

    #[test]
    fn conv_transpose3d_and_its_gradients_match_burn() {
        let plain = Device::flex();
        // 10 input channels: the weight gradient (a convolution's, with 10 "output" channels)
        // takes the direct kernel on AVX2 CPUs.
        let x = Tensor::<5>::random([2, 10, 3, 4, 5], Distribution::Uniform(-1.0, 1.0), &plain);
        let w = Tensor::<5>::random([10, 3, 3, 3, 3], Distribution::Uniform(-1.0, 1.0), &plain);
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
