//! The official supervised PSMNet loss: `0.5 SL1(pred1) + 0.7 SL1(pred2) + 1.0 SL1(pred3)`,
//! smooth L1 (Huber, delta 1) averaged over pixels with `0 < gt < max_disp`.

use burn::prelude::*;

/// Weights of the three stacked-hourglass heads (official `finetune.py` / `main.py`).
pub const HEAD_WEIGHTS: [f32; 3] = [0.5, 0.7, 1.0];

/// Smooth L1 (beta 1) between `pred` and `gt` `[B, H, W]`, averaged over `mask` (1 = valid).
/// Returns a one-element tensor; an empty mask gives 0 instead of NaN.
pub fn smooth_l1_masked(pred: Tensor<3>, gt: Tensor<3>, mask: Tensor<3>) -> Tensor<1> {
    let diff = (pred - gt).abs();
    let quadratic = diff.clone().powf_scalar(2.0).mul_scalar(0.5);
    let linear = diff.clone().sub_scalar(0.5);
    let small = diff.lower_elem(1.0);
    let huber = linear.mask_where(small, quadratic);
    let count = mask.clone().sum().clamp_min(1.0);
    (huber * mask).sum() / count
}

/// The weighted multi-head loss. `preds` holds one disparity per head (three for the stacked
/// hourglass, one for basic, which gets weight 1). `gt` `[B, H, W]` with invalid pixels at 0;
/// the mask is `0 < gt < max_disp` (official KITTI fine-tuning and SceneFlow rules combined).
pub fn supervised_loss(preds: &[Tensor<3>], gt: Tensor<3>, max_disp: usize) -> Tensor<1> {
    super::sum_terms(supervised_terms(preds, gt, max_disp))
}

/// The terms of [`supervised_loss`], weighted, by name (`head1`.. for the stacked hourglass,
/// `head` for basic): what a divergence message reports.
pub(crate) fn supervised_terms(
    preds: &[Tensor<3>],
    gt: Tensor<3>,
    max_disp: usize,
) -> Vec<(String, Tensor<1>)> {
    let mask = gt
        .clone()
        .greater_elem(0.0)
        .bool_and(gt.clone().lower_elem(max_disp as f32))
        .float();
    let weights: &[f32] = if preds.len() == 3 {
        &HEAD_WEIGHTS
    } else {
        &[1.0]
    };
    preds
        .iter()
        .zip(weights)
        .enumerate()
        .map(|(i, (p, &w))| {
            let name = if preds.len() == 1 {
                "head".to_string()
            } else {
                format!("head{}", i + 1)
            };
            (
                name,
                smooth_l1_masked(p.clone(), gt.clone(), mask.clone()).mul_scalar(w),
            )
        })
        .collect()
}
