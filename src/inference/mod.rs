//! The inference library: load a model, feed it a stereo pair (and hints), get a disparity
//! map.
//!
//! - [`preprocess`]: the official `Test_img.py` preprocessing (normalisation, padding to a
//!   multiple of 16, crop back). Unlike the official script, an image that needs only top
//!   padding is cropped correctly (its `[top:, :-right]` slice is empty when right = 0);
//! - [`tiling`]: strips of rows for images whose cost volume does not fit;
//! - [`band`]: the disparity search band of a prediction (from the hints, a range, or every
//!   level) and the check that it did not cut the scene off;
//! - [`memory`]: how much memory a forward needs, and the plan that makes it fit;
//! - [`lr_check`]: the right view's disparity and the left-right consistency check;
//! - [`confidence`]: the network's confidence in its estimate, and the filter on it;
//! - [`pin`]: clean hints pin the pixels near them (their expanded value);
//! - [`median`]: the colour-weighted median filter of the output (edges onto colour edges);
//! - [`StereoModel`]: weights, guidance resolution and the predict functions.

pub mod band;
pub mod confidence;
pub mod lr_check;
pub mod median;
pub mod memory;
pub mod pin;
pub mod preprocess;
pub mod temporal;
pub mod tiling;

use std::path::Path;
use std::sync::Arc;

use burn::prelude::*;

pub use band::{BandChoice, BandReport};
pub use confidence::Prediction;
pub use lr_check::left_right_check;
pub use median::WeightedMedian;
pub use preprocess::{crop_prediction, crop_values, image_tensor, raw_tensor};
pub use temporal::{Stream, StreamFrame, TemporalPrior};
pub use tiling::{Strip, Tiling};

use crate::band::DisparityBand;
use crate::error::{Error, Result};
use crate::guidance::{residual, temperature, VolumeHook};
use crate::guidance::{
    CheckedGuidance, Guidance, GuidanceConfig, GuidanceFields, GuidanceLayer, HintReport,
    SparseHints,
};
use crate::io::confidence::Confidence;
use crate::io::disparity::Disparity;
use crate::io::image::{Padding, RgbImage};
use crate::net::psmnet::{PsmNet, PsmNetConfig};
use crate::net::regression::ConfidenceMeasure;
use crate::net::weights;

/// Where the weights of a [`StereoModel`] come from.
#[derive(Debug, Clone)]
pub enum WeightsSource<'a> {
    /// The official KITTI 2015 weights embedded in the binary (converted, see `checkpoints/`).
    Kitti2015,
    /// This project's guided checkpoint, embedded in the binary: the official weights
    /// fine-tuned with f^s guidance in the cost volume (see `checkpoints/README.md`).
    GuidedFs,
    /// The recommended guided model, embedded: the guided checkpoint fine-tuned with the hint
    /// prior before the soft-argmin (see `checkpoints/README.md`); it records its guidance.
    Guided,
    /// A file: burn-native `.safetensors`, a training checkpoint's `model.bpk` (its network
    /// part), or an official PyTorch checkpoint (`.tar`, `.pth`, `.pt`), imported on the fly.
    File(&'a Path),
}

/// A PSMNet ready for inference on one device.
#[derive(Debug)]
pub struct StereoModel {
    /// The network.
    pub net: PsmNet,
    /// Where it runs.
    pub device: Device,
    /// The guidance the weights were trained with (guided checkpoints record it); `None` for
    /// weights trained without guidance, such as the official ones.
    pub trained_guidance: Option<GuidanceConfig>,
    /// Inference in strips of rows (less memory, see [`Tiling`]); `None`: the whole image.
    pub tiling: Option<Tiling>,
    /// The disparity levels every prediction searches ([`band`]): every level by default
    /// (the official search); [`BandChoice::Auto`] draws a band from the hints.
    pub band: BandChoice,
    /// The colour-weighted median filter applied to every prediction of
    /// [`StereoModel::estimate`] ([`median`]); `None` (the default): the network's output
    /// as it is, as the official code gives it.
    pub median: Option<WeightedMedian>,
    /// Whether clean hints pin the pixels of their expansion region within
    /// [`pin::PIN_RADIUS_PX`] of them ([`pin`]); `true` by default (measured better there
    /// than the prior's soft pull, see [`pin`]).
    pub pin: bool,
}

