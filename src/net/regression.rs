//! From a quarter-resolution cost to disparity (SPEC §1, "Output"): trilinear upsampling to
//! `[max_disp, H, W]`, softmax over disparity of `+cost`, and soft-argmin `Σ d · p(d)`.
//!
//! burn 0.22 has no 3-D interpolation, so the trilinear upsampling is done separably and
//! exactly: one linear pass per axis, each a small interpolation matrix (two non-zeros per
//! row) applied with a matmul. Trilinear interpolation is the product of three 1-D linear
//! interpolations, so the order does not change the result beyond rounding. Bilinear resizing
//! ([`resize_bilinear`], also used by the SPP branches) is built the same way rather than with
//! burn's `interpolate`, whose backward pass burn-ndarray does not implement: with matmuls the
//! network trains on every backend.

use std::borrow::Cow;
use std::sync::Arc;

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::NodeId;
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::TensorMetadata;
use burn::backend::{
    backend_extension, Autodiff, AutodiffBackend, Backend, Dispatch, DispatchDevice, Flex,
};
use burn::prelude::*;
use burn::tensor::activation::softmax;
use burn::tensor::DType;

use crate::band::{linear_source, DisparityBand};
use crate::guidance::prior::HintPrior;

/// The two source indices and the weight of the second, `(i0, i1, lambda)`, of each output
/// index of 1-D linear resizing `n_in -> n_out`.
pub(crate) fn linear_taps(
    n_in: usize,
    n_out: usize,
    align_corners: bool,
) -> Vec<(usize, usize, f32)> {
    (0..n_out)
        .map(|d| {
            let src = linear_source(d, n_in, n_out, align_corners);
            let i0 = (src.floor() as usize).min(n_in - 1);
            let i1 = (i0 + 1).min(n_in - 1);
            (i0, i1, (src - i0 as f64) as f32)
        })
        .collect()
}

/// The `[n_out, n_in]` matrix of 1-D linear interpolation (two non-zeros per row).
pub(crate) fn linear_resize_matrix(n_in: usize, n_out: usize, align_corners: bool) -> Vec<f32> {
    taps_matrix(&linear_taps(n_in, n_out, align_corners), n_in)
}

/// The `[taps.len(), n_in]` matrix of the taps `(i0, i1, lambda)` (two non-zeros per row).
fn taps_matrix(taps: &[(usize, usize, f32)], n_in: usize) -> Vec<f32> {
    let mut m = vec![0f32; taps.len() * n_in];
    for (d, &(i0, i1, lambda)) in taps.iter().enumerate() {
        m[d * n_in + i0] += 1.0 - lambda;
        m[d * n_in + i1] += lambda;
    }
    m
}

fn resize_matrix(n_in: usize, n_out: usize, align_corners: bool, device: &Device) -> Tensor<2> {
    Tensor::from_data(
        TensorData::new(
            linear_resize_matrix(n_in, n_out, align_corners),
            [n_out, n_in],
        ),
        device,
    )
}

/// Bilinear resizing `[N, C, H, W]` -> `[N, C, h, w]` with PyTorch's `align_corners`
/// conventions (as `F.interpolate(mode='bilinear')`), as two matmuls; differentiable on
/// every backend.
pub fn resize_bilinear(x: Tensor<4>, size: [usize; 2], align_corners: bool) -> Tensor<4> {
    let [n, c, hi, wi] = x.dims();
    let [ho, wo] = size;
    let device = x.device();
    // Along W: [N*C*H, W] x [W, w].
    let mw = resize_matrix(wi, wo, align_corners, &device).transpose();
    let y = x
        .reshape([n * c * hi, wi])
        .matmul(mw)
        .reshape([n * c, hi, wo]);
    // Along H: [h, H] x [N*C, H, w].
    let mh = resize_matrix(hi, ho, align_corners, &device)
        .unsqueeze::<3>()
        .expand([n * c, ho, hi]);
    mh.matmul(y).reshape([n, c, ho, wo])
}

/// Trilinear upsampling of a cost `[B, 1, D4, H4, W4]` to `[B, D, H, W]`.
pub fn upsample_cost(cost: Tensor<5>, size: [usize; 3], align_corners: bool) -> Tensor<4> {
    let [d, h, w] = size;
    upsample_cost_band(cost, [h, w], DisparityBand::full(d), align_corners)
}

/// [`upsample_cost`] of a band's cost `[B, 1, band.levels, H4, W4]` to its full-resolution
/// levels `[B, band.out_levels(), H, W]` (the full volume's interpolation, see
/// [`crate::band`]).
pub fn upsample_cost_band(
    cost: Tensor<5>,
    [h, w]: [usize; 2],
    band: DisparityBand,
    align_corners: bool,
) -> Tensor<4> {
    let [b, _, d4, h4, w4] = cost.dims();
    let d = band.out_levels();
    let device = cost.device();
    // Linear along D first (on the small grid): [D, D4] x [B, D4, H4*W4] -> [B, D, H4*W4].
    let md = taps_matrix(&band.level_taps(align_corners), d4);
    let m = Tensor::<2>::from_data(TensorData::new(md, [d, d4]), &device)
        .unsqueeze::<3>()
        .expand([b, d, d4]);
    let x = cost.reshape([b, d4, h4 * w4]);
    let x = m.matmul(x).reshape([b, d, h4, w4]);
    // Then bilinear over H x W, with the D levels as channels.
    resize_bilinear(x, [h, w], align_corners)
}

/// Soft-argmin over the level axis: `softmax(cost, dim 1)` then `Σ_d d · p(d)`.
/// `[B, D, H, W]` -> disparity `[B, H, W]`.
pub fn disparity_regression(cost: Tensor<4>) -> Tensor<3> {
    disparity_regression_from(cost, 0)
}

