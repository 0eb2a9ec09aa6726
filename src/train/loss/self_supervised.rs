//! Self-supervised loss (SPEC §3; Zhong et al. 2017 as re-implemented in the paper, with
//! Monodepth's photometric form): the right image warped into the left view with the
//! predicted disparity, `alpha (1 - SSIM) / 2 + (1 - alpha) |I - I~|` with alpha = 0.85 and
//! 3x3 SSIM, samples that fall outside the right image masked out, plus a first-order
//! edge-aware smoothness term and an optional sparse-hint term.

use burn::nn::pool::AvgPool2dConfig;
use burn::prelude::*;

/// Weights of the self-supervised terms.
#[derive(Debug, Clone, Copy, serde::Serialize, serde::Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SelfSupervisedWeights {
    /// SSIM share of the photometric term (0.85).
    pub alpha: f32,
    /// Edge-aware smoothness weight (Monodepth: 0.1).
    pub smoothness: f32,
    /// Weight of the L1 term on hint pixels (0 = off).
    pub hints: f32,
}

impl Default for SelfSupervisedWeights {
    fn default() -> Self {
        Self {
            alpha: 0.85,
            smoothness: 0.1,
            hints: 0.0,
        }
    }
}

/// Samples `right` `[B, C, H, W]` at `(x - disp, y)` with linear interpolation along x.
/// Returns the warped image and the mask `[B, 1, H, W]` of samples inside the image.
/// Differentiable in `disp` (through the interpolation weights) and in `right`.
pub fn warp_right_to_left(right: Tensor<4>, disp: Tensor<3>) -> (Tensor<4>, Tensor<4>) {
    let [b, c, h, w] = right.dims();
    let device = right.device();
    let xs = Tensor::<1, Int>::arange(0..w as i64, &device)
        .float()
        .reshape([1, 1, 1, w]);
    let src = xs - disp.unsqueeze_dim::<4>(1); // [B, 1, H, W]
    let inside = src
        .clone()
        .greater_equal_elem(0.0)
        .bool_and(src.clone().lower_equal_elem((w - 1) as f32))
        .float();
    let src = src.clamp(0.0, (w - 1) as f32);
    let x0 = src.clone().detach().floor();
    let frac = src - x0.clone(); // gradient flows through the fractional part
    let i0 = x0.clone().int();
    let i1 = (x0 + 1.0).clamp_max((w - 1) as f32).int();
    let gather = |idx: Tensor<4, Int>| right.clone().gather(3, idx.expand([b, c, h, w]));
    let warped = gather(i0) * (frac.clone().neg() + 1.0) + gather(i1) * frac;
    (warped, inside)
}

/// Mean 3x3 SSIM map (valid windows only, `[B, C, H - 2, W - 2]`), C1 = 0.01², C2 = 0.03².
pub(crate) fn ssim3(x: Tensor<4>, y: Tensor<4>) -> Tensor<4> {
    let avg = AvgPool2dConfig::new([3, 3]).with_strides([1, 1]).init();
    let pool = |t: Tensor<4>| avg.forward(t);
    let (c1, c2) = (0.01f32 * 0.01, 0.03f32 * 0.03);
    let mx = pool(x.clone());
    let my = pool(y.clone());
    let sxx = pool(x.clone() * x.clone()) - mx.clone() * mx.clone();
    let syy = pool(y.clone() * y.clone()) - my.clone() * my.clone();
    let sxy = pool(x * y) - mx.clone() * my.clone();
    let num = (mx.clone() * my.clone() * 2.0 + c1) * (sxy * 2.0 + c2);
    let den = (mx.clone() * mx + my.clone() * my + c1) * (sxx + syy + c2);
    num / den
}

/// Photometric loss between `left` and the warp of `right` by `disp`, over pixels whose
/// sample lies inside the right image (interior pixels, where the 3x3 SSIM is defined).
pub fn photometric_loss(
    left: Tensor<4>,
    right: Tensor<4>,
    disp: Tensor<3>,
    alpha: f32,
) -> Tensor<1> {
    let [_, _, h, w] = left.dims();
    let (warped, mask) = warp_right_to_left(right, disp);
    let interior = |t: Tensor<4>| t.slice(s![.., .., 1..h - 1, 1..w - 1]);
    let ssim = ssim3(left.clone(), warped.clone());
    let dssim = (ssim.neg() + 1.0).clamp(0.0, 2.0) / 2.0;
    let l1 = interior((left - warped).abs());
    let per_px = (dssim * alpha + l1 * (1.0 - alpha)).mean_dim(1); // [B, 1, h-2, w-2]
    let m = interior(mask);
    (per_px * m.clone()).sum() / m.sum().clamp_min(1.0)
}

/// First-order edge-aware smoothness `|dx d| e^{-|dx I|} + |dy d| e^{-|dy I|}` on the
/// disparity normalised by its mean (scale invariant, as Monodepth 2).
pub fn smoothness_loss(disp: Tensor<3>, image: Tensor<4>) -> Tensor<1> {
    let [_, h, w] = disp.dims();
    let d = disp.clone() / disp.mean().clamp_min(1e-3).reshape([1, 1, 1]);
    let d = d.unsqueeze_dim::<4>(1);
    let dx_d =
        (d.clone().slice(s![.., .., .., 1..w]) - d.clone().slice(s![.., .., .., 0..w - 1])).abs();
    let dy_d = (d.clone().slice(s![.., .., 1..h, ..]) - d.slice(s![.., .., 0..h - 1, ..])).abs();
    let dx_i = (image.clone().slice(s![.., .., .., 1..w])
        - image.clone().slice(s![.., .., .., 0..w - 1]))
    .abs()
    .mean_dim(1);
    let dy_i = (image.clone().slice(s![.., .., 1..h, ..]) - image.slice(s![.., .., 0..h - 1, ..]))
        .abs()
        .mean_dim(1);
    (dx_d * dx_i.neg().exp()).mean() + (dy_d * dy_i.neg().exp()).mean()
}

/// The whole self-supervised loss for the final prediction `disp` `[B, H, W]` of the pair
/// `left`, `right` (`[B, 3, H, W]` in [0, 1], not normalised); `hints` `[B, H, W]` (0 = none)
/// adds an L1 term on hint pixels when its weight is > 0.
pub fn self_supervised_loss(
    left: Tensor<4>,
    right: Tensor<4>,
    disp: Tensor<3>,
    hints: Option<Tensor<3>>,
    weights: &SelfSupervisedWeights,
) -> Tensor<1> {
    super::sum_terms(self_supervised_terms(left, right, disp, hints, weights))
}

/// The weighted terms of [`self_supervised_loss`] by name (`photometric`, `smoothness`,
/// `hints`): what a divergence message reports.
pub(crate) fn self_supervised_terms(
    left: Tensor<4>,
    right: Tensor<4>,
    disp: Tensor<3>,
    hints: Option<Tensor<3>>,
    weights: &SelfSupervisedWeights,
) -> Vec<(String, Tensor<1>)> {
    let mut terms = vec![(
        "photometric".to_string(),
        photometric_loss(left.clone(), right, disp.clone(), weights.alpha),
    )];
    if weights.smoothness > 0.0 {
        terms.push((
            "smoothness".into(),
            smoothness_loss(disp.clone(), left) * weights.smoothness,
        ));
    }
    if let (Some(h), true) = (hints, weights.hints > 0.0) {
        let m = h.clone().greater_elem(0.0).float();
        let l1 = ((disp - h).abs() * m.clone()).sum() / m.sum().clamp_min(1.0);
        terms.push(("hints".into(), l1 * weights.hints));
    }
    terms
}
