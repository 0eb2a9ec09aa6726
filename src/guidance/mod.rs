//! Sparse guidance inside the cost volume (SPEC §2, the paper's method and its baseline).
//!
//! - [`config`]: the one guidance configuration (library, training TOML, CLI flags,
//!   checkpoint metadata) and the mode enum;
//! - [`hints`]: sparse disparity hints (files, depth maps, sampling from ground truth);
//! - [`patterns`]: hints as sensors deliver them (LiDAR lines, grids) and a noise model;
//! - [`consistency`]: hints that disagree with their same-colour neighbours dropped before
//!   expansion (beyond the paper);
//! - [`expansion`]: sparsity expansion over cross-based colour regions (paper 3.3);
//! - [`fields`]: per-pixel guidance fields, padding and downsampling to the 1/4 grid;
//! - [`enhancement`]: the differentiable layer that multiplies the concatenation volume
//!   (GSM, expansion, distance-weighted `f` and shifted `f^s`, paper 3.2 and 3.4);
//! - [`prior`]: the hint prior on the matching cost before the soft-argmin (beyond the
//!   paper: a robust Bayesian fusion of the network's distribution with the expanded hints);
//! - `reach`: how far the prior's wide layer reaches into gaps in the hints (beyond the
//!   paper: not past a multiple of the hints' own spacing);
//! - [`residual`]: the hints' residuals against the network's own output, propagated to
//!   the pixels the prior does not reach (beyond the paper);
//! - [`pipeline`]: the guided pipeline of one image, which every caller runs: the hints
//!   checked once, then expanded once for the fields and the prior.

pub mod config;
pub mod consistency;
pub mod enhancement;
pub mod expansion;
pub mod fields;
pub mod hints;
pub mod patterns;
pub mod pipeline;
pub mod prior;
pub(crate) mod reach;
pub mod residual;
pub(crate) mod temperature;

pub use config::{GuidanceConfig, GuidanceMode, GuidanceParams};
pub use enhancement::{GuidanceLayer, VolumeHook};
pub use expansion::{cross_expand, cross_expand_quarter, hint_only};
pub use fields::{Downsample, GuidanceFields, QuarterFields};
pub use hints::SparseHints;
pub use pipeline::{CheckedGuidance, GuidanceInputs, HintReport};
pub use prior::{HintPrior, PriorParams};
pub use residual::ResidualParams;

use burn::prelude::Device;

use crate::error::Result;
use crate::io::image::{Padding, RgbImage};

/// Guidance ready to run: a configuration and the enhancement layer built from it. Made by
/// [`crate::StereoModel::guidance`] (which also fills in what the weights recorded) and
/// passed whole to [`crate::StereoModel::predict_guided`], so that the layer and the
/// settings it was built from cannot drift apart.
#[derive(Debug)]
pub struct Guidance {
    /// The settings: mode, parameters, expansion, prior and consistency check.
    pub config: GuidanceConfig,
    /// The enhancement layer of `config` on the model's device.
    pub layer: GuidanceLayer,
}

impl Guidance {
    /// Validates `config` and builds its layer on `device` (no resolution against weights:
    /// see [`crate::StereoModel::guidance`] for that).
    pub fn new(config: GuidanceConfig, device: &Device) -> Result<Self> {
        let layer = config.init(device)?;
        Ok(Self { config, layer })
    }
}

/// Full-resolution guidance fields for a left image and its hints, as given (no check):
/// sparsity expansion for the expanding modes (along the hints' slopes where `expand_slope`
/// is on), the hint pixels alone for `gsm` (and `none`); within the declared `guided_area`.
pub fn full_fields(
    left: &RgbImage,
    hints: &SparseHints,
    config: &GuidanceConfig,
) -> Result<GuidanceFields> {
    let g = CheckedGuidance::unchecked(left, hints, config)?;
    if config.mode.expands() {
        g.expand(&left.to_rgb8(), config.tau, config.length)
    } else {
        Ok(hint_only(&g.hints))
    }
}

/// The 1/4 fields that the enhancement layer consumes: [`full_fields`], padded like the
/// images, then downsampled by the configured rule (for the expanding modes in one pass, the
/// same result). [`CheckedGuidance::inputs`] is the pipeline's way to them.
pub fn quarter_fields(
    left: &RgbImage,
    hints: &SparseHints,
    config: &GuidanceConfig,
    pad: Padding,
) -> Result<QuarterFields> {
    CheckedGuidance::unchecked(left, hints, config)?.quarter(left, pad)
}

/// The hint prior of one image, of its hints as given (no check): the expanded hints (tau,
/// L of `config`, whatever the volume mode) on the padded full-resolution grid, and the wide
/// layer's expansion where it is on; `None` when the prior is off.
/// [`CheckedGuidance::inputs`] is the pipeline's way to it.
pub fn hint_prior(
    left: &RgbImage,
    hints: &SparseHints,
    config: &GuidanceConfig,
    pad: Padding,
) -> Result<Option<HintPrior>> {
    if !config.prior_params().active() {
        return Ok(None);
    }
    Ok(CheckedGuidance::unchecked(left, hints, config)?
        .inputs(left, pad)?
        .prior)
}
