//! PSMNet: feature extraction, concatenation volume, 3-D aggregation and regression, kept
//! as separate reachable stages so the guidance layer can act on the volume before `dres0`
//! and parity tests can check intermediates.

use std::sync::Arc;

use burn::prelude::*;
use serde::{Deserialize, Serialize};

use crate::band::DisparityBand;
use crate::error::{Error, Result};
use crate::guidance::prior::HintPrior;
use crate::guidance::VolumeHook;
use crate::net::cost_volume::concat_volume_from;
use crate::net::feature::FeatureExtraction;
use crate::net::hourglass::{Aggregation, BasicAggregation, Costs, StackedHourglass};
use crate::net::regression::{regress_band, ConfidenceMeasure, CostLevels};

/// What [`PsmNet::forward_confidence`] returns: disparity and confidence, and the disparity
/// without the hint prior when asked for (`[B, H, W]` row-major each).
pub type ConfidentForward = (Vec<f32>, Vec<f32>, Option<Vec<f32>>);

/// Which PSMNet aggregation network to build.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Variant {
    /// Stacked hourglass with three cumulative heads (the official KITTI weights).
    #[default]
    Stacked,
    /// Plain residual 3-D blocks, one head.
    Basic,
}

impl Variant {
    /// The name used in configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Stacked => "stacked",
            Self::Basic => "basic",
        }
    }
}

impl std::str::FromStr for Variant {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "stacked" | "stackhourglass" => Ok(Self::Stacked),
            "basic" => Ok(Self::Basic),
            other => Err(Error::invalid(
                "variant",
                format!("'{other}' (expected 'stacked' or 'basic')"),
            )),
        }
    }
}

/// Configuration of [`PsmNet`].
#[derive(Config, Debug)]
pub struct PsmNetConfig {
    /// Aggregation variant.
    #[config(default = "Variant::Stacked")]
    pub variant: Variant,
    /// Largest disparity + 1 the network can output (levels 0..max_disp-1); multiple of 4.
    #[config(default = 192)]
    pub max_disp: usize,
    /// Convention of every bilinear/trilinear upsampling. The 2018 weights (KITTI 2015,
    /// torch 0.4) expect `true` (official README, notice 1); weights trained with torch >= 1.x
    /// expect `false`.
    #[config(default = true)]
    pub align_corners: bool,
    /// SPP average-pool sizes of branch1..branch4 (official `[64, 32, 16, 8]`); smaller values
    /// let tests run on small images.
    #[config(default = "[64, 32, 16, 8]")]
    pub spp_pools: [usize; 4],
}

impl PsmNetConfig {
    /// Checks the configuration: `max_disp` a positive multiple of 4, pools positive.
    pub fn validate(&self) -> Result<()> {
        if self.max_disp == 0 || !self.max_disp.is_multiple_of(4) {
            return Err(Error::invalid(
                "max_disp",
                format!("{} is not a positive multiple of 4", self.max_disp),
            ));
        }
        if self.spp_pools.contains(&0) {
            return Err(Error::invalid("spp_pools", "pool sizes must be > 0"));
        }
        Ok(())
    }

    /// Builds a freshly initialised network (PSMNet's init) on `device`.
    pub fn init(&self, device: &Device) -> Result<PsmNet> {
        self.validate()?;
        let aggregation = match self.variant {
            Variant::Stacked => Aggregation::Stacked(StackedHourglass::new(device)),
            Variant::Basic => Aggregation::Basic(BasicAggregation::new(device)),
        };
        Ok(PsmNet {
            feature_extraction: FeatureExtraction::new(self.spp_pools, self.align_corners, device),
            aggregation,
            max_disp: self.max_disp,
            align_corners: self.align_corners,
            spp_pools: self.spp_pools,
        })
    }
}

/// PSMNet (Chang & Chen, CVPR 2018), structured like the official module so that weight
/// paths are the official names (see [`crate::net::weights`]).
#[derive(Module, Debug)]
pub struct PsmNet {
    /// Shared 2-D feature extractor.
    pub feature_extraction: FeatureExtraction,
    /// 3-D aggregation (stacked hourglass or basic).
    pub aggregation: Aggregation,
    /// Number of full-resolution disparity levels.
    pub max_disp: usize,
    /// Upsampling convention.
    pub align_corners: bool,
    /// SPP pool sizes (needed to check input sizes).
    pub spp_pools: [usize; 4],
}

