//! Small building blocks shared by the 2-D feature extractor and the 3-D aggregation:
//! convolution + BatchNorm pairs named like the official `convbn` / `convbn_3d` helpers.

use burn::nn::conv::{
    Conv2d, Conv2dConfig, Conv3d, Conv3dConfig, ConvTranspose3d, ConvTranspose3dConfig,
};
use burn::nn::{BatchNorm, BatchNormConfig, Initializer, PaddingConfig2d, PaddingConfig3d};
use burn::prelude::*;
use burn::tensor::activation::relu;
use burn::tensor::ops::{ConvOptions, ConvTransposeOptions};
use rayon::prelude::*;

/// The options of a bias-free `Conv3d` module with explicit (or no) padding, the case the
/// fast kernels take; `None` otherwise.
fn conv3d_options(conv: &Conv3d) -> Option<ConvOptions<3>> {
    let padding = match conv.padding {
        PaddingConfig3d::Explicit(d, h, w) => [d, h, w],
        PaddingConfig3d::Valid => [0; 3],
        _ => return None,
    };
    if conv.bias.is_some() {
        return None;
    }
    Some(ConvOptions::new(
        conv.stride,
        padding,
        conv.dilation,
        conv.groups,
    ))
}

/// The options of a bias-free `Conv2d` module run as a depth-1 3-D convolution; `None`
/// where the fast kernels do not apply.
fn conv2d_options(conv: &Conv2d) -> Option<ConvOptions<3>> {
    let (top, left, bottom, right) = match conv.padding {
        PaddingConfig2d::Explicit(t, l, b, r) => (t, l, b, r),
        PaddingConfig2d::Valid => (0, 0, 0, 0),
        _ => return None,
    };
    if conv.bias.is_some() {
        return None;
    }
    Some(ConvOptions::new_with_padding(
        [1, conv.stride[0], conv.stride[1]],
        [(0, 0), (top, bottom), (left, right)],
        [1, conv.dilation[0], conv.dilation[1]],
        conv.groups,
    ))
}

/// Runs a bias-free `Conv3d` module through [`crate::kernels::conv3d::conv3d`] (fast CPU kernels and
/// weight gradient); other configurations take the module's own forward.
pub(crate) fn conv3d_fast(conv: &Conv3d, x: Tensor<5>) -> Tensor<5> {
    match conv3d_options(conv) {
        Some(options) => crate::kernels::conv3d::conv3d(x, conv.weight.val(), options),
        None => conv.forward(x),
    }
}

/// Runs a bias-free `Conv2d` module as a depth-1 [`crate::kernels::conv3d::conv3d`] (fast CPU kernels
/// and weight gradient, measured in `bench --train`); other configurations take the module's
/// own forward.
pub(crate) fn conv2d_fast(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    match conv2d_options(conv) {
        Some(options) => {
            let weight = conv.weight.val().unsqueeze_dim::<5>(2);
            crate::kernels::conv3d::conv3d(x.unsqueeze_dim::<5>(2), weight, options)
                .squeeze_dim::<4>(2)
        }
        None => conv.forward(x),
    }
}

/// A BatchNorm's inference map as one multiply-add per channel: `(gamma / sqrt(var + eps),
/// beta - mean * gamma / sqrt(var + eps))`, so that `bn(y) = y * scale + shift`.
pub(crate) fn folded_batch_norm(bn: &BatchNorm) -> (Tensor<1>, Tensor<1>) {
    let scale = bn.gamma.val() / (bn.running_var.value() + bn.epsilon).sqrt();
    let shift = bn.beta.val() - bn.running_mean.value() * scale.clone();
    (scale, shift)
}

/// Whether a layer on `device` runs the fused inference kernels (convolution, folded
/// BatchNorm, residual and ReLU in one pass): burn-flex without autodiff. Under autodiff the
/// layers keep burn's BatchNorm (training statistics, gradients), and on other backends
/// burn's ops.
fn fused_inference(device: &Device) -> bool {
    crate::kernels::conv3d::fuses_inference(device)
}

