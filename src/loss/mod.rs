//! Training losses (SPEC §3): `supervised`, the official three-head smooth-L1 loss;
//! `self_supervised`, the image-warping loss with SSIM and edge-aware smoothness.

pub mod self_supervised;
pub mod supervised;

pub use self_supervised::{self_supervised_loss, warp_right_to_left, SelfSupervisedWeights};
pub use supervised::{smooth_l1_masked, supervised_loss, HEAD_WEIGHTS};
