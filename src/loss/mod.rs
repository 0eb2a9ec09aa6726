//! Training losses (SPEC §3). `supervised`: the official three-head smooth-L1 loss.

pub mod supervised;

pub use supervised::{smooth_l1_masked, supervised_loss, HEAD_WEIGHTS};