/// `act(bn(y) [+ residual])` outside the fused inference kernels: in training on Flex the
/// BatchNorm (and a ReLU right after it) in fused passes
/// ([`crate::kernels::batch_norm::batch_norm_train`]), else burn's module and ops.
fn bn_residual_act<const D: usize>(
    bn: &BatchNorm,
    y: Tensor<D>,
    residual: Option<Tensor<D>>,
    relu_out: bool,
) -> Tensor<D> {
    let fuse_relu = relu_out && residual.is_none();
    if let Some(y) = crate::kernels::batch_norm::batch_norm_train(bn, &y, fuse_relu) {
        return match residual {
            Some(r) if relu_out => relu(y + r),
            Some(r) => y + r,
            None => y,
        };
    }
    let y = bn.forward(y);
    let y = match residual {
        Some(r) => y + r,
        None => y,
    };
    if relu_out {
        relu(y)
    } else {
        y
    }
}

/// `Tensor::cat(parts, 1)` of `[B, C_k, H, W]` tensors. Decision: at inference on the CPU
/// backend the planes are copied in parallel into a buffer whose pages the workers touch
/// first ([`crate::kernels::par_zeroed`]); burn's cat copied the feature extractor's
/// 320-channel concatenation on one thread while the other waited (about 60 ms of a guided
/// Motorcycle frame on a 2-core Zen 3 EPYC, `perf`). Same values either way.
pub(crate) fn cat_channels(parts: Vec<Tensor<4>>) -> Tensor<4> {
    let device = parts[0].device();
    let [b, _, h, w] = parts[0].dims();
    let same = parts
        .iter()
        .all(|p| matches!(p.dims(), [pb, _, ph, pw] if [pb, ph, pw] == [b, h, w]));
    if !(fused_inference(&device) && same) {
        return Tensor::cat(parts, 1);
    }
    let channels: Vec<usize> = parts.iter().map(|p| p.dims()[1]).collect();
    // The parts' values in parallel too: a part still shared is copied by `into_data`.
    let Ok(values) = parts
        .par_iter()
        .map(|p| p.clone().into_data().try_into_vec::<f32>())
        .collect::<std::result::Result<Vec<Vec<f32>>, _>>()
    else {
        return Tensor::cat(parts, 1);
    };
    drop(parts);
    let c: usize = channels.iter().sum();
    // Output plane `k` (item k / c, channel k % c) from its part's plane.
    let mut source = Vec::with_capacity(c);
    for (part, &ck) in channels.iter().enumerate() {
        source.extend((0..ck).map(|ch| (part, ch)));
    }
    let plane = h * w;
    let out = crate::kernels::par_zeroed(b * c * plane, plane, |k, dst| {
        let (item, (part, ch)) = (k / c, source[k % c]);
        dst.copy_from_slice(&values[part][(item * channels[part] + ch) * plane..][..plane]);
    });
    Tensor::from_data(burn::tensor::TensorData::new(out, [b, c, h, w]), &device)
}

/// Runs a bias-free `ConvTranspose3d` module through [`crate::kernels::conv3d::conv_transpose3d`]
/// (fast CPU gradients).
pub(crate) fn conv_transpose3d_fast(conv: &ConvTranspose3d, x: Tensor<5>) -> Tensor<5> {
    if conv.bias.is_some() {
        return conv.forward(x);
    }
    crate::kernels::conv3d::conv_transpose3d(x, conv.weight.val(), transpose_options(conv))
}

/// The options of a burn `ConvTranspose3d` (for the functional ops).
fn transpose_options(conv: &ConvTranspose3d) -> ConvTransposeOptions<3> {
    ConvTransposeOptions::new(
        conv.stride,
        conv.padding,
        conv.padding_out,
        conv.dilation,
        conv.groups,
    )
}

/// PSMNet's initialisation: N(0, sqrt(2 / n)) with n = prod(kernel) * out_channels
/// (Kaiming normal, fan-out), as in the official `__init__`.
pub(crate) fn psm_init(kernel_volume: usize, out_channels: usize) -> Initializer {
    Initializer::Normal {
        mean: 0.0,
        std: (2.0 / (kernel_volume * out_channels) as f64).sqrt(),
    }
}

