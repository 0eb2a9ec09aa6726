//! Training losses (SPEC §3): `supervised`, the official three-head smooth-L1 loss;
//! `self_supervised`, the image-warping loss with SSIM and edge-aware smoothness.

pub mod self_supervised;
pub mod supervised;

pub use self_supervised::{
    self_supervised_loss, self_supervised_terms, warp_right_to_left, SelfSupervisedWeights,
};
pub use supervised::{
    smooth_l1_masked, sum_terms, supervised_loss, supervised_terms, HEAD_WEIGHTS,
};