impl PsmNet {
    /// Which aggregation network this is.
    pub fn variant(&self) -> Variant {
        match self.aggregation {
            Aggregation::Stacked(_) => Variant::Stacked,
            Aggregation::Basic(_) => Variant::Basic,
        }
    }

    /// Number of quarter-resolution levels in the volume (`max_disp / 4`).
    pub fn levels(&self) -> usize {
        self.max_disp / 4
    }

    /// Every disparity level of this network (the official search).
    pub fn full_band(&self) -> DisparityBand {
        DisparityBand::full(self.max_disp)
    }

    /// Checks that an input of `h x w` pixels can go through the network: both multiples of
    /// 16 (two stride-2 steps below 1/4 and back) and the 1/4 map at least as large as the
    /// biggest SPP pool. [`crate::StereoModel`] pads images to satisfy the first rule.
    pub fn check_input_size(&self, h: usize, w: usize) -> Result<()> {
        if !h.is_multiple_of(16) || !w.is_multiple_of(16) {
            return Err(Error::invalid(
                "input size",
                format!("{w}x{h} is not a multiple of 16 (pad the images first)"),
            ));
        }
        let pool = self.spp_pools.iter().copied().max().unwrap_or(1);
        if h / 4 < pool || w / 4 < pool {
            return Err(Error::invalid(
                "input size",
                format!(
                    "{w}x{h} is too small: the network needs at least {}x{} pixels \
                     (its largest SPP pool is {pool} at 1/4 resolution)",
                    4 * pool,
                    4 * pool
                ),
            ));
        }
        Ok(())
    }

    /// Stage 1: features of both images, `[B, 32, H/4, W/4]` each.
    ///
    /// Decision: at inference on the CPU backend both images go through the extractor as one
    /// batch of `2B` (each item is computed on its own, so the features are the same bits):
    /// each layer's Winograd kernel transform is made once instead of twice, and the small
    /// layers have twice the work to share between the threads. In training the official
    /// code's two calls stay, since there BatchNorm normalises over the batch.
    pub fn features(&self, left: Tensor<4>, right: Tensor<4>) -> (Tensor<4>, Tensor<4>) {
        let b = left.dims()[0];
        if crate::kernels::conv3d::fuses_inference(&left.device()) && left.dims() == right.dims() {
            let both = self
                .feature_extraction
                .forward(Tensor::cat(vec![left, right], 0));
            let [_, c, h, w] = both.dims();
            return (
                both.clone().slice([0..b, 0..c, 0..h, 0..w]),
                both.slice([b..2 * b, 0..c, 0..h, 0..w]),
            );
        }
        (
            self.feature_extraction.forward(left),
            self.feature_extraction.forward(right),
        )
    }

    /// Stage 2: the concatenation volume `[B, 64, D/4, H/4, W/4]`.
    pub fn cost_volume(&self, left_feat: Tensor<4>, right_feat: Tensor<4>) -> Tensor<5> {
        self.cost_volume_band(left_feat, right_feat, self.full_band())
    }

    /// Stage 2 over a disparity band: `[B, 64, band.levels, H/4, W/4]`.
    pub fn cost_volume_band(
        &self,
        left_feat: Tensor<4>,
        right_feat: Tensor<4>,
        band: DisparityBand,
    ) -> Tensor<5> {
        concat_volume_from(left_feat, right_feat, band.first, band.levels)
    }

    /// Stage 3: aggregation, costs before upsampling (three heads only when `all_heads` and
    /// the variant is stacked).
    pub fn aggregate(&self, volume: Tensor<5>, all_heads: bool) -> Costs {
        self.aggregation.forward(volume, all_heads)
    }

    /// Stage 4: each cost to a full-resolution disparity `[B, H, W]`.
    pub fn regress(&self, costs: Costs, h: usize, w: usize) -> Vec<Tensor<3>> {
        self.regress_band(costs, [h, w], self.full_band(), None)
    }

    /// Stage 4 over a disparity band (absolute disparities out), with the hint prior
    /// (guidance before the soft-argmin, see [`crate::guidance::prior`]) on every head.
    pub fn regress_band(
        &self,
        costs: Costs,
        [h, w]: [usize; 2],
        band: DisparityBand,
        prior: Option<Arc<HintPrior>>,
    ) -> Vec<Tensor<3>> {
        costs
            .into_iter()
            .map(|c| regress_band(c, [h, w], band, self.align_corners, prior.clone()))
            .collect()
    }

