//! # guided-stereo
//!
//! Deep stereo matching with sparse depth guidance on [burn]: PSMNet (Chang & Chen, CVPR
//! 2018) that loads the official PyTorch checkpoints and reproduces their disparities on CPU,
//! with guidance inside the cost volume (Poggi et al. 2019; sparsity expansion, `f`, `f^s`)
//! and a hint prior before the soft-argmin, a library API and a CLI around it.
//!
//! The map (`ARCHITECTURE.md` has the whole of it), lower layers first; a module uses only
//! modules above it in this list:
//! - [`error`], [`rng`], [`device`]: the error type, the seeded generator, backend choice;
//! - [`io`]: images, disparity maps and their formats, atomic writes, plots;
//! - [`rectify`]: rectification of raw pairs (OpenCV's `stereoRectify`, lens models,
//!   remap) and the check that a pair's rows line up;
//! - `kernels` (crate-internal): the CPU kernels and the one instruction-set decision;
//! - [`guidance`]: hints, sparsity expansion, guidance fields, the enhancement layer, the
//!   hint prior, and the one [`guidance::GuidanceConfig`];
//! - [`net`]: the network (features, cost volume, hourglasses, regression) and its weights;
//! - [`inference`]: [`StereoModel`]: preprocessing, guided prediction, tiling, memory;
//! - [`eval`]: metrics and the comparison of guidance modes;
//! - [`data`], [`train`]: datasets, synthetic scenes, losses and the trainer;
//! - `cli` (feature `cli`): the command-line tool, one file per subcommand.

pub mod band;
pub mod data;
pub mod device;
pub mod error;
pub mod eval;
pub mod guidance;
pub mod inference;
pub mod io;
pub(crate) mod kernels;
pub mod net;
pub mod rectify;
pub mod rng;
pub mod train;

#[cfg(feature = "cli")]
pub mod cli;

pub use band::DisparityBand;
pub use burn;
pub use device::Backend;
pub use error::{Error, Result};
pub use eval::{evaluate, Metrics};
pub use guidance::{Guidance, GuidanceConfig, GuidanceMode, SparseHints};
pub use inference::{
    BandChoice, BandReport, Estimate, HintGuidance, Prediction, StereoModel, Tiling,
    WeightedMedian, WeightsSource,
};
pub use io::confidence::Confidence;
pub use io::disparity::Disparity;
pub use io::image::{read_pair, read_rgb, RgbImage};
pub use kernels::cpu::{
    test_skipped, Conv3dAlgorithm, Isa, Precision, Workload, ISA_VAR, SKIP_LOG_VAR,
};
pub use net::{PsmNet, PsmNetConfig, Variant};