/// `convbn`: Conv2d without bias followed by BatchNorm2d (official `submodule.convbn`).
/// The padding equals the dilation when dilation > 1, as in the official helper.
#[derive(Module, Debug)]
pub struct ConvBn2d {
    /// The convolution (torch index `.0`).
    pub conv: Conv2d,
    /// The batch norm (torch index `.1`).
    pub bn: BatchNorm,
}

impl ConvBn2d {
    /// Builds `convbn(cin, cout, k, stride, pad, dilation)`.
    pub(crate) fn new(
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        pad: usize,
        dilation: usize,
        device: &Device,
    ) -> Self {
        let p = if dilation > 1 { dilation } else { pad };
        let conv = Conv2dConfig::new([cin, cout], [k, k])
            .with_stride([stride, stride])
            .with_dilation([dilation, dilation])
            .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
            .with_bias(false)
            .with_initializer(psm_init(k * k, cout))
            .init(device);
        let bn = BatchNormConfig::new(cout).init(device);
        Self { conv, bn }
    }

    /// conv then BN (no activation).
    pub(crate) fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.forward_fused(x, None, false)
    }

    /// conv, BN, ReLU.
    pub(crate) fn forward_relu(&self, x: Tensor<4>) -> Tensor<4> {
        self.forward_fused(x, None, true)
    }

    /// `act(bn(conv(x)) [+ residual])`, in one fused pass at inference on CPU backends.
    pub(crate) fn forward_fused(
        &self,
        x: Tensor<4>,
        residual: Option<Tensor<4>>,
        relu_out: bool,
    ) -> Tensor<4> {
        if let (true, Some(options)) = (fused_inference(&x.device()), conv2d_options(&self.conv)) {
            let (scale, shift) = folded_batch_norm(&self.bn);
            let weight = self.conv.weight.val().unsqueeze_dim::<5>(2);
            let residual = residual.map(|r| r.unsqueeze_dim::<5>(2));
            let y = crate::kernels::conv3d::conv3d_affine(
                x.unsqueeze_dim::<5>(2),
                weight,
                scale,
                shift,
                residual,
                relu_out,
                options,
            );
            return y.squeeze_dim::<4>(2);
        }
        bn_residual_act(&self.bn, conv2d_fast(&self.conv, x), residual, relu_out)
    }
}

/// `convbn_3d`: Conv3d without bias followed by BatchNorm3d (official `submodule.convbn_3d`).
#[derive(Module, Debug)]
pub struct ConvBn3d {
    /// The convolution (torch index `.0`).
    pub conv: Conv3d,
    /// The batch norm (torch index `.1`).
    pub bn: BatchNorm,
}

impl ConvBn3d {
    /// Builds `convbn_3d(cin, cout, 3, stride, 1)`, the only geometry PSMNet uses.
    pub(crate) fn new(cin: usize, cout: usize, stride: usize, device: &Device) -> Self {
        let conv = Conv3dConfig::new([cin, cout], [3, 3, 3])
            .with_stride([stride; 3])
            .with_padding(PaddingConfig3d::Explicit(1, 1, 1))
            .with_bias(false)
            .with_initializer(psm_init(27, cout))
            .init(device);
        let bn = BatchNormConfig::new(cout).init(device);
        Self { conv, bn }
    }

    /// conv, BN, ReLU.
    pub(crate) fn forward_relu(&self, x: Tensor<5>) -> Tensor<5> {
        self.forward_fused(x, None, true)
    }

    /// `act(bn(conv(x)) [+ residual])`, in one fused pass at inference on CPU backends.
    pub(crate) fn forward_fused(
        &self,
        x: Tensor<5>,
        residual: Option<Tensor<5>>,
        relu_out: bool,
    ) -> Tensor<5> {
        if let (true, Some(options)) = (fused_inference(&x.device()), conv3d_options(&self.conv)) {
            let (scale, shift) = folded_batch_norm(&self.bn);
            let weight = self.conv.weight.val();
            return crate::kernels::conv3d::conv3d_affine(
                x, weight, scale, shift, residual, relu_out, options,
            );
        }
        bn_residual_act(&self.bn, conv3d_fast(&self.conv, x), residual, relu_out)
    }
}