    /// The whole network with a hook on the volume right before `dres0` (where guidance acts):
    /// returns one disparity per head (`all_heads`) or the final one.
    pub fn forward_with(
        &self,
        left: Tensor<4>,
        right: Tensor<4>,
        all_heads: bool,
        volume_hook: impl FnOnce(Tensor<5>) -> Tensor<5>,
    ) -> Vec<Tensor<3>> {
        let hook = VolumeHook::Map(Box::new(volume_hook));
        self.forward_guided(left, right, all_heads, hook, None, self.full_band())
    }

    /// [`PsmNet::forward_with`] with guidance at its second place too, the hint prior on the
    /// matching cost before each head's soft-argmin (`prior` covers the padded input), over
    /// the disparity levels of `band` ([`crate::band`]; every level:
    /// [`PsmNet::full_band`]): the volume hook gets the band's volume, the prior acts on the
    /// band's levels, the disparities are absolute.
    pub fn forward_guided(
        &self,
        left: Tensor<4>,
        right: Tensor<4>,
        all_heads: bool,
        volume_hook: VolumeHook<'_>,
        prior: Option<Arc<HintPrior>>,
        band: DisparityBand,
    ) -> Vec<Tensor<3>> {
        let [_, _, h, w] = left.dims();
        let (fl, fr) = self.features(left, right);
        let costs = self.aggregate_features(fl, fr, volume_hook, band, all_heads);
        self.regress_band(costs, [h, w], band, prior)
    }

    /// Stages 2 and 3 from the features: the volume over `band`, the hook, the aggregation.
    /// Decision: without a hook, at inference on the CPU backend, the volume is never built
    /// ([`crate::net::cost_volume::first_conv_of_volume`]: `dres0`'s first convolution from
    /// the features, where it applies).
    fn aggregate_features(
        &self,
        fl: Tensor<4>,
        fr: Tensor<4>,
        volume_hook: VolumeHook<'_>,
        band: DisparityBand,
        all_heads: bool,
    ) -> Costs {
        if let VolumeHook::None = volume_hook {
            if let Some(first) = self
                .aggregation
                .first()
                .forward_relu_of_volume(&fl, &fr, band)
            {
                return self.aggregation.forward_from(first, all_heads);
            }
        }
        let volume = volume_hook.apply(self.cost_volume_band(fl, fr, band));
        self.aggregate(volume, all_heads)
    }

    /// [`PsmNet::forward_guided`] (final head only) that also returns the confidence of each
    /// pixel by `measure` ([`crate::net::regression::regress_confidence`]). The final cost is read back to the
    /// host and regressed there, on any backend; on burn-flex the disparity is bit-identical
    /// to [`PsmNet::forward_guided`]'s. Returns `(disparity, confidence)`, `[B, H, W]`
    /// row-major each. With `plain`, also the disparity without the prior from the same cost
    /// (one regression more, no forward more): what the network alone says, for the residual
    /// propagation ([`crate::guidance::residual`]).
    #[allow(clippy::too_many_arguments)]
    pub fn forward_confidence(
        &self,
        left: Tensor<4>,
        right: Tensor<4>,
        volume_hook: VolumeHook<'_>,
        prior: Option<Arc<HintPrior>>,
        measure: ConfidenceMeasure,
        band: DisparityBand,
        plain: bool,
    ) -> Result<ConfidentForward> {
        self.forward_confidence_with(left, right, volume_hook, |_| prior, measure, band, plain)
    }

    /// [`PsmNet::forward_confidence`] with the prior made after the forward, from the
    /// network's own cost: `prior` reads the full-resolution levels of any pixel of the padded
    /// grid ([`CostLevels`]) before the regression (the temperature chosen per image,
    /// `guidance::temperature`).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn forward_confidence_with(
        &self,
        left: Tensor<4>,
        right: Tensor<4>,
        volume_hook: VolumeHook<'_>,
        prior: impl FnOnce(&CostLevels<'_>) -> Option<Arc<HintPrior>>,
        measure: ConfidenceMeasure,
        band: DisparityBand,
        plain: bool,
    ) -> Result<ConfidentForward> {
        let [_, _, h, w] = left.dims();
        let (fl, fr) = self.features(left, right);
        let cost = self
            .aggregate_features(fl, fr, volume_hook, band, false)
            .pop()
            .expect("the final head");
        let dims = cost.dims();
        let values = cost
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .map_err(|e| Error::invalid("cost volume", format!("{e:?}")))?;
        let prior = prior(&CostLevels::new(
            &values,
            dims,
            [h, w],
            band,
            self.align_corners,
        ));
        let plain = plain.then(|| {
            super::regression::regress_band_values(&values, dims, [h, w], band, self.align_corners)
        });
        let (disp, conf) = super::regression::regress_confidence(
            &values,
            dims,
            [h, w],
            band,
            self.align_corners,
            prior.as_deref(),
            measure,
        );
        Ok((disp, conf, plain))
    }