/// [`disparity_regression`] over levels `first..first + D` (a band's full-resolution levels).
pub fn disparity_regression_from(cost: Tensor<4>, first: usize) -> Tensor<3> {
    let [_, d, _, _] = cost.dims();
    let device = cost.device();
    let prob = softmax(cost, 1);
    let levels = Tensor::<1, Int>::arange(first as i64..(first + d) as i64, &device)
        .float()
        .reshape([1, d, 1, 1]);
    (prob * levels).sum_dim(1).squeeze_dim::<3>(1)
}

/// Cost before upsampling -> full-resolution disparity `[B, H, W]`.
///
/// On burn-flex, with or without autodiff, this is one fused operation (`RegressionOps`:
/// [`regress_fused`] forward, `regress_fused_backward` backward) that never builds the
/// `[B, D, H, W]` volume: 25 M values at 256x512, of which the differentiable composition
/// keeps three per head for its backward pass (upsampled cost, softmax, product): ~0.9 GiB
/// of a training step's peak, and 0.67 s of a 3.8 s forward went to the matmuls, softmax
/// and sum over it. Other backends take the composition of [`upsample_cost`] and
/// [`disparity_regression`]. Both compute the same function and gradient (tests
/// `fused_regression_equals_the_differentiable_one`,
/// `fused_regression_gradient_matches_the_differentiable_one`).
pub fn regress(cost: Tensor<5>, size: [usize; 3], align_corners: bool) -> Tensor<3> {
    regress_with_prior(cost, size, align_corners, None)
}

/// [`regress`] with the hint prior's logit term added to every pixel's upsampled cost before
/// the softmax (see [`crate::guidance::prior`]); `prior` covers `[B, H, W]` of `size`.
/// Fused on burn-flex (the term is added inside the per-pixel softmax, forward and backward),
/// composed elsewhere.
pub fn regress_with_prior(
    cost: Tensor<5>,
    size: [usize; 3],
    align_corners: bool,
    prior: Option<Arc<HintPrior>>,
) -> Tensor<3> {
    let [d, h, w] = size;
    regress_band(cost, [h, w], DisparityBand::full(d), align_corners, prior)
}

/// [`regress_with_prior`] of a band's cost `[B, 1, band.levels, H4, W4]`: the softmax over
/// the band's full-resolution levels only, the soft-argmin in absolute disparities, the prior
/// on the levels it covers.
pub fn regress_band(
    cost: Tensor<5>,
    [h, w]: [usize; 2],
    band: DisparityBand,
    align_corners: bool,
    prior: Option<Arc<HintPrior>>,
) -> Tensor<3> {
    let size = [band.out_levels(), h, w];
    assert_eq!(
        cost.dims()[2],
        band.levels,
        "the cost has the band's levels"
    );
    if let Some(p) = &prior {
        let [b, ..] = cost.dims();
        assert_eq!(
            [p.batch, p.height, p.width],
            [b, size[1], size[2]],
            "the hint prior covers the output"
        );
    }
    let plain = cost.device().inner();
    if matches!(plain.as_dispatch(), DispatchDevice::Flex(_)) && cost.dtype() == DType::F32 {
        return Tensor::from_dispatch(<Dispatch as RegressionOps>::gs_regress(
            cost.into_dispatch(),
            RegressShape {
                size,
                align_corners,
                prior,
                band,
            },
        ));
    }
    let up = upsample_cost_band(cost, [h, w], band, align_corners);
    let up = match prior {
        Some(p) => with_prior(up, &p, band.start()),
        None => up,
    };
    disparity_regression_from(up, band.start())
}

/// The upsampled cost `[B, D, H, W]` of levels `first..first + D` with the hint prior
/// applied: `cost / T + term` at pixels with a prior (the differentiable composition of what
/// the fused kernel does).
pub fn with_prior(up: Tensor<4>, prior: &HintPrior, first: usize) -> Tensor<4> {
    let [b, d, h, w] = up.dims();
    let device = up.device();
    let (term, scale) = prior.dense(first..first + d);
    let term = Tensor::<4>::from_data(TensorData::new(term, [b, d, h, w]), &device);
    let scale = Tensor::<4>::from_data(TensorData::new(scale, [b, 1, h, w]), &device);
    up * scale + term
}

/// Output size and convention of the fused regression, and the hint prior if any (one
/// value, so that the backend extension passes it as one argument).
#[derive(Clone, Debug, PartialEq)]
pub struct RegressShape {
    /// `[D, H, W]` of the upsampled volume.
    pub size: [usize; 3],
    /// Upsampling convention.
    pub align_corners: bool,
    /// Logit term added before the softmax (shared, not copied, by forward and backward).
    pub prior: Option<Arc<HintPrior>>,
    /// The levels the cost holds (`size[0]` = its full-resolution levels).
    pub band: DisparityBand,
}

/// Backend operations behind the fused [`regress`]: burn-flex runs the kernels of this
/// module, autodiff over it records [`RegressBackward`]; other backends are not routed here.
#[backend_extension(Flex, Autodiff)]
pub(crate) trait RegressionOps: Backend {
    /// Cost `[B, 1, D4, H4, W4]` -> disparity `[B, H, W]` (upsampling, softmax, soft-argmin).
    fn gs_regress(cost: FloatTensor<Self>, shape: RegressShape) -> FloatTensor<Self>;

    /// Gradient of [`RegressionOps::gs_regress`] with respect to the cost, given the
    /// gradient of its output.
    fn gs_regress_backward(
        cost: FloatTensor<Self>,
        output_grad: FloatTensor<Self>,
        shape: RegressShape,
    ) -> FloatTensor<Self>;
}

/// The values of a Flex tensor that [`regress`] routed here (it routes f32 tensors only).
fn flex_values(t: &FlexTensor) -> Cow<'_, [f32]> {
    crate::kernels::conv3d::flex_f32(t).expect("regress routes only f32 tensors to RegressionOps")
}

