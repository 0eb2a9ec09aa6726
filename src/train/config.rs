//! Training configuration (TOML, serde). Unknown or misspelt fields are errors that name
//! the field, the line and the column.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::data::DatasetConfig;
use crate::device::Backend;
use crate::error::{Error, Result};
use crate::guidance::GuidanceConfig;
use crate::net::psmnet::{PsmNetConfig, Variant};
use crate::train::loss::SelfSupervisedWeights;

/// A whole training run.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Run name (the default output folder is `runs/<name>`).
    pub name: String,
    /// Seed of every random choice (samples, crops, augmentation, hints).
    #[serde(default)]
    pub seed: u64,
    /// Number of optimiser steps.
    pub steps: u64,
    /// Compute backend (autodiff is added).
    #[serde(default)]
    pub backend: Backend,
    /// The network.
    pub model: ModelSection,
    /// Guidance inside the cost volume during training (and validation).
    #[serde(default)]
    pub guidance: GuidanceSection,
    /// Data.
    pub data: DataSection,
    /// Loss.
    #[serde(default)]
    pub loss: LossSection,
    /// Optimiser.
    #[serde(default)]
    pub optim: OptimSection,
    /// Checkpoints, logging and validation.
    #[serde(default)]
    pub checkpoint: CheckpointSection,
}

/// `[model]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ModelSection {
    /// `stacked` or `basic`.
    #[serde(default)]
    pub variant: Variant,
    /// Disparity levels (multiple of 4).
    #[serde(default = "default_max_disp")]
    pub max_disp: usize,
    /// Upsampling convention.
    #[serde(default = "default_true")]
    pub align_corners: bool,
    /// SPP pool sizes (small values for small crops).
    #[serde(default = "default_pools")]
    pub spp_pools: [usize; 4],
    /// Initial weights: `random`, or a weights name as `--weights` takes it: `kitti2015`
    /// (bundled), `guided-fs`, `guided` (the bundled guided checkpoints), a weight file
    /// (`.safetensors`, an official `.tar`/`.pth`), or another run's `model.bpk` (a recipe
    /// in stages).
    #[serde(default)]
    pub init: InitWeights,
    /// Parts that are not trained: `feature_extraction`, `aggregation`, `guidance`.
    /// A frozen part also keeps its BatchNorm statistics (its BN runs in eval mode).
    #[serde(default)]
    pub freeze: Vec<FrozenPart>,
    /// BatchNorm during training: `train` (batch statistics, running statistics updated: the
    /// official recipe, meant for batch 12) or `frozen` (running statistics, affine trained:
    /// what keeps a pre-trained network accurate when fine-tuning with batch 1).
    #[serde(default)]
    pub batch_norm: BatchNormMode,
}

/// The initial weights of a run (`[model] init`; a string in the TOML and the run's
/// recorded config, as before the type).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(from = "String", into = "String")]
pub enum InitWeights {
    /// Random, seeded with the run's seed (reproducible).
    Random,
    /// A weights name, read by [`crate::WeightsSource::from_name`] as `--weights` is.
    Weights(PathBuf),
}

impl Default for InitWeights {
    fn default() -> Self {
        Self::Weights(PathBuf::from("kitti2015"))
    }
}

impl From<String> for InitWeights {
    fn from(s: String) -> Self {
        if s == "random" {
            Self::Random
        } else {
            Self::Weights(PathBuf::from(s))
        }
    }
}

impl From<&str> for InitWeights {
    fn from(s: &str) -> Self {
        Self::from(s.to_string())
    }
}

impl From<InitWeights> for String {
    fn from(w: InitWeights) -> Self {
        match w {
            InitWeights::Random => "random".into(),
            InitWeights::Weights(p) => p.display().to_string(),
        }
    }
}

/// A part of the network that a run does not train (`[model] freeze`).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum FrozenPart {
    /// The feature extractor (`feature_extraction`).
    FeatureExtraction,
    /// The cost aggregation: the 3-D convolutions and hourglasses.
    Aggregation,
    /// The guidance layer's parameters.
    Guidance,
}

