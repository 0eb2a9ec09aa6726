//! The network: PSMNet (Chang & Chen, CVPR 2018) as burn modules whose fields mirror the
//! official PyTorch names, so that the official checkpoints load key for key.
//!
//! Data flow of one forward ([`PsmNet::forward_guided`]):
//! [`feature`] (shared 2-D extractor with SPP, 1/4 resolution) → [`cost_volume`]
//! (concatenation volume `[B, 64, D/4, H/4, W/4]`; the guidance layer multiplies it here,
//! before `dres0`) → [`hourglass`] (3-D aggregation, stacked or basic) → [`regression`]
//! (trilinear upsampling, softmax over disparities, soft-argmin; the hint prior is added to
//! the matching cost before the softmax).
//!
//! [`weights`] imports the official checkpoints and reads and writes burn-native safetensors
//! (with the guidance a checkpoint was trained with as metadata).

pub mod cost_volume;
pub mod feature;
pub mod hourglass;
pub(crate) mod layers;
pub mod psmnet;
pub mod regression;
pub mod weights;

pub use psmnet::{GuidedPsmNet, PsmNet, PsmNetConfig, Variant};
