//! The concatenation cost volume (SPEC §1, "Cost volume").
//!
//! `[B, 2C, D/4, H/4, W/4]`, zero-initialised: at level `i`, channels `0..C` at columns
//! `>= i` hold `left[..., i:]` and channels `C..2C` hold `right[..., :W/4 - i]`; columns `< i`
//! stay zero. This is the volume that the guidance layer multiplies right before `dres0`.

use burn::prelude::*;

/// Builds the concatenation volume from left/right features `[B, C, H, W]` with `levels`
/// disparity levels (`max_disp / 4`). Differentiable in both feature maps.
pub fn concat_volume(left: Tensor<4>, right: Tensor<4>, levels: usize) -> Tensor<5> {
    concat_volume_from(left, right, 0, levels)
}

/// The concatenation volume of quarter levels `first..first + levels` only (a disparity band,
/// [`crate::band`]): slice `j` is level `first + j` of [`concat_volume`]'s.
pub fn concat_volume_from(
    left: Tensor<4>,
    right: Tensor<4>,
    first: usize,
    levels: usize,
) -> Tensor<5> {
    let [b, c, h, w] = left.dims();
    let device = left.device();
    let pair = Tensor::cat(vec![left.clone(), right.clone()], 1); // [B, 2C, H, W]
    let mut slices = Vec::with_capacity(levels);
    for i in first..first + levels {
        let level = if i == 0 {
            pair.clone()
        } else if i >= w {
            Tensor::zeros([b, 2 * c, h, w], &device)
        } else {
            let l = left.clone().slice(s![.., .., .., i..]);
            let r = right.clone().slice(s![.., .., .., ..w - i]);
            let shifted = Tensor::cat(vec![l, r], 1);
            let zeros = Tensor::zeros([b, 2 * c, h, i], &device);
            Tensor::cat(vec![zeros, shifted], 3)
        };
        slices.push(level.unsqueeze_dim::<5>(2));
    }
    Tensor::cat(slices, 2)
}
