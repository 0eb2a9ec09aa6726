//! Training losses (SPEC §3): `supervised`, the official three-head smooth-L1 loss;
//! `self_supervised`, the image-warping loss with SSIM and edge-aware smoothness.

pub mod self_supervised;
pub mod supervised;

pub(crate) use self_supervised::self_supervised_terms;
pub use self_supervised::{self_supervised_loss, warp_right_to_left, SelfSupervisedWeights};
pub(crate) use supervised::supervised_terms;
pub use supervised::{smooth_l1_masked, supervised_loss, HEAD_WEIGHTS};

use burn::prelude::*;

/// The sum of loss terms.
pub(crate) fn sum_terms(terms: Vec<(String, Tensor<1>)>) -> Tensor<1> {
    terms
        .into_iter()
        .map(|(_, t)| t)
        .reduce(|a, b| a + b)
        .expect("at least one term")
}