/// Whether a path looks like a PyTorch checkpoint rather than safetensors.
pub(crate) fn is_pytorch_checkpoint(path: &Path) -> bool {
    !path
        .extension()
        .map(|e| e.eq_ignore_ascii_case("safetensors"))
        .unwrap_or(false)
}

impl<'a> WeightsSource<'a> {
    /// The weights a name stands for: `kitti2015`, `guided-fs` or `guided` (the embedded
    /// weights), else a file. The one reading of a weights name: `--weights`, the training
    /// TOML's `[model] init`.
    pub fn from_name(name: &'a Path) -> Self {
        match name.to_str() {
            Some("kitti2015") => Self::Kitti2015,
            Some("guided-fs") => Self::GuidedFs,
            Some("guided") => Self::Guided,
            _ => Self::File(name),
        }
    }

    /// `net` with these weights loaded, and the guidance they recorded (safetensors, embedded
    /// or on disk, may record one).
    pub(crate) fn load_into(
        &self,
        net: PsmNet,
        device: &Device,
    ) -> Result<(PsmNet, Option<GuidanceConfig>)> {
        // Safetensors (embedded or on disk) may record the guidance they were trained with.
        fn safetensors(
            net: PsmNet,
            bytes: Vec<u8>,
            origin: &Path,
        ) -> Result<(PsmNet, Option<GuidanceConfig>)> {
            let trained = weights::read_trained_guidance(&bytes, origin)?;
            Ok((
                weights::load_safetensors_bytes(net, bytes, origin)?,
                trained,
            ))
        }
        let embedded = |bytes: &[u8], file: &str| {
            (
                bytes.to_vec(),
                std::path::PathBuf::from(format!("<embedded {file}>")),
            )
        };
        let (bytes, origin) = match self {
            Self::Kitti2015 => embedded(
                weights::KITTI2015_SAFETENSORS,
                "psmnet_kitti2015.safetensors",
            ),
            Self::GuidedFs => embedded(
                weights::GUIDED_FS_SAFETENSORS,
                "psmnet_guided_fs.safetensors",
            ),
            Self::Guided => embedded(weights::GUIDED_SAFETENSORS, "psmnet_guided.safetensors"),
            Self::File(p) if p.extension().is_some_and(|e| e == "bpk") => {
                return Ok((weights::load_training_checkpoint(net, p, device)?, None));
            }
            Self::File(p) if is_pytorch_checkpoint(p) => {
                return Ok((weights::import_pytorch(net, p)?.0, None));
            }
            Self::File(p) => (
                std::fs::read(p).map_err(|e| Error::io(*p, e))?,
                p.to_path_buf(),
            ),
        };
        safetensors(net, bytes, &origin)
    }
}

impl StereoModel {
    /// Builds the network described by `config` and loads weights into it.
    pub fn load(config: &PsmNetConfig, weights: WeightsSource, device: &Device) -> Result<Self> {
        let (net, trained_guidance) = weights.load_into(config.init(device)?, device)?;
        Ok(Self {
            net,
            device: device.clone(),
            trained_guidance,
            tiling: None,
            band: BandChoice::Full,
            median: None,
            pin: true,
        })
    }

    /// `cfg` with the parameters it leaves unset (k, c, h, w, v, b, downsampling) taken from
    /// the guidance these weights were trained with, when the mode is the same: a guided
    /// checkpoint then runs with its trained values by default, and explicit values still win.
    pub fn resolve_guidance(&self, cfg: GuidanceConfig) -> GuidanceConfig {
        match &self.trained_guidance {
            Some(t) if t.mode == cfg.mode => cfg.with_unset_from(t),
            _ => cfg,
        }
    }