/// How BatchNorm behaves while training.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum BatchNormMode {
    /// Normalise by batch statistics and update the running statistics.
    #[default]
    Train,
    /// Normalise by the running statistics; gamma and beta still train.
    Frozen,
}

fn default_max_disp() -> usize {
    192
}
fn default_true() -> bool {
    true
}
fn default_pools() -> [usize; 4] {
    [64, 32, 16, 8]
}

impl ModelSection {
    /// The network configuration.
    pub fn config(&self) -> PsmNetConfig {
        PsmNetConfig::new()
            .with_variant(self.variant)
            .with_max_disp(self.max_disp)
            .with_align_corners(self.align_corners)
            .with_spp_pools(self.spp_pools)
    }
}

/// `[guidance]`: the guidance during training and validation, one table in the TOML: the
/// keys of [`GuidanceConfig`] (the one guidance configuration, parameters in
/// full-resolution px) beside the keys that say how training hints are drawn
/// ([`HintSampling`]). Unknown keys are errors that name them.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct GuidanceSection {
    /// The guidance itself.
    pub layer: GuidanceConfig,
    /// How the training hints are drawn.
    pub sampling: HintSampling,
}

/// How training hints are drawn from each sample's ground truth (the `[guidance]` keys that
/// are not [`GuidanceConfig`]'s).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HintSampling {
    /// Hint density range, drawn uniformly per sample (fraction of valid GT pixels).
    pub hint_density: [f64; 2],
    /// Share of samples trained without any hint, so that the network keeps working unguided
    /// (a first 40-step run with hints in every sample lost its unguided accuracy).
    pub no_hint_fraction: f64,
    /// Gaussian noise (px) on every training hint, so that the network learns hints as
    /// sensors deliver them: one value (`0.3`), or a range (`[0.0, 1.0]`) drawn per sample
    /// so that one recipe sees clean and noisy sensors alike.
    pub hint_noise: PerSample,
    /// Fraction of training hints replaced by a uniform value over the sample's ground-truth
    /// range (gross outliers): one value or a range drawn per sample, as `hint_noise`.
    pub hint_outliers: PerSample,
    /// Share of samples whose hints are LiDAR-like scan lines (16 to 64 beams, parallax
    /// outliers at depth edges) instead of uniform.
    pub lidar_fraction: f64,
    /// Share of samples whose hints cover only the rows below a random line (from 20-70 %
    /// of the height to the bottom: a forward LiDAR's band), so that the network learns
    /// where there are no hints as well as where there are (eval's `--hint-region
    /// rows:0.4:1`). 0 (the default and every recipe before `guided_prior_thin.toml`) draws
    /// nothing more, so earlier recipes sample exactly the hints they did.
    pub partial_fraction: f64,
    /// Share of samples that lose their hints inside 1 to 12 random discs of 3-18 % of the
    /// height in radius (eval's `--hint-region holes:COUNT:RADIUS`): a sensor's dropouts of
    /// whole areas (glass, dark or distant surfaces). 0, the default, draws nothing more.
    pub dropout_fraction: f64,
}

/// A hint-sampling parameter: one value for every sample (`0.3`), or a range (`[0.0, 1.0]`)
/// drawn uniformly per sample. One value draws nothing, so recipes written with one sample
/// exactly the hints they did before ranges existed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(untagged)]
pub enum PerSample {
    /// The same value for every sample.
    Fixed(f64),
    /// `[lo, hi]`, drawn uniformly per sample.
    Range([f64; 2]),
}

impl PerSample {
    /// The smallest and the largest value it takes.
    pub fn bounds(self) -> [f64; 2] {
        match self {
            Self::Fixed(v) => [v, v],
            Self::Range(r) => r,
        }
    }