    /// Evaluation forward: normalised, padded images `[B, 3, H, W]` -> disparity `[B, H, W]`.
    pub fn forward(&self, left: Tensor<4>, right: Tensor<4>) -> Tensor<3> {
        self.forward_guided(left, right, false, VolumeHook::None, None, self.full_band())
            .pop()
            .expect("one head")
    }

    /// Training forward: `[pred1, pred2, pred3]` for the stacked hourglass, `[pred]` for basic.
    pub fn forward_train(&self, left: Tensor<4>, right: Tensor<4>) -> Vec<Tensor<3>> {
        self.forward_guided(left, right, true, VolumeHook::None, None, self.full_band())
    }
}

/// Replaces every convolution weight (rank >= 4) by a seeded draw of PSMNet's
/// initialisation N(0, sqrt(2 / (kernel volume * out channels))), so that a randomly
/// initialised network is reproducible from a seed (burn's own initialisers draw from a
/// global generator that other threads may use at the same time).
struct SeededInit {
    rng: crate::rng::SplitMix64,
}

impl burn::module::ModuleMapper for SeededInit {
    fn map_float<const D: usize>(
        &mut self,
        param: burn::module::Param<Tensor<D>>,
    ) -> burn::module::Param<Tensor<D>> {
        if D < 4 {
            return param;
        }
        let rng = &mut self.rng;
        param.map(|t| {
            let dims = t.dims();
            let n: usize = dims.iter().product();
            let fan: usize = dims[2..].iter().product::<usize>() * dims[0];
            let std = (2.0 / fan as f64).sqrt();
            let mut v = Vec::with_capacity(n);
            while v.len() < n {
                // Box-Muller on two uniforms in (0, 1].
                let u1 = ((rng.next_u64() >> 11) as f64 + 1.0) / (1u64 << 53) as f64;
                let u2 = (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
                let r = (-2.0 * u1.ln()).sqrt();
                let a = std::f64::consts::TAU * u2;
                v.push((std * r * a.cos()) as f32);
                v.push((std * r * a.sin()) as f32);
            }
            v.truncate(n);
            let device = t.device();
            let fresh = Tensor::<D>::from_data(TensorData::new(v, dims), &device);
            if t.is_require_grad() {
                fresh.require_grad()
            } else {
                fresh
            }
        })
    }
}

impl PsmNet {
    /// The same network with every convolution weight redrawn from `seed` (PSMNet's init).
    pub fn reinit_seeded(self, seed: u64) -> Self {
        self.map(&mut SeededInit {
            rng: crate::rng::SplitMix64(seed),
        })
    }

    /// The same network with every BatchNorm normalising by its running statistics, also
    /// during training, while its affine `gamma`/`beta` stay trainable. Fine-tuning with batch 1
    /// on crops otherwise normalises by one crop's statistics and drags the running statistics
    /// towards it, which costs the pre-trained network its accuracy (SPEC §3's PyTorch run froze
    /// BN the same way).
    pub fn freeze_batch_norm(self) -> Self {
        self.map(&mut FreezeBatchNorm)
    }
}

/// Disables every module-owned training flag (in PSMNet: only BatchNorm's) and nothing else.
struct FreezeBatchNorm;

impl burn::module::ModuleMapper for FreezeBatchNorm {
    fn map_flag(
        &mut self,
        flag: burn::module::Param<burn::module::Flag>,
    ) -> burn::module::Param<burn::module::Flag> {
        flag.with_value(false)
    }
}

/// PSMNet with its guidance layer: what a training checkpoint (`model.bpk`) holds.
#[derive(Module, Debug)]
pub struct GuidedPsmNet {
    /// The network.
    pub net: PsmNet,
    /// The enhancement layer (its parameters may be learnable).
    pub guidance: crate::guidance::GuidanceLayer,
}