impl RegressionOps for Flex {
    fn gs_regress(cost: FlexTensor, shape: RegressShape) -> FlexTensor {
        let (values, dims) = (flex_values(&cost), cost.shape().dims::<5>());
        let [_, h, w] = shape.size;
        let out = regress_rows(
            &values,
            dims,
            [h, w],
            shape.band,
            shape.align_corners,
            shape.prior.as_deref(),
            None,
        )
        .0;
        FlexTensor::from_data(TensorData::new(out, [dims[0], h, w]))
    }

    fn gs_regress_backward(
        cost: FlexTensor,
        output_grad: FlexTensor,
        shape: RegressShape,
    ) -> FlexTensor {
        let (values, dims) = (flex_values(&cost), cost.shape().dims::<5>());
        let grad = flex_values(&output_grad);
        let [_, h, w] = shape.size;
        let out = regress_fused_backward(
            &values,
            dims,
            &grad,
            [h, w],
            shape.band,
            shape.align_corners,
            shape.prior.as_deref(),
        );
        FlexTensor::from_data(TensorData::new(out, dims))
    }
}

/// Backward step of [`RegressionOps::gs_regress`] under autodiff: keeps only the small
/// quarter-resolution cost and recomputes the per-pixel softmax from it.
#[derive(Debug)]
struct RegressBackward;

impl<B: RegressionOps> Backward<B, 1> for RegressBackward {
    type State = (NodeId, RegressShape);

    fn backward(
        self,
        ops: Ops<Self::State, 1>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let [node] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        let (state, shape) = ops.state;
        let cost = checkpointer.retrieve_node_output::<FloatTensor<B>>(state);
        if let Some(node) = node {
            grads.register::<B>(node.id, B::gs_regress_backward(cost, grad, shape));
        }
    }
}

impl<B: Backend + RegressionOps, C: CheckpointStrategy> RegressionOps for Autodiff<B, C> {
    fn gs_regress(cost: FloatTensor<Self>, shape: RegressShape) -> FloatTensor<Self> {
        match RegressBackward
            .prepare::<C>([cost.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let state = prep.checkpoint(&cost);
                let out = B::gs_regress(cost.into_primitive(), shape.clone());
                prep.finish((state, shape), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::gs_regress(cost.into_primitive(), shape)),
        }
    }

    fn gs_regress_backward(
        cost: FloatTensor<Self>,
        output_grad: FloatTensor<Self>,
        shape: RegressShape,
    ) -> FloatTensor<Self> {
        // Not differentiated again (no second-order training here): an untracked result.
        <Self as AutodiffBackend>::from_inner(B::gs_regress_backward(
            cost.into_primitive(),
            output_grad.into_primitive(),
            shape,
        ))
    }
}

/// The softmax of one output pixel's `D` upsampled cost levels: `fine` ends up holding
/// `exp(level - max)` (via the `D4` coarse levels, bilinear in H x W, into `coarse`);
/// returns `(Σ l · e_l, Σ e_l, s)`, so that the soft-argmin is the ratio of the first two
/// and `s` is the derivative of a level's logit by its cost (`1 / T` under a prior, else 1). `vol` is one batch item
/// `[D4, H4, W4]`, `[w4, plane]` its row length and plane size, `(i0, i1, lambda)` the taps of
/// the pixel's row and column and `dt` those along D; `prior` the pixel's hint prior (its
/// logit term is added to the levels where it is not negligible); `first` the full-resolution
/// level of `fine[0]` (a band's start, 0 for the full volume). Shared by the forward and the
/// backward.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn softmax_levels(
    vol: &[f32],
    [w4, plane]: [usize; 2],
    ys: (usize, usize, f32),
    xs: (usize, usize, f32),
    (dt, first): (&[(usize, usize, f32)], usize),
    prior: Option<(&HintPrior, usize)>,
    coarse: &mut [f32],
    fine: &mut [f32],
) -> (f32, f32, f32) {
    let mut max = upsampled_levels(vol, [w4, plane], ys, xs, dt, coarse, fine);
    // The hint prior: logits / T plus the prior's term (crate::guidance::prior); only pixels
    // with a prior pay for the second pass.
    let mut slope = 1.0;
    if let Some((lo, hi, mu, lg, sigma, p)) = prior.and_then(|(p, i)| {
        p.span(i, first..first + fine.len())
            .map(|(lo, hi, mu, lg, sigma)| (lo, hi, mu, lg, sigma, p))
    }) {
        slope = 1.0 / p.temp;
        for (level, f) in (first..).zip(fine.iter_mut()) {
            *f *= slope;
            if (lo..hi).contains(&level) {
                *f += HintPrior::term(level, mu, lg, sigma);
            }
        }
        max = fine.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    }
    let (mut num, mut den) = (0f32, 0f32);
    for (level, f) in (first..).zip(fine.iter_mut()) {
        *f = (*f - max).exp();
        num += level as f32 * *f;
        den += *f;
    }
    (num, den, slope)
}

/// One output pixel's upsampled cost: its `D4` coarse levels interpolated bilinearly
/// (`coarse`), then linearly to the full-resolution levels of `dt` (`fine`). Returns the
/// largest fine value.
fn upsampled_levels(
    vol: &[f32],
    [w4, plane]: [usize; 2],
    (y0, y1, ly): (usize, usize, f32),
    (x0, x1, lx): (usize, usize, f32),
    dt: &[(usize, usize, f32)],
    coarse: &mut [f32],
    fine: &mut [f32],
) -> f32 {
    for (k, c) in coarse.iter_mut().enumerate() {
        let p = &vol[k * plane..];
        let top = (1.0 - lx) * p[y0 * w4 + x0] + lx * p[y0 * w4 + x1];
        let bottom = (1.0 - lx) * p[y1 * w4 + x0] + lx * p[y1 * w4 + x1];
        *c = (1.0 - ly) * top + ly * bottom;
    }
    let mut max = f32::NEG_INFINITY;
    for (f, &(k0, k1, l)) in fine.iter_mut().zip(dt) {
        *f = (1.0 - l) * coarse[k0] + l * coarse[k1];
        max = max.max(*f);
    }
    max
}