    /// This sample's value: the fixed one, or one drawn from `rng` (which a fixed value
    /// leaves untouched).
    pub(crate) fn draw(self, rng: &mut crate::rng::SplitMix64) -> f64 {
        match self {
            Self::Fixed(v) => v,
            Self::Range([lo, hi]) => lo + (hi - lo) * crate::rng::unit(rng),
        }
    }

    /// An error naming `key` unless it is a value or an ordered range (each end's own limits
    /// are the caller's: [`TrainConfig::validate`] checks both as noises).
    fn check(self, key: &str) -> Result<()> {
        let [lo, hi] = self.bounds();
        if lo <= hi {
            return Ok(());
        }
        Err(Error::invalid(
            key,
            format!("[{lo}, {hi}] is not a range (expected lo <= hi)"),
        ))
    }
}

/// A number or a two-number list; anything else is an error that quotes it (serde's own
/// untagged enums say only that no variant matched).
impl<'de> Deserialize<'de> for PerSample {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct Visitor;
        impl<'de> serde::de::Visitor<'de> for Visitor {
            type Value = PerSample;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a number or a range [lo, hi]")
            }
            fn visit_f64<E: serde::de::Error>(self, v: f64) -> std::result::Result<PerSample, E> {
                Ok(PerSample::Fixed(v))
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> std::result::Result<PerSample, E> {
                Ok(PerSample::Fixed(v as f64))
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> std::result::Result<PerSample, E> {
                Ok(PerSample::Fixed(v as f64))
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(
                self,
                mut seq: A,
            ) -> std::result::Result<PerSample, A::Error> {
                use serde::de::Error as _;
                let lo: f64 = seq
                    .next_element()?
                    .ok_or_else(|| A::Error::invalid_length(0, &self))?;
                let hi: f64 = seq
                    .next_element()?
                    .ok_or_else(|| A::Error::invalid_length(1, &self))?;
                if seq.next_element::<f64>()?.is_some() {
                    return Err(A::Error::invalid_length(3, &self));
                }
                Ok(PerSample::Range([lo, hi]))
            }
        }
        d.deserialize_any(Visitor)
    }
}

impl From<f64> for PerSample {
    fn from(v: f64) -> Self {
        Self::Fixed(v)
    }
}

impl HintSampling {
    /// The table keys of this struct (the rest of `[guidance]` is [`GuidanceConfig`]'s).
    const KEYS: [&'static str; 7] = [
        "hint_density",
        "no_hint_fraction",
        "hint_noise",
        "hint_outliers",
        "lidar_fraction",
        "partial_fraction",
        "dropout_fraction",
    ];
}

impl Default for HintSampling {
    fn default() -> Self {
        Self {
            hint_density: [0.02, 0.10],
            no_hint_fraction: 0.0,
            hint_noise: PerSample::Fixed(0.0),
            hint_outliers: PerSample::Fixed(0.0),
            lidar_fraction: 0.0,
            partial_fraction: 0.0,
            dropout_fraction: 0.0,
        }
    }
}

impl<'de> Deserialize<'de> for GuidanceSection {
    /// One table split by key: `HintSampling::KEYS` to the sampling, the rest to the
    /// [`GuidanceConfig`], each rejecting what it does not know.
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        use serde::de::Error as _;
        let mut layer = toml::Table::deserialize(d)?;
        let mut sampling = toml::Table::new();
        for key in HintSampling::KEYS {
            if let Some(v) = layer.remove(key) {
                sampling.insert(key.to_string(), v);
            }
        }
        Ok(Self {
            layer: toml::Value::Table(layer)
                .try_into()
                .map_err(D::Error::custom)?,
            sampling: toml::Value::Table(sampling)
                .try_into()
                .map_err(D::Error::custom)?,
        })
    }
}

impl Serialize for GuidanceSection {
    /// The one `[guidance]` table again (unset parameters left out).
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        use serde::ser::Error as _;
        let mut table = toml::Table::try_from(&self.layer).map_err(S::Error::custom)?;
        table.extend(toml::Table::try_from(&self.sampling).map_err(S::Error::custom)?);
        table.serialize(s)
    }
}

