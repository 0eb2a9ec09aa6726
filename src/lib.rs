//! # guided-stereo
//!
//! Deep stereo matching with sparse depth guidance on [burn]: PSMNet (Chang & Chen, CVPR
//! 2018) that loads the official PyTorch checkpoints and reproduces their disparities on CPU,
//! with a library API and a CLI around it.
//!
//! Where to find each concept:
//! - [`feature`]: the shared 2-D feature extractor with SPP;
//! - [`cost_volume`]: the concatenation volume (guidance acts on it before `dres0`);
//! - [`hourglass`]: 3-D aggregation (stacked hourglass and the basic variant);
//! - [`regression`]: trilinear upsampling, softmax and soft-argmin;
//! - [`model`]: the network and its configuration;
//! - [`weights`]: official-checkpoint import and burn-native weights;
//! - [`inference`]: preprocessing, padding and [`StereoModel`];
//! - [`guidance`]: sparse hints, sparsity expansion and the enhancement layer;
//! - [`disparity`], [`image_io`], [`metrics`], [`evaluation`], [`plot`]: file formats,
//!   metrics, paper-style tables and plots.

pub mod bench;
pub mod conv3d;
pub mod cost_volume;
pub mod data;
pub mod device;
pub mod disparity;
pub mod error;
pub mod evaluation;
pub mod feature;
pub mod guidance;
pub mod hourglass;
pub mod image_io;
pub mod inference;
pub mod layers;
pub mod loss;
pub mod memory;
pub mod metrics;
pub mod model;
pub mod plot;
pub mod regression;
pub mod train;
pub mod weights;

pub use burn;
pub use device::Backend;
pub use disparity::Disparity;
pub use error::{Error, Result};
pub use image_io::{read_pair, read_rgb, RgbImage};
pub use inference::{HintGuidance, StereoModel, Tiling, WeightsSource};
pub use metrics::{evaluate, Metrics};
pub use model::{PsmNet, PsmNetConfig, Variant};