/// The network's final cost of one image, read back to the host, with the upsampling that
/// takes it to full-resolution levels: what the regression's softmax sees at any pixel
/// ([`CostLevels::at`]), without regressing the whole image. The prior's temperature is
/// chosen from these (`guidance::temperature`).
pub(crate) struct CostLevels<'a> {
    vol: &'a [f32],
    w4: usize,
    plane: usize,
    dt: Vec<(usize, usize, f32)>,
    ht: Vec<(usize, usize, f32)>,
    wt: Vec<(usize, usize, f32)>,
    first: usize,
}

impl<'a> CostLevels<'a> {
    /// The first image of `cost` (`[B, 1, band.levels, H4, W4]` row-major) upsampled to `[h, w]`
    /// (the padded input's size) over `band`.
    pub(crate) fn new(
        cost: &'a [f32],
        dims: [usize; 5],
        [h, w]: [usize; 2],
        band: DisparityBand,
        align_corners: bool,
    ) -> Self {
        let [_, _, d4, h4, w4] = dims;
        assert_eq!(d4, band.levels, "the cost has the band's levels");
        CostLevels {
            vol: &cost[..d4 * h4 * w4],
            w4,
            plane: h4 * w4,
            dt: band.level_taps(align_corners),
            ht: linear_taps(h4, h, align_corners),
            wt: linear_taps(w4, w, align_corners),
            first: band.start(),
        }
    }

    /// The full-resolution level of `levels()[0]`.
    pub(crate) fn first(&self) -> usize {
        self.first
    }

    /// How many full-resolution levels a pixel has.
    pub(crate) fn len(&self) -> usize {
        self.dt.len()
    }

    /// The upsampled cost (the logits before the prior) of pixel `(y, x)` of the padded
    /// grid, written to `fine` (`len()` values); `coarse` is scratch of `D4` values.
    pub(crate) fn at(&self, y: usize, x: usize, coarse: &mut [f32], fine: &mut [f32]) {
        upsampled_levels(
            self.vol,
            [self.w4, self.plane],
            self.ht[y],
            self.wt[x],
            &self.dt,
            coarse,
            fine,
        );
    }

    /// `D4`, the coarse levels (the size of `at`'s scratch).
    pub(crate) fn coarse_len(&self) -> usize {
        self.vol.len() / self.plane
    }
}

/// Trilinear upsampling of `cost` (`[B, 1, D4, H4, W4]`, values row-major) to `size` = `[D, H,
/// W]`, softmax over D and soft-argmin, pixel by pixel: for each output pixel the D4 coarse
/// levels are interpolated bilinearly, then linearly to D levels, then reduced. Returns `[B, H,
/// W]` row-major. Rows run in parallel.
pub fn regress_fused(
    cost: &[f32],
    dims: [usize; 5],
    size: [usize; 3],
    align_corners: bool,
    prior: Option<&HintPrior>,
) -> Vec<f32> {
    let [d, h, w] = size;
    let band = DisparityBand::full(d);
    regress_rows(cost, dims, [h, w], band, align_corners, prior, None).0
}

/// [`regress_fused`] without a prior over `band`'s levels: the network's own disparity from
/// cost values already on the host (`[B, H, W]` row-major).
pub(crate) fn regress_band_values(
    cost: &[f32],
    dims: [usize; 5],
    size: [usize; 2],
    band: DisparityBand,
    align_corners: bool,
) -> Vec<f32> {
    regress_rows(cost, dims, size, band, align_corners, None, None).0
}

/// How a pixel's confidence is read off its softmax distribution `p` over the levels, whose
/// mean is the estimate `d`. Each is in [0, 1], 1 for all the mass on one level.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ConfidenceMeasure {
    /// The mass within `radius` px of the estimate, `Σ_{|l - d| <= radius} p(l)`: low for a
    /// flat distribution and for a multi-modal one whose mean falls between the modes.
    Mass {
        /// Half-width of the window, px.
        radius: f32,
    },
    /// The largest probability, `max_l p(l)`.
    Peak,
    /// One minus the entropy over its largest value, `1 - H(p) / ln D`.
    Entropy,
}

/// [`regress_fused`] over `band`'s levels (the whole volume: [`DisparityBand::full`]) and,
/// per pixel, the network's confidence in its estimate by `measure` (see
/// [`ConfidenceMeasure`]), read off the softmax over the band's levels. Computed in the same
/// pass from the same softmax, so the disparity is bit-identical to [`regress_fused`]'s.
/// Returns `(disparity, confidence)`, both `[B, H, W]` row-major.
pub fn regress_confidence(
    cost: &[f32],
    dims: [usize; 5],
    size: [usize; 2],
    band: DisparityBand,
    align_corners: bool,
    prior: Option<&HintPrior>,
    measure: ConfidenceMeasure,
) -> (Vec<f32>, Vec<f32>) {
    let (disp, conf) = regress_rows(cost, dims, size, band, align_corners, prior, Some(measure));
    (disp, conf.expect("asked for"))
}

/// The confidence of one pixel by `measure`: `e` holds `exp(level - max)` of its levels,
/// `den` their sum and `d` the estimate.
fn confidence_of(e: &[f32], den: f32, d: f32, measure: ConfidenceMeasure) -> f32 {
    let c = match measure {
        ConfidenceMeasure::Mass { radius } => {
            let lo = (d - radius).ceil().max(0.0) as usize;
            let hi = ((d + radius).floor().max(0.0) as usize).min(e.len() - 1);
            e.get(lo..=hi).map_or(0.0, |f| f.iter().sum::<f32>()) / den
        }
        // The largest e is exp(0) = 1.
        ConfidenceMeasure::Peak => 1.0 / den,
        ConfidenceMeasure::Entropy => {
            let h: f32 = e
                .iter()
                .map(|&v| {
                    let p = v / den;
                    if p > 0.0 {
                        -p * p.ln()
                    } else {
                        0.0
                    }
                })
                .sum();
            1.0 - h / (e.len() as f32).ln()
        }
    };
    c.clamp(0.0, 1.0)
}