/// `[data]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DataSection {
    /// Training data.
    pub train: DatasetConfig,
    /// Validation data (default: a deterministic split of `train`).
    #[serde(default)]
    pub val: Option<DatasetConfig>,
    /// Validation share when `val` is not given (every 1/f-th sample; 0 = none).
    #[serde(default = "default_val_fraction")]
    pub val_fraction: f64,
    /// Random crop `[height, width]` (official: 256 x 512).
    pub crop: [usize; 2],
    /// Photometric augmentation strength (0 = off).
    #[serde(default)]
    pub photometric: f64,
    /// Samples per optimiser micro-step.
    #[serde(default = "default_one")]
    pub batch_size: usize,
    /// Micro-steps whose gradients are accumulated into one optimiser step.
    #[serde(default = "default_one")]
    pub accumulation: usize,
}

fn default_val_fraction() -> f64 {
    0.2
}
fn default_one() -> usize {
    1
}

/// Which loss.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum LossKind {
    /// Smooth L1 on the three heads against ground truth.
    #[default]
    Supervised,
    /// Image warping (no ground truth used).
    SelfSupervised,
}

/// `[loss]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LossSection {
    /// `supervised` or `self_supervised`.
    #[serde(default)]
    pub kind: LossKind,
    /// Self-supervised weights (alpha, smoothness, hints).
    #[serde(default)]
    pub self_supervised: SelfSupervisedWeights,
}

impl Default for LossSection {
    fn default() -> Self {
        Self {
            kind: LossKind::Supervised,
            self_supervised: SelfSupervisedWeights::default(),
        }
    }
}

/// `[optim]`: Adam with a piecewise-constant learning rate.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct OptimSection {
    /// Initial learning rate (official: 1e-3).
    #[serde(default = "default_lr")]
    pub lr: f64,
    /// `[[step, lr], ...]`: from `step` on, use `lr` (official KITTI: 1e-4 after epoch 200).
    #[serde(default)]
    pub milestones: Vec<(u64, f64)>,
    /// Adam beta 1.
    #[serde(default = "default_beta1")]
    pub beta1: f32,
    /// Adam beta 2.
    #[serde(default = "default_beta2")]
    pub beta2: f32,
}

fn default_lr() -> f64 {
    1e-3
}
fn default_beta1() -> f32 {
    0.9
}
fn default_beta2() -> f32 {
    0.999
}

impl Default for OptimSection {
    fn default() -> Self {
        Self {
            lr: default_lr(),
            milestones: Vec::new(),
            beta1: default_beta1(),
            beta2: default_beta2(),
        }
    }
}

impl OptimSection {
    /// Learning rate at `step`.
    pub fn lr_at(&self, step: u64) -> f64 {
        self.milestones
            .iter()
            .filter(|(s, _)| *s <= step)
            .max_by_key(|(s, _)| *s)
            .map(|(_, lr)| *lr)
            .unwrap_or(self.lr)
    }
}

/// `[checkpoint]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CheckpointSection {
    /// Save every this many steps (and at the end, and on Ctrl-C).
    #[serde(default = "default_every")]
    pub every: u64,
    /// Keep this many latest checkpoints (plus the best on validation).
    #[serde(default = "default_keep")]
    pub keep_last: usize,
    /// Validate every this many steps (0 = only at the end).
    #[serde(default = "default_every")]
    pub validate_every: u64,
    /// At most this many validation samples.
    #[serde(default = "default_val_max")]
    pub val_max: usize,
}

fn default_every() -> u64 {
    50
}
fn default_keep() -> usize {
    3
}
fn default_val_max() -> usize {
    8
}

impl Default for CheckpointSection {
    fn default() -> Self {
        Self {
            every: default_every(),
            keep_last: default_keep(),
            validate_every: default_every(),
            val_max: default_val_max(),
        }
    }
}