impl ConvBn3d {
    /// [`ConvBn3d::forward_relu`] of the concatenation volume of `left` and `right` over
    /// `band` without building it ([`crate::net::cost_volume::first_conv_of_volume`]), where
    /// that applies: inference on the CPU backend, f32 features of one size, a stride-1
    /// 3x3x3 convolution over `2C` channels, and the 3-D convolutions running Winograd
    /// (`--conv3d direct` keeps the built volume and its bits). `None` elsewhere.
    pub(crate) fn forward_relu_of_volume(
        &self,
        left: &Tensor<4>,
        right: &Tensor<4>,
        band: crate::band::DisparityBand,
    ) -> Option<Tensor<5>> {
        let device = left.device();
        let [b, c, h, w] = left.dims();
        let [co, ci, kd, kh, kw] = self.conv.weight.dims();
        let options = conv3d_options(&self.conv)?;
        let plain = options.stride == [1; 3]
            && options.dilation == [1; 3]
            && options.padding == [(1, 1); 3]
            && options.groups == 1;
        if !(fused_inference(&device)
            && right.dims() == left.dims()
            && [ci, kd, kh, kw] == [2 * c, 3, 3, 3]
            && plain
            && crate::kernels::conv3d::winograd::takes(true, ci))
        {
            return None;
        }
        let l = left.clone().into_data().try_into_vec::<f32>().ok()?;
        let r = right.clone().into_data().try_into_vec::<f32>().ok()?;
        let weight = self
            .conv
            .weight
            .val()
            .into_data()
            .try_into_vec::<f32>()
            .ok()?;
        let (scale, shift) = folded_batch_norm(&self.bn);
        let scale = scale.into_data().try_into_vec::<f32>().ok()?;
        let shift = shift.into_data().try_into_vec::<f32>().ok()?;
        let out = crate::net::cost_volume::first_conv_of_volume(
            &l,
            &r,
            [b, c, h, w],
            band.first,
            band.levels,
            &weight,
            &scale,
            &shift,
        );
        debug_assert_eq!(out.len(), b * co * band.levels * h * w);
        Some(Tensor::from_data(
            burn::tensor::TensorData::new(out, [b, co, band.levels, h, w]),
            &device,
        ))
    }
}

/// ConvTranspose3d (k3, s2, p1, output_padding 1, no bias) + BatchNorm3d: the hourglass
/// up-sampling step (`conv5`, `conv6` in the official `hourglass`). It doubles D, H and W.
#[derive(Module, Debug)]
pub struct DeconvBn3d {
    /// The transposed convolution (torch index `.0`).
    pub conv: ConvTranspose3d,
    /// The batch norm (torch index `.1`).
    pub bn: BatchNorm,
}

impl DeconvBn3d {
    /// Builds the x2 up-sampling transposed convolution `cin -> cout`.
    pub(crate) fn new(cin: usize, cout: usize, device: &Device) -> Self {
        // torch initialises ConvTranspose3d with its default (kaiming uniform); the official
        // init loop only touches Conv2d/Conv3d. Any sane init serves: weights are loaded.
        let conv = ConvTranspose3dConfig::new([cin, cout], [3, 3, 3])
            .with_stride([2; 3])
            .with_padding([1; 3])
            .with_padding_out([1; 3])
            .with_bias(false)
            .init(device);
        let bn = BatchNormConfig::new(cout).init(device);
        Self { conv, bn }
    }

    /// deconv then BN (no activation).
    pub(crate) fn forward(&self, x: Tensor<5>) -> Tensor<5> {
        self.forward_fused(x, None, false)
    }