/// The pass behind [`regress_fused`] and [`regress_confidence`]: the confidence only when
/// `measure` is given.
fn regress_rows(
    cost: &[f32],
    dims: [usize; 5],
    [h, w]: [usize; 2],
    band: DisparityBand,
    align_corners: bool,
    prior: Option<&HintPrior>,
    measure: Option<ConfidenceMeasure>,
) -> (Vec<f32>, Option<Vec<f32>>) {
    use rayon::prelude::*;
    let [b, _, d4, h4, w4] = dims;
    assert_eq!(d4, band.levels, "the cost has the band's levels");
    let (d, first) = (band.out_levels(), band.start());
    let dt = band.level_taps(align_corners);
    let ht = linear_taps(h4, h, align_corners);
    let wt = linear_taps(w4, w, align_corners);
    let plane = h4 * w4;
    let mut out = vec![0f32; b * h * w];
    let mut conf = measure.map(|_| vec![0f32; b * h * w]);
    // Rows of the confidence go along with rows of the output (an empty row when not asked).
    let conf_rows: Vec<&mut [f32]> = match &mut conf {
        Some(c) => c.chunks_mut(w).collect(),
        None => (0..b * h).map(|_| <&mut [f32]>::default()).collect(),
    };
    out.par_chunks_mut(w)
        .zip(conf_rows)
        .enumerate()
        .for_each_init(
            || (vec![0f32; d4], vec![0f32; d]),
            |(coarse, fine), (row, (dst, conf_dst))| {
                let (bi, y) = (row / h, row % h);
                let (y0, y1, ly) = ht[y];
                let vol = &cost[bi * d4 * plane..(bi + 1) * d4 * plane];
                for (x, o) in dst.iter_mut().enumerate() {
                    let (x0, x1, lx) = wt[x];
                    let (num, den, _) = softmax_levels(
                        vol,
                        [w4, plane],
                        (y0, y1, ly),
                        (x0, x1, lx),
                        (&dt, first),
                        prior.map(|p| (p, row * w + x)),
                        coarse,
                        fine,
                    );
                    *o = num / den;
                    if let Some(m) = measure {
                        conf_dst[x] = confidence_of(fine, den, *o - first as f32, m);
                    }
                }
            },
        );
    (out, conf)
}