    /// The guidance to use with hints when the caller names no mode: the one these weights
    /// recorded (mode and every parameter, the hint prior included), else the one the
    /// bundled guided checkpoint recorded ([`weights::bundled_guidance`]: the hint prior,
    /// nothing in the cost volume); values set in `cfg` win.
    ///
    /// Decision: weights trained without guidance (the official KITTI weights, the command
    /// line's default) get the hint prior, not the paper's f^s. The volume modes applied
    /// to a network not trained with them made the hints worse than none: Motorcycle with
    /// 0.5 / 1 / 5 % of its ground truth as hints (seed 0), f^s EPE 2.85 / 2.95 / 3.95
    /// against 1.81 without hints; the prior with the guided checkpoint's settings 1.23 /
    /// 0.96 / 0.48 (the guided checkpoint itself 1.16 / 0.94 / 0.49; README "Sparse
    /// guidance"). Its settings were chosen on generated scenes for the guided checkpoint,
    /// not on Motorcycle.
    pub fn default_guidance(&self, cfg: GuidanceConfig) -> GuidanceConfig {
        let recorded = self
            .trained_guidance
            .as_ref()
            .unwrap_or_else(|| weights::bundled_guidance());
        cfg.with_mode(recorded.mode).with_unset_from(recorded)
    }

    /// `cfg` resolved against these weights ([`StereoModel::resolve_guidance`]), validated,
    /// and its enhancement layer built on this model's device: the one value that
    /// [`StereoModel::predict_guided`] takes.
    pub fn guidance(&self, cfg: GuidanceConfig) -> Result<Guidance> {
        Guidance::new(self.resolve_guidance(cfg), &self.device)
    }

    /// Whether these weights come with a guidance of their own (a guided checkpoint).
    pub fn has_guidance(&self) -> bool {
        self.trained_guidance.is_some()
    }

    /// Plans memory for an `h x w` pair before the forward ([`crate::inference::memory`]): when the
    /// whole image would not fit the memory this process may use and no tiling is set, sets
    /// [`StereoModel::tiling`] to strips that fit (64 rows of overlap) and returns them; an
    /// input that fits in no strip is an error that says what it needs and what fits. With a
    /// tiling already set, or the available memory unknown, nothing changes.
    pub fn fit_memory(&mut self, h: usize, w: usize) -> Result<Option<Tiling>> {
        if self.tiling.is_some() {
            return Ok(None);
        }
        let Some(available) = memory::available_mib() else {
            return Ok(None);
        };
        let plan = memory::plan((h, w), self.net.max_disp, 64, self.min_size(), available)?;
        if plan.is_some() {
            self.tiling = plan;
        }
        Ok(plan)
    }

    /// The official KITTI 2015 model (stacked hourglass, max_disp 192, align_corners true).
    pub fn kitti2015(device: &Device) -> Result<Self> {
        Self::load(&PsmNetConfig::new(), WeightsSource::Kitti2015, device)
    }

    /// The smallest width and height the network takes: its largest SPP pool at 1/4.
    pub fn min_size(&self) -> usize {
        4 * self.net.spp_pools.iter().copied().max().unwrap_or(1)
    }

    /// Checks a pair before running: same size, large enough for the network.
    pub fn check_pair(&self, left: &RgbImage, right: &RgbImage) -> Result<Padding> {
        if (left.width, left.height) != (right.width, right.height) {
            return Err(Error::sizes(
                "stereo pair",
                ("left", left.width, left.height),
                ("right", right.width, right.height),
            ));
        }
        let pad = Padding::to_multiple(left.height, left.width, 16);
        self.net
            .check_input_size(left.height + pad.top, left.width + pad.right)
            .map_err(|_| {
                Error::invalid(
                    "stereo pair",
                    format!(
                        "{}x{} is too small: this network needs at least {}x{} pixels",
                        left.width,
                        left.height,
                        self.min_size(),
                        self.min_size()
                    ),
                )
            })?;
        Ok(pad)
    }

    /// Dense disparity of the left view, with a hook on the cost volume (where guidance acts).
    pub fn predict_with(
        &self,
        left: &RgbImage,
        right: &RgbImage,
        volume_hook: impl FnOnce(Tensor<5>) -> Tensor<5>,
    ) -> Result<Disparity> {
        let pad = self.check_pair(left, right)?;
        let band = self.net.full_band();
        let hook = VolumeHook::Map(Box::new(volume_hook));
        Ok(self
            .run(left, right, pad, hook, None, &[], None, band, false)?
            .disparity)
    }