impl TrainConfig {
    /// Parses a TOML config; errors name the field and its position.
    pub fn from_toml(text: &str, origin: &Path) -> Result<Self> {
        let cfg: Self =
            toml::from_str(text).map_err(|e| Error::bad_file(origin, format!("config: {e}")))?;
        cfg.validate()
            .map_err(|e| Error::bad_file(origin, e.to_string()))?;
        Ok(cfg)
    }

    /// Reads a TOML config file.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Self::from_toml(&text, path)
    }

    /// Checks values that the types cannot.
    pub fn validate(&self) -> Result<()> {
        self.model
            .config()
            .validate()
            .map_err(|e| Error::invalid("model.max_disp", e.to_string()))?;
        self.guidance.layer.validate()?;
        let [h, w] = self.data.crop;
        if h % 16 != 0 || w % 16 != 0 || h == 0 || w == 0 {
            return Err(Error::invalid(
                "data.crop",
                format!("[{h}, {w}] must be positive multiples of 16"),
            ));
        }
        let pool = self.model.spp_pools.iter().copied().max().unwrap_or(1);
        if h / 4 < pool || w / 4 < pool {
            return Err(Error::invalid(
                "data.crop",
                format!(
                    "[{h}, {w}] is too small for model.spp_pools (largest pool {pool} needs {} px)",
                    4 * pool
                ),
            ));
        }
        if self.data.batch_size == 0 || self.data.accumulation == 0 {
            return Err(Error::invalid(
                "data.batch_size",
                "batch_size and accumulation must be >= 1",
            ));
        }
        let [lo, hi] = self.guidance.sampling.hint_density;
        if !(0.0..=1.0).contains(&lo) || !(lo..=1.0).contains(&hi) {
            return Err(Error::invalid(
                "guidance.hint_density",
                format!("[{lo}, {hi}] is not a range in [0, 1]"),
            ));
        }
        let sampling = &self.guidance.sampling;
        sampling.hint_noise.check("guidance.hint_noise")?;
        sampling.hint_outliers.check("guidance.hint_outliers")?;
        // Both ends of a range are noises the training draws: each is checked as one.
        for (sigma, outliers) in sampling
            .hint_noise
            .bounds()
            .into_iter()
            .zip(sampling.hint_outliers.bounds())
        {
            crate::guidance::patterns::HintNoise { sigma, outliers }
                .validate()
                .map_err(|e| {
                    Error::invalid("guidance.hint_noise / hint_outliers", e.to_string())
                })?;
        }
        for (key, v) in [
            (
                "guidance.no_hint_fraction",
                self.guidance.sampling.no_hint_fraction,
            ),
            (
                "guidance.lidar_fraction",
                self.guidance.sampling.lidar_fraction,
            ),
            (
                "guidance.partial_fraction",
                self.guidance.sampling.partial_fraction,
            ),
            (
                "guidance.dropout_fraction",
                self.guidance.sampling.dropout_fraction,
            ),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(Error::invalid(key, format!("{v} is not in [0, 1]")));
            }
        }
        self.guidance
            .layer
            .validate()
            .map_err(|e| Error::invalid("guidance", e.to_string()))?;
        if self.optim.lr.is_nan() || self.optim.lr <= 0.0 {
            return Err(Error::invalid("optim.lr", "must be > 0"));
        }
        if self.checkpoint.every == 0 {
            return Err(Error::invalid("checkpoint.every", "must be >= 1"));
        }
        Ok(())
    }

    /// The default output folder.
    pub fn default_out(&self) -> PathBuf {
        PathBuf::from("runs").join(&self.name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::guidance::GuidanceMode;

    const BASE: &str = "name = \"x\"\nsteps = 1\n[model]\nspp_pools = [16, 8, 4, 2]\n[data]\ntrain = { kind = \"synthetic\", width = 64, height = 64, min_disp = 1.0, max_disp = 9.0, layers = 1, count = 1 }\ncrop = [64, 64]\n";

    fn parse(guidance: &str) -> Result<TrainConfig> {
        TrainConfig::from_toml(
            &format!("{BASE}[guidance]\n{guidance}\n"),
            Path::new("g.toml"),
        )
    }

    #[test]
    fn the_guidance_table_is_the_one_guidance_config_beside_the_hint_sampling() {
        let cfg = parse(
            "mode = \"fs\"\nexact_levels = true\nprior_logit = 2.5\nreject = 3.0\nhint_noise = 0.3\nhint_density = [0.01, 0.05]",
        )
        .unwrap();
        let g = &cfg.guidance;
        assert_eq!(g.layer.mode, GuidanceMode::Fs);
        // Settable in training now that the section is the library's type.
        assert!(g.layer.exact_levels);
        assert_eq!(
            (g.layer.prior_logit, g.layer.reject),
            (Some(2.5), Some(3.0))
        );
        assert_eq!((g.layer.tau, g.layer.length), (15.0, 30), "defaults");
        assert_eq!(g.sampling.hint_noise, PerSample::Fixed(0.3));
        assert_eq!(g.sampling.hint_density, [0.01, 0.05]);
        // What a run folder's config.toml holds reads back the same.
        let text = toml::to_string_pretty(&cfg).unwrap();
        assert_eq!(
            TrainConfig::from_toml(&text, Path::new("c.toml")).unwrap(),
            cfg
        );
        // No table: every default.
        let plain = TrainConfig::from_toml(BASE, Path::new("g.toml")).unwrap();
        assert_eq!(plain.guidance, GuidanceSection::default());
    }

    #[test]
    fn hint_noise_is_one_value_or_a_range_drawn_per_sample() {
        let cfg = parse("hint_noise = [0.0, 1.0]\nhint_outliers = 0\nhint_density = [0.01, 0.05]")
            .unwrap();
        let s = &cfg.guidance.sampling;
        assert_eq!(s.hint_noise, PerSample::Range([0.0, 1.0]));
        assert_eq!(
            s.hint_outliers,
            PerSample::Fixed(0.0),
            "an integer is a value"
        );
        // A run folder's config.toml keeps the range.
        let text = toml::to_string_pretty(&cfg).unwrap();
        assert_eq!(
            TrainConfig::from_toml(&text, Path::new("c.toml")).unwrap(),
            cfg
        );
        // A range draws inside itself, the same from the same seed, and spreads over it.
        let draws: Vec<f64> = (0..200)
            .map(|k| s.hint_noise.draw(&mut crate::rng::SplitMix64(k)))
            .collect();
        assert!(draws.iter().all(|v| (0.0..1.0).contains(v)));
        assert_eq!(draws[7], s.hint_noise.draw(&mut crate::rng::SplitMix64(7)));
        let (lo, hi) = draws
            .iter()
            .fold((1.0f64, 0.0f64), |(a, b), &v| (a.min(v), b.max(v)));
        assert!(lo < 0.05 && hi > 0.95, "{lo}..{hi}");
        // A value draws nothing: the generator is where it was.
        let mut rng = crate::rng::SplitMix64(3);
        assert_eq!(PerSample::Fixed(0.3).draw(&mut rng), 0.3);
        assert_eq!(rng.0, 3);
    }

    #[test]
    fn unknown_or_mistyped_guidance_keys_are_errors_that_name_them() {
        for (text, names) in [
            ("tua = 3.0", ["g.toml", "tua"]),
            ("mode = \"f^t\"", ["g.toml", "f^t"]),
            ("hint_noise = \"loud\"", ["g.toml", "loud"]),
            ("hint_noise = [0.5]", ["g.toml", "range"]),
            ("hint_noise = [0.1, 0.2, 0.3]", ["g.toml", "range"]),
            ("hint_noise = [1.0, 0.5]", ["hint_noise", "[1, 0.5]"]),
            ("hint_outliers = [0.0, 1.5]", ["hint_outliers", "1.5"]),
            ("prior_logit = -1.0", ["g.toml", "prior"]),
        ] {
            let e = parse(text).unwrap_err().to_string();
            for n in names {
                assert!(e.contains(n), "{text}: {e}");
            }
        }
    }
}