/// Gradient of [`regress_fused`] with respect to `cost`, given `grad` (`[B, H, W]`) of its
/// output. Per output pixel the forward is recomputed (coarse levels, fine levels, softmax
/// `p`); `d out / d fine_l = p_l (l - out)` is then carried back through the linear
/// interpolation along D, along W (into a per-row buffer) and along H (rows added into the
/// coarse rows they read). Rows run in parallel, then coarse planes.
pub(crate) fn regress_fused_backward(
    cost: &[f32],
    dims: [usize; 5],
    grad: &[f32],
    [h, w]: [usize; 2],
    band: DisparityBand,
    align_corners: bool,
    prior: Option<&HintPrior>,
) -> Vec<f32> {
    use rayon::prelude::*;
    let [b, _, d4, h4, w4] = dims;
    assert_eq!(d4, band.levels, "the cost has the band's levels");
    let (d, first) = (band.out_levels(), band.start());
    let dt = band.level_taps(align_corners);
    let ht = linear_taps(h4, h, align_corners);
    let wt = linear_taps(w4, w, align_corners);
    let plane = h4 * w4;
    // rows[(bi * h + y)][k][x4]: the gradient of output row y w.r.t. coarse level k,
    // already carried back along W, before the H interpolation.
    let mut rows = vec![0f32; b * h * d4 * w4];
    rows.par_chunks_mut(d4 * w4).enumerate().for_each_init(
        || (vec![0f32; d4], vec![0f32; d], vec![0f32; d4]),
        |(coarse, fine, gcoarse), (row, acc)| {
            let (bi, y) = (row / h, row % h);
            let (y0, y1, ly) = ht[y];
            let vol = &cost[bi * d4 * plane..(bi + 1) * d4 * plane];
            for x in 0..w {
                let g = grad[row * w + x];
                if g == 0.0 {
                    continue;
                }
                let (x0, x1, lx) = wt[x];
                let (num, den, slope) = softmax_levels(
                    vol,
                    [w4, plane],
                    (y0, y1, ly),
                    (x0, x1, lx),
                    (&dt, first),
                    prior.map(|p| (p, row * w + x)),
                    coarse,
                    fine,
                );
                let out = num / den;
                let scale = slope * g / den;
                gcoarse.fill(0.0);
                for (level, (&e, &(k0, k1, l))) in (first..).zip(fine.iter().zip(&dt)) {
                    let gl = scale * e * (level as f32 - out);
                    gcoarse[k0] += (1.0 - l) * gl;
                    gcoarse[k1] += l * gl;
                }
                for (k, &gk) in gcoarse.iter().enumerate() {
                    acc[k * w4 + x0] += (1.0 - lx) * gk;
                    acc[k * w4 + x1] += lx * gk;
                }
            }
        },
    );
    // Along H: coarse row j collects (1 - ly) of the rows that read it as y0 and ly of the
    // rows that read it as y1. One task per (batch, level) plane.
    let mut out = vec![0f32; b * d4 * plane];
    out.par_chunks_mut(plane).enumerate().for_each(|(bk, dst)| {
        let (bi, k) = (bk / d4, bk % d4);
        for (y, &(y0, y1, ly)) in ht.iter().enumerate() {
            let src = &rows[((bi * h + y) * d4 + k) * w4..][..w4];
            for (x4, &v) in src.iter().enumerate() {
                dst[y0 * w4 + x4] += (1.0 - ly) * v;
                dst[y1 * w4 + x4] += ly * v;
            }
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::module::interpolate;
    use burn::tensor::ops::{InterpolateMode, InterpolateOptions};

    #[test]
    fn matmul_bilinear_equals_burn_interpolate() {
        let device = Device::flex();
        let data: Vec<f32> = (0..2 * 3 * 5 * 7)
            .map(|i| ((i * 37) % 23) as f32 - 11.0)
            .collect();
        let x = Tensor::<4>::from_data(TensorData::new(data, [2, 3, 5, 7]), &device);
        for ac in [true, false] {
            for size in [[20, 28], [9, 13], [5, 7]] {
                let ours = resize_bilinear(x.clone(), size, ac);
                let burn = interpolate(
                    x.clone(),
                    InterpolateOptions::new(InterpolateMode::Bilinear)
                        .with_output_size(size)
                        .with_align_corners(ac),
                );
                let d: f32 = (ours - burn).abs().max().into_scalar::<f32>();
                assert!(d < 1e-5, "align_corners {ac}, size {size:?}: max diff {d}");
            }
        }
    }

    /// The test cost `[2, 1, 6, 5, 7]`: a fixed pattern of values in `±11 · scale`.
    const DIMS: [usize; 5] = [2, 1, 6, 5, 7];
    fn test_cost(scale: f32) -> Vec<f32> {
        (0..DIMS.iter().product::<usize>())
            .map(|i| (((i * 37) % 23) as f32 - 11.0) * scale)
            .collect()
    }

    #[test]
    fn fused_regression_equals_the_differentiable_one() {
        let device = Device::flex();
        let dims = DIMS;
        let data = test_cost(0.7);
        let cost = Tensor::<5>::from_data(TensorData::new(data.clone(), dims), &device);
        for ac in [true, false] {
            let size = [24, 20, 28];
            let reference = disparity_regression(upsample_cost(cost.clone(), size, ac));
            let fused = regress_fused(&data, dims, size, ac, None);
            let fused = Tensor::<3>::from_data(TensorData::new(fused, [2, 20, 28]), &device);
            let d: f32 = (fused.clone() - reference.clone())
                .abs()
                .max()
                .into_scalar::<f32>();
            assert!(d < 1e-4, "align_corners {ac}: max diff {d}");
            // `regress` on burn-flex takes the fused path and agrees too.
            let via = regress(cost.clone(), size, ac);
            let d: f32 = (via - reference).abs().max().into_scalar::<f32>();
            assert!(d < 1e-4, "regress, align_corners {ac}: max diff {d}");
        }
    }

    #[test]
    fn confidence_is_read_off_the_same_softmax_as_the_disparity() {
        let device = Device::flex();
        let dims = DIMS;
        let data = test_cost(0.7);
        let cost = Tensor::<5>::from_data(TensorData::new(data.clone(), dims), &device);
        let size = [24, 20, 28];
        // The reference distribution: the differentiable composition's softmax.
        let up = upsample_cost(cost, size, true);
        let prob: Vec<f32> = softmax(up, 1).into_data().try_to_vec::<f32>().unwrap();
        let plane = 20 * 28;
        let fused = regress_fused(&data, dims, size, true, None);
        for (measure, name) in [
            (ConfidenceMeasure::Mass { radius: 1.5 }, "mass 1.5"),
            (ConfidenceMeasure::Mass { radius: 4.0 }, "mass 4"),
            (ConfidenceMeasure::Peak, "peak"),
            (ConfidenceMeasure::Entropy, "entropy"),
        ] {
            let full = DisparityBand::full(24);
            let (disp, conf) = regress_confidence(&data, dims, [20, 28], full, true, None, measure);
            assert_eq!(
                disp, fused,
                "{name}: the disparity is regress_fused's, bit for bit"
            );
            for i in 0..2 * plane {
                let (b, px) = (i / plane, i % plane);
                let p: Vec<f32> = (0..24).map(|l| prob[(b * 24 + l) * plane + px]).collect();
                let want = match measure {
                    ConfidenceMeasure::Mass { radius } => p
                        .iter()
                        .enumerate()
                        .filter(|(l, _)| (*l as f32 - disp[i]).abs() <= radius)
                        .map(|(_, v)| v)
                        .sum::<f32>(),
                    ConfidenceMeasure::Peak => p.iter().copied().fold(0.0, f32::max),
                    ConfidenceMeasure::Entropy => {
                        1.0 + p.iter().map(|&v| v * v.ln()).sum::<f32>() / 24f32.ln()
                    }
                };
                assert!(
                    (conf[i] - want).abs() < 1e-5,
                    "{name}, pixel {i}: {} vs {want}",
                    conf[i]
                );
                assert!((0.0..=1.0).contains(&conf[i]));
            }
        }
        // A window wider than the levels holds all the mass.
        let (_, all) = regress_confidence(
            &data,
            dims,
            [20, 28],
            DisparityBand::full(24),
            true,
            None,
            ConfidenceMeasure::Mass { radius: 100.0 },
        );
        assert!(all.iter().all(|&c| (c - 1.0).abs() < 1e-5));
    }

    #[test]
    fn fused_regression_gradient_matches_the_differentiable_one() {
        let plain = Device::flex();
        let device = Device::flex().autodiff();
        // A batch of 2, odd sizes, more output rows than threads.
        let dims = DIMS;
        let data = test_cost(0.4);
        for ac in [true, false] {
            let size = [24, 20, 28];
            let g: Vec<f32> = (0..2 * 20 * 28)
                .map(|i| ((i * 13) % 7) as f32 * 0.3 - 0.9)
                .collect();
            let run = |fused: bool| {
                let cost = Tensor::<5>::from_data(TensorData::new(data.clone(), dims), &device)
                    .require_grad();
                let out = if fused {
                    regress(cost.clone(), size, ac)
                } else {
                    disparity_regression(upsample_cost(cost.clone(), size, ac))
                };
                let weight =
                    Tensor::<3>::from_data(TensorData::new(g.clone(), [2, 20, 28]), &device);
                let grads = (out.clone() * weight).sum().backward();
                let dc = cost.grad(&grads).expect("gradient of the cost");
                (
                    Tensor::<3>::from_data(out.to_data(), &plain),
                    Tensor::<5>::from_data(dc.to_data(), &plain),
                )
            };
            let (out_f, grad_f) = run(true);
            let (out_r, grad_r) = run(false);
            let d: f32 = (out_f - out_r).abs().max().into_scalar();
            assert!(d < 1e-4, "align_corners {ac}: output max diff {d}");
            let scale: f32 = grad_r.clone().abs().max().into_scalar();
            let d: f32 = (grad_f - grad_r).abs().max().into_scalar();
            assert!(scale > 1e-3, "the reference gradient is not trivial");
            assert!(
                d < 1e-4 * scale.max(1.0),
                "align_corners {ac}: gradient max diff {d} (max {scale})"
            );
        }
    }

    /// A prior over `[2, 20, 28]` on about a third of the pixels, hints between levels.
    fn test_prior() -> Arc<HintPrior> {
        let n = 2 * 20 * 28;
        let mut mu = vec![0f32; n];
        let mut log_gain = vec![f32::NEG_INFINITY; n];
        for i in (0..n).step_by(3) {
            mu[i] = 1.5 + (i % 19) as f32 * 1.1;
            log_gain[i] = [1.5, 6.0, 40.0][(i / 3) % 3];
        }
        Arc::new(HintPrior {
            batch: 2,
            height: 20,
            width: 28,
            mu,
            log_gain,
            sigma: 1.3,
            sigma_px: Vec::new(),
            temp: 2.5,
        })
    }

    #[test]
    fn fused_regression_with_prior_equals_the_composition_and_pulls_to_the_hint() {
        let device = Device::flex();
        let dims = DIMS;
        let data = test_cost(0.7);
        let cost = Tensor::<5>::from_data(TensorData::new(data.clone(), dims), &device);
        let prior = test_prior();
        let size = [24, 20, 28];
        for ac in [true, false] {
            let reference =
                disparity_regression(with_prior(upsample_cost(cost.clone(), size, ac), &prior, 0));
            let fused = regress_fused(&data, dims, size, ac, Some(&prior));
            let fused_t =
                Tensor::<3>::from_data(TensorData::new(fused.clone(), [2, 20, 28]), &device);
            let d: f32 = (fused_t - reference.clone())
                .abs()
                .max()
                .into_scalar::<f32>();
            assert!(d < 1e-4, "align_corners {ac}: max diff {d}");
            let via = regress_with_prior(cost.clone(), size, ac, Some(prior.clone()));
            let d: f32 = (via - reference).abs().max().into_scalar::<f32>();
            assert!(
                d < 1e-4,
                "regress_with_prior, align_corners {ac}: max diff {d}"
            );
            // The prior moves guided pixels towards their hint, and only those.
            let plain = regress_fused(&data, dims, size, ac, None);
            let (mut to_hint, mut before, mut guided) = (0f32, 0f32, 0);
            for i in 0..plain.len() {
                if !prior.has_prior(i) {
                    assert_eq!(plain[i], fused[i], "pixel {i} without a prior changed");
                } else {
                    let mu = prior.mu[i];
                    assert!((0.0..=23.0).contains(&fused[i]), "pixel {i}: {}", fused[i]);
                    // Strong priors pull towards the hint (a weak one under T > 1 need not:
                    // the temperature flattens the network's own distribution too).
                    if prior.log_gain[i] >= 40.0 {
                        guided += 1;
                        to_hint += (fused[i] - mu).abs();
                        before += (plain[i] - mu).abs();
                    }
                    if prior.log_gain[i] >= 40.0 {
                        // Near the hint: the cost's slope / T still tilts the peak, by
                        // sigma² · slope / T at most (under 2 sigma for these costs).
                        assert!(
                            (fused[i] - mu).abs() < 2.0 * prior.sigma,
                            "strong prior at {i}: {} vs hint {mu}",
                            fused[i]
                        );
                    }
                }
            }
            assert!(guided > 100, "{guided} strongly guided pixels");
            assert!(
                to_hint < 0.25 * before,
                "strong priors pull towards the hint: mean distance {} -> {}",
                before / guided as f32,
                to_hint / guided as f32
            );
        }
    }

    #[test]
    fn fused_regression_gradient_with_prior_matches_the_composition() {
        let plain = Device::flex();
        let device = Device::flex().autodiff();
        let dims = DIMS;
        let data = test_cost(0.4);
        let prior = test_prior();
        let size = [24, 20, 28];
        let g: Vec<f32> = (0..2 * 20 * 28)
            .map(|i| ((i * 13) % 7) as f32 * 0.3 - 0.9)
            .collect();
        let run = |fused: bool| {
            let cost =
                Tensor::<5>::from_data(TensorData::new(data.clone(), dims), &device).require_grad();
            let out = if fused {
                regress_with_prior(cost.clone(), size, true, Some(prior.clone()))
            } else {
                disparity_regression(with_prior(
                    upsample_cost(cost.clone(), size, true),
                    &prior,
                    0,
                ))
            };
            let weight = Tensor::<3>::from_data(TensorData::new(g.clone(), [2, 20, 28]), &device);
            let grads = (out * weight).sum().backward();
            let dc = cost.grad(&grads).expect("gradient of the cost");
            Tensor::<5>::from_data(dc.to_data(), &plain)
        };
        let (gf, gr) = (run(true), run(false));
        let scale: f32 = gr.clone().abs().max().into_scalar();
        let d: f32 = (gf - gr).abs().max().into_scalar();
        assert!(scale > 1e-3, "the reference gradient is not trivial");
        assert!(
            d < 1e-4 * scale.max(1.0),
            "gradient max diff {d} (max {scale})"
        );
    }

    /// A band's regression, fused (forward and backward) and composed, agree; its output
    /// is in absolute disparities inside the band; its prior acts at absolute levels; and a
    /// cost that lives inside the band gives the full volume's disparity.
    #[test]
    fn banded_regression_is_the_full_one_shifted_and_fused_equals_composed() {
        let plain = Device::flex();
        let device = Device::flex().autodiff();
        // A band of 4 of 12 quarter levels (max_disp 48), starting at quarter level 4.
        let band = DisparityBand {
            first: 4,
            levels: 4,
            total: 12,
        };
        let dims = [2, 1, 4, 5, 7];
        let n: usize = dims.iter().product();
        let data: Vec<f32> = (0..n)
            .map(|i| (((i * 37) % 23) as f32 - 11.0) * 0.4)
            .collect();
        // The prior of test_prior() moved into the band (hints at 17.5..37.3 px).
        let mut prior = (*test_prior()).clone();
        prior.mu.iter_mut().for_each(|m| *m += 16.0);
        let prior = Arc::new(prior);
        let g: Vec<f32> = (0..2 * 20 * 28)
            .map(|i| ((i * 13) % 7) as f32 * 0.3 - 0.9)
            .collect();
        for ac in [true, false] {
            for with in [None, Some(prior.clone())] {
                let run = |fused: bool| {
                    let cost = Tensor::<5>::from_data(TensorData::new(data.clone(), dims), &device)
                        .require_grad();
                    let out = if fused {
                        regress_band(cost.clone(), [20, 28], band, ac, with.clone())
                    } else {
                        let up = upsample_cost_band(cost.clone(), [20, 28], band, ac);
                        let up = match &with {
                            Some(p) => with_prior(up, p, band.start()),
                            None => up,
                        };
                        disparity_regression_from(up, band.start())
                    };
                    let weight =
                        Tensor::<3>::from_data(TensorData::new(g.clone(), [2, 20, 28]), &device);
                    let grads = (out.clone() * weight).sum().backward();
                    let dc = cost.grad(&grads).expect("gradient of the cost");
                    (
                        Tensor::<3>::from_data(out.to_data(), &plain),
                        Tensor::<5>::from_data(dc.to_data(), &plain),
                    )
                };
                let ((of, gf), (or, gr)) = (run(true), run(false));
                let d: f32 = (of.clone() - or).abs().max().into_scalar();
                assert!(
                    d < 1e-4,
                    "ac {ac}, prior {}: output max diff {d}",
                    with.is_some()
                );
                let scale: f32 = gr.clone().abs().max().into_scalar();
                let d: f32 = (gf - gr).abs().max().into_scalar();
                assert!(
                    scale > 1e-3 && d < 1e-4 * scale.max(1.0),
                    "gradient {d} of {scale}"
                );
                let out = of.into_data().try_to_vec::<f32>().unwrap();
                assert!(
                    out.iter().all(|&d| (16.0..=31.0).contains(&d)),
                    "absolute disparities inside the band 16..32"
                );
            }
        }
        // A scene inside the band: the cost peaks on the band's inner levels and is very low
        // outside it. The full volume's disparity is then the band's: the levels next to the
        // edges, where the band clamps and the full volume mixes in the levels beyond, hold
        // little mass either way. A band shifted by one quarter level would be 4 px off.
        let plane = 5 * 7;
        let inner: Vec<f32> = data
            .iter()
            .enumerate()
            .map(|(i, &v)| {
                let k = (i / plane) % 4;
                if k == 0 || k == 3 {
                    v - 12.0
                } else {
                    v
                }
            })
            .collect();
        let full_dims = [2, 1, 12, 5, 7];
        let mut full = vec![-60f32; full_dims.iter().product()];
        for b in 0..2 {
            for k in 0..4 {
                let src = &inner[(b * 4 + k) * plane..][..plane];
                full[(b * 12 + 4 + k) * plane..][..plane].copy_from_slice(src);
            }
        }
        let a = regress_fused(&full, full_dims, [48, 20, 28], false, None);
        let b = regress_rows(&inner, dims, [20, 28], band, false, None, None).0;
        let worst = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max);
        let mean = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).sum::<f32>() / a.len() as f32;
        println!("band vs full volume: max |d| {worst}, mean {mean}");
        assert!(worst < 0.01, "band vs full volume: max |d| {worst}");
        assert!(mean < 1e-3, "band vs full volume: mean |d| {mean}");
    }

    #[test]
    fn resize_matrix_rows_sum_to_one_and_hit_the_corners() {
        for &ac in &[true, false] {
            let m = linear_resize_matrix(48, 192, ac);
            for r in 0..192 {
                let s: f32 = m[r * 48..(r + 1) * 48].iter().sum();
                assert!((s - 1.0).abs() < 1e-6, "row {r} sums to {s}");
            }
        }
        let m = linear_resize_matrix(48, 192, true);
        assert_eq!(m[0], 1.0);
        assert_eq!(m[191 * 48 + 47], 1.0);
        // align_corners=false: output 0 maps to source -0.375 -> clamped to 0.
        let m = linear_resize_matrix(48, 192, false);
        assert_eq!(m[0], 1.0);
        // output 2 -> (2.5 * 0.25) - 0.5 = 0.125: 0.875 * x0 + 0.125 * x1.
        assert!((m[2 * 48] - 0.875).abs() < 1e-7 && (m[2 * 48 + 1] - 0.125).abs() < 1e-7);
    }
}