    /// The forward on a checked pair over `band`: padding, the network with the volume hook
    /// and the hint prior, crop back; with the confidence by `measure` when it is given, and
    /// with `plain` also the disparity without the prior (the final cost read back to the
    /// host and regressed twice: the disparity stays bit-identical on burn-flex). With
    /// `held_out` hints (`prior_temp_auto`), the prior's temperature is chosen from the
    /// network's cost before the regression (`guidance::temperature`).
    #[allow(clippy::too_many_arguments)]
    fn run(
        &self,
        left: &RgbImage,
        right: &RgbImage,
        pad: Padding,
        volume_hook: VolumeHook<'_>,
        prior: Option<crate::guidance::HintPrior>,
        held_out: &[temperature::HeldOut],
        measure: Option<ConfidenceMeasure>,
        band: DisparityBand,
        plain: bool,
    ) -> Result<Forward> {
        let l = image_tensor(left, pad, &self.device);
        let r = image_tensor(right, pad, &self.device);
        let (h, w) = (left.height, left.width);
        let calibrate = !held_out.is_empty() && prior.is_some();
        if measure.is_none() && !plain && !calibrate {
            let disp = self
                .net
                .forward_guided(l, r, false, volume_hook, prior.map(Arc::new), band)
                .pop()
                .expect("one head");
            return Ok(Forward {
                disparity: crop_prediction(disp, pad, h, w)?,
                confidence: None,
                plain: None,
                temp: None,
            });
        }
        let wp = w + pad.right;
        let crop = |v: &[f32]| crop_values(v, wp, pad, h, w);
        let mut chosen = None;
        let (disp, conf, plain) = self.net.forward_confidence_with(
            l,
            r,
            volume_hook,
            |levels| {
                let mut prior = prior?;
                if calibrate {
                    let mut coarse = vec![0f32; levels.coarse_len()];
                    chosen = temperature::choose(
                        held_out,
                        levels.len(),
                        levels.first(),
                        prior.temp,
                        |y, x, fine| levels.at(y, x, &mut coarse, fine),
                    );
                    prior.temp = chosen.unwrap_or(prior.temp);
                    chosen = Some(prior.temp);
                }
                Some(Arc::new(prior))
            },
            measure.unwrap_or(confidence::DEFAULT_MEASURE),
            band,
            plain,
        )?;
        Ok(Forward {
            disparity: Disparity::new(w, h, crop(&disp))?,
            confidence: measure
                .map(|_| Confidence::new(w, h, crop(&conf)))
                .transpose()?,
            plain: plain.map(|d| crop(&d)),
            temp: chosen,
        })
    }

    /// Dense disparity of the left view (official preprocessing, padding and crop), in strips
    /// when [`StereoModel::tiling`] is set.
    pub fn predict(&self, left: &RgbImage, right: &RgbImage) -> Result<Disparity> {
        Ok(self.predict_full(left, right, None, None)?.0)
    }

    /// Dense disparity guided by sparse hints: the guidance fields (expanded or hint-only,
    /// per the mode) modulate the cost volume through the layer before `dres0`, and the hint
    /// prior (where on) acts before the soft-argmin; in strips when [`StereoModel::tiling`]
    /// is set. `guidance` comes from [`StereoModel::guidance`].
    pub fn predict_guided(
        &self,
        left: &RgbImage,
        right: &RgbImage,
        hints: &SparseHints,
        guidance: &Guidance,
    ) -> Result<Disparity> {
        let guided = HintGuidance { hints, guidance };
        Ok(self.predict_full(left, right, Some(guided), None)?.0)
    }

    /// Dense disparity and the network's confidence in it by `measure` ([`confidence`];
    /// [`confidence::DEFAULT_MEASURE`] is the one chosen for the product), guided
    /// when `guided` is given, in strips when [`StereoModel::tiling`] is set. The disparity
    /// is the one [`StereoModel::predict`] / [`StereoModel::predict_guided`] give.
    pub fn predict_with_confidence(
        &self,
        left: &RgbImage,
        right: &RgbImage,
        guided: Option<HintGuidance<'_>>,
        measure: ConfidenceMeasure,
    ) -> Result<Prediction> {
        let (disparity, confidence) = self.predict_full(left, right, guided, Some(measure))?;
        Ok(Prediction {
            disparity,
            confidence: confidence.expect("asked for"),
        })
    }