    /// `act(bn(deconv(x)) [+ residual])`; the BatchNorm, residual and ReLU in one pass at
    /// inference on CPU backends.
    pub(crate) fn forward_fused(
        &self,
        x: Tensor<5>,
        residual: Option<Tensor<5>>,
        relu_out: bool,
    ) -> Tensor<5> {
        if fused_inference(&x.device()) && self.conv.bias.is_none() {
            let (scale, shift) = folded_batch_norm(&self.bn);
            return crate::kernels::conv3d::conv_transpose3d_affine(
                x,
                self.conv.weight.val(),
                scale,
                shift,
                residual,
                relu_out,
                transpose_options(&self.conv),
            );
        }
        let y = conv_transpose3d_fast(&self.conv, x);
        bn_residual_act(&self.bn, y, residual, relu_out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    /// The first convolution computed from the features alone equals the convolution of
    /// the built concatenation volume (to float rounding: the sums run in another order),
    /// over the full range, a band inside the image, and one whose levels run past its width
    /// (zero volume there); with trained-looking BatchNorm statistics.
    #[test]
    fn first_convolution_without_the_volume_equals_the_built_one() {
        let device = Device::flex();
        let [b, c, h, w] = [2, 8, 5, 13];
        let mut layer = ConvBn3d::new(2 * c, 8, 1, &device);
        let stats = |lo: f64, hi: f64| {
            burn::module::Param::from_tensor(Tensor::<1>::random(
                [8],
                Distribution::Uniform(lo, hi),
                &device,
            ))
        };
        layer.bn.gamma = stats(0.5, 1.5);
        layer.bn.beta = stats(-0.3, 0.3);
        layer.bn.running_mean = burn::module::RunningState::new(Tensor::<1>::random(
            [8],
            Distribution::Uniform(-0.2, 0.2),
            &device,
        ));
        let left = Tensor::<4>::random([b, c, h, w], Distribution::Normal(0.0, 1.0), &device);
        let right = Tensor::<4>::random([b, c, h, w], Distribution::Normal(0.0, 1.0), &device);
        if !crate::kernels::conv3d::winograd::takes(true, 2 * c) {
            crate::kernels::cpu::test_skipped(
                "the volume-free first convolution (no Winograd here)",
            );
            return;
        }
        for (first, levels) in [(0, 6), (3, 5), (9, 7)] {
            let band = crate::band::DisparityBand {
                first,
                levels,
                ..crate::band::DisparityBand::full(4 * 16)
            };
            let fast = layer
                .forward_relu_of_volume(&left, &right, band)
                .expect("applies on the CPU backend");
            let volume = crate::net::cost_volume::concat_volume_from(
                left.clone(),
                right.clone(),
                first,
                levels,
            );
            let built = layer.forward_relu(volume);
            assert_eq!(fast.dims(), built.dims());
            let scale: f32 = built.clone().abs().max().into_scalar();
            let diff: f32 = (fast - built).abs().max().into_scalar();
            assert!(scale > 0.1, "a volume with values ({scale})");
            assert!(
                diff <= 1e-5 * scale,
                "band {first}+{levels}: max diff {diff} of {scale}"
            );
        }
    }

    /// The parallel channel concatenation of inference equals burn's cat (the path of
    /// training, on an autodiff device) bit for bit, parts of different widths, batch 2.
    #[test]
    fn cat_channels_equals_burn_cat() {
        let plain = Device::flex();
        let grad_dev = Device::flex().autodiff();
        let parts: Vec<Tensor<4>> = [3, 1, 4]
            .iter()
            .map(|&c| Tensor::random([2, c, 3, 5], Distribution::Normal(0.0, 1.0), &plain))
            .collect();
        let slow: Vec<Tensor<4>> = parts
            .iter()
            .map(|p| Tensor::from_data(p.to_data(), &grad_dev))
            .collect();
        let fast = cat_channels(parts.clone());
        assert_eq!(fast.dims(), [2, 8, 3, 5]);
        let fast: Vec<f32> = fast.into_data().try_into_vec().unwrap();
        let slow: Vec<f32> = cat_channels(slow).into_data().try_into_vec().unwrap();
        assert_eq!(fast, slow);
        // Item 1, channel 4 is the third part's channel 0.
        let third: Vec<f32> = parts[2].to_data().try_into_vec().unwrap();
        assert_eq!(fast[(8 + 4) * 15..][..15], third[4 * 15..][..15]);
    }
}