    /// The one path behind [`StereoModel::predict`], [`StereoModel::predict_guided`] and
    /// [`StereoModel::predict_with_confidence`]: guided when `guided` is given (the hints'
    /// consistency check on the whole image, also when tiled), with the confidence by
    /// `measure` when it is given, in strips when [`StereoModel::tiling`] is set.
    pub fn predict_full(
        &self,
        left: &RgbImage,
        right: &RgbImage,
        guided: Option<HintGuidance<'_>>,
        measure: Option<ConfidenceMeasure>,
    ) -> Result<(Disparity, Option<Confidence>)> {
        let e = self.estimate(left, right, guided, measure, self.band)?;
        Ok((e.disparity, e.confidence))
    }

    /// [`StereoModel::predict_full`] over the disparity band `choice` picks ([`band`]): the
    /// band from the hints that pass the consistency check (`Auto`), a known range, or every
    /// level; a band that cuts off pixels (its edge check) is widened and the frame run
    /// again; then clean hints pin the pixels of their expansion region near them where
    /// [`StereoModel::pin`] is set ([`pin`]), and the median filter where
    /// [`StereoModel::median`] is set filters the pixels outside that region (the confidence
    /// stays the network's). Returns the prediction, which band it used and why, what the
    /// check made of the hints and how many pixels they pinned.
    pub fn estimate(
        &self,
        left: &RgbImage,
        right: &RgbImage,
        guided: Option<HintGuidance<'_>>,
        measure: Option<ConfidenceMeasure>,
        choice: BandChoice,
    ) -> Result<Estimate> {
        self.estimate_pinning(left, right, guided, measure, choice, self.pin)
    }

    /// [`StereoModel::estimate`] with pinning on or off whatever [`StereoModel::pin`] says:
    /// the temporal prior's hints (the previous frame's output) must not pin ([`pin`]).
    pub(crate) fn estimate_pinning(
        &self,
        left: &RgbImage,
        right: &RgbImage,
        guided: Option<HintGuidance<'_>>,
        measure: Option<ConfidenceMeasure>,
        choice: BandChoice,
        pin_hints: bool,
    ) -> Result<Estimate> {
        if let Some(m) = measure {
            confidence::check_measure(m)?;
        }
        self.check_pair(left, right)?;
        // The check runs once, on the whole image (also when tiled); its noise estimate
        // widens the prior (`GuidanceConfig::prior_params`).
        let checked = self.check_hints(left, guided)?;
        let guided = checked.as_ref().map(|(c, layer)| (c, *layer));
        let max_disp = self.net.max_disp;
        let mut report =
            band::initial_band(choice, guided.map(|(c, _)| c.hints.as_ref()), max_disp)?;
        if report.source == band::BandSource::NoHints {
            if let Some(r) = band::from_matches(left, right, max_disp)? {
                report = r;
            }
        }
        loop {
            let band = report.band;
            let (disparity, confidence, temp) = match self.tiling {
                Some(t) => self.tiled(left, right, guided, t, measure, band)?,
                None => self.whole(left, right, guided, measure, band)?,
            };
            report.edge_fraction = band::edge_fraction(&disparity, band);
            match band::widen(band, report.edge_fraction) {
                // Every level cuts nothing: `widen` is None there.
                Some(wider) => {
                    report.widenings += 1;
                    report.band = if report.widenings > band::MAX_WIDENINGS {
                        DisparityBand::full(max_disp)
                    } else {
                        wider
                    };
                }
                _ => {
                    let mut disparity = disparity;
                    let region = match &checked {
                        Some((c, _)) if pin_hints || self.median.is_some() => {
                            pin::clean_region(left, c)?
                        }
                        _ => None,
                    };
                    let pinned_px = match &region {
                        Some(f) if pin_hints => pin::pin(&mut disparity, f),
                        _ => 0,
                    };
                    if let Some(m) = self.median {
                        let keep = region.as_ref().map(GuidanceFields::region_mask);
                        disparity = m.apply_keeping(left, &disparity, keep.as_deref())?;
                    }
                    return Ok(Estimate {
                        disparity,
                        confidence,
                        band: report,
                        hints: checked.as_ref().map(|(c, _)| HintReport {
                            prior_temp: temp.map(f64::from),
                            ..c.report()
                        }),
                        pinned_px,
                    });
                }
            }
        }
    }

    /// The guided pipeline's first step for `left`: the hints of `guided` checked once
    /// ([`CheckedGuidance::check`]), with the layer they run through.
    fn check_hints<'g>(
        &self,
        left: &RgbImage,
        guided: Option<HintGuidance<'g>>,
    ) -> Result<Option<(CheckedGuidance<'g>, &'g GuidanceLayer)>> {
        guided
            .map(|g| {
                let c =
                    CheckedGuidance::check(left, g.hints, &g.guidance.config, self.net.max_disp)?;
                Ok((c, &g.guidance.layer))
            })
            .transpose()
    }

    /// The whole image over `band`, guided by checked hints or not, with the confidence when
    /// `measure` is given: the pipeline's second step (fields and prior of the padded image,
    /// the weight volume of the band), the forward, and the residual propagation where it is
    /// on ([`crate::guidance::residual`]: the hints' residuals against the network's output
    /// without the prior, carried to the pixels the prior does not cover). Also returns the
    /// prior's temperature where it was chosen per image (`prior_temp_auto`).
    fn whole(
        &self,
        left: &RgbImage,
        right: &RgbImage,
        guided: Option<(&CheckedGuidance<'_>, &GuidanceLayer)>,
        measure: Option<ConfidenceMeasure>,
        band: DisparityBand,
    ) -> Result<Whole> {
        let pad = self.check_pair(left, right)?;
        let Some((checked, layer)) = guided else {
            let f = self.run(
                left,
                right,
                pad,
                VolumeHook::None,
                None,
                &[],
                measure,
                band,
                false,
            )?;
            return Ok((f.disparity, f.confidence, None));
        };
        let inputs = checked.inputs(left, pad)?;
        let hook = layer.volume_hook(&[inputs.fields], band, &self.device);
        let prior = inputs.prior;
        let held_out = match &prior {
            Some(_) if checked.config.prior_temp_auto == Some(true) => {
                checked.held_out(left, pad)?
            }
            _ => Vec::new(),
        };
        let residual = checked.config.residual_params();
        let propagate = residual.active() && checked.hints.count() > 0;
        let covered = prior
            .as_ref()
            .filter(|_| propagate)
            .map(|p| covered_pixels(p, pad, left.height, left.width));
        let f = self.run(
            left, right, pad, hook, prior, &held_out, measure, band, propagate,
        )?;
        let mut disp = f.disparity;
        if let Some(plain) = f.plain {
            residual::propagate(
                left,
                &checked.hints,
                &plain,
                &mut disp.data,
                covered.as_deref(),
                &residual,
            )?;
        }
        Ok((disp, f.confidence, f.temp))
    }

    /// The prediction (guided when `guidance` is given) in horizontal strips of `tiling.rows`
    /// output rows, each run with `tiling.overlap` rows of context above and below and only
    /// its own rows kept: the memory of a strip instead of the whole image's cost volume (see
    /// [`Tiling`] for what it costs in accuracy). The hints are checked on the whole image.
    /// An image that fits one strip is predicted whole (the same result as without tiling).
    pub fn predict_tiled(
        &self,
        left: &RgbImage,
        right: &RgbImage,
        guidance: Option<HintGuidance<'_>>,
        tiling: Tiling,
    ) -> Result<Disparity> {
        self.check_pair(left, right)?;
        let checked = self.check_hints(left, guidance)?;
        let guided = checked.as_ref().map(|(c, layer)| (c, *layer));
        Ok(self
            .tiled(left, right, guided, tiling, None, self.net.full_band())?
            .0)
    }

    /// [`StereoModel::predict_tiled`] of checked hints, with the confidence when `measure`
    /// is given.
    fn tiled(
        &self,
        left: &RgbImage,
        right: &RgbImage,
        guided: Option<(&CheckedGuidance<'_>, &GuidanceLayer)>,
        tiling: Tiling,
        measure: Option<ConfidenceMeasure>,
        band: DisparityBand,
    ) -> Result<Whole> {
        let pad = Padding::to_multiple(left.height, left.width, 16);
        let strips = tiling.strips(left.height, self.min_size(), pad.top)?;
        let (w, h) = (left.width, left.height);
        let mut out = vec![0.0f32; w * h];
        let mut conf = measure.map(|_| vec![0.0f32; w * h]);
        let mut temps = Vec::new();
        for strip in &strips {
            let rows = strip.input.end - strip.input.start;
            let crop = |img: &RgbImage| img.crop(0, strip.input.start, w, rows);
            let (l, r) = (crop(left)?, crop(right)?);
            let strip_checked = guided.map(|(c, layer)| (c.rows(strip.input.clone()), layer));
            let strip_guided = strip_checked.as_ref().map(|(c, layer)| (c, *layer));
            let (disp, c, t) = self.whole(&l, &r, strip_guided, measure, band)?;
            temps.extend(t);
            let skip = strip.output.start - strip.input.start;
            let keep = (strip.output.end - strip.output.start) * w;
            let rows_out = strip.output.start * w..strip.output.end * w;
            out[rows_out.clone()].copy_from_slice(&disp.data[skip * w..skip * w + keep]);
            if let (Some(all), Some(c)) = (&mut conf, c) {
                all[rows_out].copy_from_slice(&c.data[skip * w..skip * w + keep]);
            }
        }
        // Each strip chooses its own temperature; the report gives their mean.
        let temp = (!temps.is_empty()).then(|| temps.iter().sum::<f32>() / temps.len() as f32);
        Ok((
            Disparity::new(w, h, out)?,
            conf.map(|c| Confidence::new(w, h, c)).transpose()?,
            temp,
        ))
    }
}

/// What [`StereoModel::whole`] and [`StereoModel::tiled`] return: the disparity, the
/// confidence when asked for, and the prior's temperature where it was chosen per image.
type Whole = (Disparity, Option<Confidence>, Option<f32>);

/// What [`StereoModel::run`] returns.
struct Forward {
    disparity: Disparity,
    /// The confidence, when asked for.
    confidence: Option<Confidence>,
    /// The disparity without the prior, when asked for (cropped, row-major).
    plain: Option<Vec<f32>>,
    /// The prior's temperature, where it was chosen per image (`prior_temp_auto`).
    temp: Option<f32>,
}

/// Which pixels of the image (`h x w`, cropped from the prior's padded grid) the hint prior
/// covers.
fn covered_pixels(
    prior: &crate::guidance::HintPrior,
    pad: Padding,
    h: usize,
    w: usize,
) -> Vec<bool> {
    let wp = w + pad.right;
    (0..h)
        .flat_map(|y| (0..w).map(move |x| (y + pad.top) * wp + x))
        .map(|i| prior.has_prior(i))
        .collect()
}

/// A prediction with the band it searched ([`StereoModel::estimate`]).
#[derive(Debug, Clone)]
pub struct Estimate {
    /// Disparity of the left view.
    pub disparity: Disparity,
    /// The network's confidence, when a measure was asked for.
    pub confidence: Option<Confidence>,
    /// Which disparity band the prediction searched, and why.
    pub band: BandReport,
    /// What the consistency check made of the hints, when there were hints.
    pub hints: Option<HintReport>,
    /// How many pixels clean hints pinned ([`pin`]; 0 without hints or pinning).
    pub pinned_px: usize,
}

/// Hints and how they guide the cost volume, for [`StereoModel::predict_tiled`].
#[derive(Clone, Copy)]
pub struct HintGuidance<'a> {
    /// The sparse hints (full image).
    pub hints: &'a SparseHints,
    /// The settings and the enhancement layer.
    pub guidance: &'a Guidance,
}
