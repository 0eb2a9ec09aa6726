//! The enhancement layer (paper 3.2 and 3.4, SPEC §2.1 "Units in the 1/4 volume"): a weight
//! volume `[B, 1, D/4, H/4, W/4]` built from the 1/4 guidance fields multiplies every
//! feature channel of the concatenation volume right before `dres0`.
//!
//! With `G(d) = exp(-(d - d_i/4)² / (2 (w/4)²))` at quarter level `d = 0 .. D/4 - 1`:
//! - `gsm` (Poggi et al.): `k · G` with `w = c`;
//! - `expand`: `h · G` on the whole expanded region;
//! - `f`: `(1 - α) · h · G + α`, `α = min(1, dist / v)`;
//! - `fs`: `b + h · exp(-((d - d_i/4)² / (2 (w/4)²) + (dist/4)² / (2 (v/4)²)))`.
//!
//! Cells without guidance get 1 at every level. Disparities and widths are divided by 4
//! (the volume is at 1/4 resolution) and so are distances and `v`, so that `α` and the
//! `f^s` distance term equal their full-resolution values; `h`, `k` and `b` are not scaled.
//! The layer is differentiable in the volume and in its parameters, which may be learnable.

use burn::module::Param;
use burn::prelude::*;

use super::config::{GuidanceConfig, GuidanceMode};
use super::fields::QuarterFields;
use crate::band::DisparityBand;
use crate::error::{Error, Result};

impl GuidanceConfig {
    /// Builds the layer on `device`.
    pub fn init(&self, device: &Device) -> Result<GuidanceLayer> {
        self.validate()?;
        let p = self.resolved();
        // Only the parameters the mode uses are trained (the others would get no gradient).
        let used: &[&str] = match self.mode {
            GuidanceMode::None => &[],
            GuidanceMode::Gsm => &["k", "c"],
            GuidanceMode::Expand => &["h", "w"],
            GuidanceMode::F => &["h", "w", "v"],
            GuidanceMode::Fs => &["h", "w", "v", "b"],
        };
        let param = |name: &str, v: f64| {
            Param::from_tensor(Tensor::<1>::from_floats([v as f32], device))
                .set_require_grad(self.learnable && used.contains(&name))
        };
        Ok(GuidanceLayer {
            k: param("k", p.k),
            c: param("c", p.c),
            h: param("h", p.h),
            w: param("w", p.w),
            v: param("v", p.v),
            b: param("b", p.b),
            mode: self.mode,
            exact_levels: self.exact_levels,
        })
    }
}

/// The enhancement layer. Parameters are in full-resolution units.
#[derive(Module, Debug)]
pub struct GuidanceLayer {
    /// GSM height.
    pub k: Param<Tensor<1>>,
    /// GSM width (px).
    pub c: Param<Tensor<1>>,
    /// Gaussian height.
    pub h: Param<Tensor<1>>,
    /// Gaussian width (px).
    pub w: Param<Tensor<1>>,
    /// Distance sensitivity (px).
    pub v: Param<Tensor<1>>,
    /// f^s floor.
    pub b: Param<Tensor<1>>,
    /// The enhancement (a constant of the layer, not a parameter: not in its record).
    #[module(skip)]
    pub mode: GuidanceMode,
    /// Exact level mapping (see [`GuidanceConfig::exact_levels`]).
    pub exact_levels: bool,
}

fn scalar5(p: &Param<Tensor<1>>) -> Tensor<5> {
    p.val().reshape([1, 1, 1, 1, 1])
}

/// Smallest value training may leave a width or distance scale at (px): the layer divides
/// by them, and [`GuidanceConfig::validate`] rejects 0.
pub const MIN_SCALE: f32 = 1e-2;

impl GuidanceLayer {
    /// The layer with every parameter projected into its valid range: widths `c`, `w` and the
    /// distance scale `v` at least [`MIN_SCALE`], heights `k`, `h` and the floor `b` at
    /// least 0. Training applies it after every optimiser step (projected gradient descent),
    /// so that Adam cannot drive a parameter to a value an exported checkpoint would then
    /// fail to validate. Values already in range are unchanged; gradients stay enabled.
    pub fn constrained(self) -> Self {
        let clamp = |p: Param<Tensor<1>>, lo: f32| {
            p.map(|t| {
                let grad = t.is_require_grad();
                let t = t.clamp_min(lo).detach();
                if grad {
                    t.require_grad()
                } else {
                    t
                }
            })
        };
        Self {
            k: clamp(self.k, 0.0),
            c: clamp(self.c, MIN_SCALE),
            h: clamp(self.h, 0.0),
            w: clamp(self.w, MIN_SCALE),
            v: clamp(self.v, MIN_SCALE),
            b: clamp(self.b, 0.0),
            mode: self.mode,
            exact_levels: self.exact_levels,
        }
    }

    /// The mode of this layer.
    pub fn mode(&self) -> GuidanceMode {
        self.mode
    }

    /// `base` with every parameter set to this layer's current value (trained or fixed) and
    /// `learnable` off: what a guided checkpoint records for inference.
    pub fn trained_config(&self, base: &GuidanceConfig) -> GuidanceConfig {
        let get = |p: &Param<Tensor<1>>| Some(p.val().into_scalar::<f32>() as f64);
        base.clone()
            .with_mode(self.mode())
            .with_k(get(&self.k))
            .with_c(get(&self.c))
            .with_h(get(&self.h))
            .with_w(get(&self.w))
            .with_v(get(&self.v))
            .with_b(get(&self.b))
            .with_learnable(false)
    }

    /// The cost-volume hook of a guided forward (of [`crate::net::PsmNet::forward_guided`]):
    /// the volume times the weight volume of `fields` over `band` ([`GuidanceLayer::weights`]),
    /// or [`VolumeHook::None`] without guided cells.
    pub fn volume_hook(
        &self,
        fields: &[QuarterFields],
        band: DisparityBand,
        device: &Device,
    ) -> VolumeHook<'static> {
        self.weights(fields, band, device)
            .map_or(VolumeHook::None, VolumeHook::Weights)
    }

    /// The weight volume `[B, 1, band.levels, H4, W4]` for a batch of 1/4 fields over the
    /// quarter levels of `band` (the whole volume: [`crate::net::PsmNet::full_band`]); the
    /// level mapping is the full volume's (`max_disp = 4 * band.total`), so a band's weights
    /// are the full volume's weights at its levels. `None` when no cell is guided (or the mode
    /// is `none`): the volume is then left untouched.
    pub fn weights(
        &self,
        fields: &[QuarterFields],
        band: DisparityBand,
        device: &Device,
    ) -> Option<Tensor<5>> {
        let mode = self.mode();
        if mode == GuidanceMode::None || fields.iter().all(|f| f.guided_cells() == 0) {
            return None;
        }
        let (h4, w4) = (fields[0].height, fields[0].width);
        let b = fields.len();
        let stack = |get: &dyn Fn(&QuarterFields) -> Vec<f32>| {
            let data: Vec<f32> = fields.iter().flat_map(get).collect();
            Tensor::<5>::from_data(TensorData::new(data, [b, 1, 1, h4, w4]), device)
        };
        let (total, levels) = (band.total, band.levels);
        let max_disp = 4 * total;
        // Full-resolution disparity -> quarter level (SPEC §2.1 "Level mapping").
        let s = if self.exact_levels && total > 1 {
            (total - 1) as f32 / (max_disp - 1) as f32
        } else {
            0.25
        };
        let d_hint = stack(&|f| f.disp.iter().map(|d| d * s).collect());
        let region = stack(&|f| f.region.iter().map(|&r| r as u8 as f32).collect());
        let level =
            Tensor::<1, Int>::arange(band.first as i64..(band.first + levels) as i64, device)
                .float()
                .reshape([1, 1, levels, 1, 1]);
        let sq = (level - d_hint).powf_scalar(2.0); // [B, 1, L, H4, W4]
        let gauss = |width: &Param<Tensor<1>>| {
            let wq = scalar5(width).mul_scalar(s);
            (sq.clone().neg() / (wq.clone() * wq).mul_scalar(2.0)).exp()
        };
        let f = match mode {
            GuidanceMode::None => unreachable!(),
            GuidanceMode::Gsm => scalar5(&self.k) * gauss(&self.c),
            GuidanceMode::Expand => scalar5(&self.h) * gauss(&self.w),
            GuidanceMode::F => {
                let dist = stack(&|f| f.dist.clone());
                let alpha = (dist / scalar5(&self.v)).clamp_max(1.0);
                (alpha.clone().neg().add_scalar(1.0)) * scalar5(&self.h) * gauss(&self.w) + alpha
            }
            GuidanceMode::Fs => {
                let dist_q = stack(&|f| f.dist.iter().map(|d| d * 0.25).collect());
                let vq = scalar5(&self.v).mul_scalar(0.25);
                let wq = scalar5(&self.w).mul_scalar(s);
                let expo = sq.clone() / (wq.clone() * wq).mul_scalar(2.0)
                    + dist_q.powf_scalar(2.0) / (vq.clone() * vq).mul_scalar(2.0);
                scalar5(&self.b) + scalar5(&self.h) * expo.neg().exp()
            }
        };
        // Guided cells take f, the others 1.
        Some(f * region.clone() + region.neg().add_scalar(1.0))
    }

    /// Multiplies the concatenation volume `[B, C, levels, H4, W4]` by the weight volume.
    /// Without guided cells the volume is returned unchanged (bit-equal).
    pub fn forward(&self, volume: Tensor<5>, fields: &[QuarterFields]) -> Result<Tensor<5>> {
        let [b, _, levels, h4, w4] = volume.dims();
        if fields.len() != b {
            return Err(Error::invalid(
                "guidance",
                format!("{} field sets for a batch of {b}", fields.len()),
            ));
        }
        for f in fields {
            if (f.height, f.width) != (h4, w4) {
                return Err(Error::invalid(
                    "guidance",
                    format!(
                        "1/4 fields are {}x{} but the volume is {w4}x{h4}",
                        f.width, f.height
                    ),
                ));
            }
        }
        let band = DisparityBand::full(4 * levels);
        Ok(self
            .volume_hook(fields, band, &volume.device())
            .apply(volume))
    }
}

/// What guidance does to the concatenation volume right before `dres0` (SPEC §2: GSM, `f`,
/// `f^s` multiply it by a weight volume; the hint prior acts later, on the costs). One per
/// forward, so the size of the tensor variant does not matter.
#[allow(clippy::large_enum_variant)]
pub enum VolumeHook<'a> {
    /// Nothing: at inference on the CPU backend the volume is then not built at all
    /// (`crate::net::cost_volume::first_conv_of_volume`): what
    /// [`GuidanceLayer::volume_hook`] gives without guided cells.
    None,
    /// Multiplied by a weight volume `[B, 1, levels, H/4, W/4]` (broadcast over channels).
    Weights(Tensor<5>),
    /// Any map of the volume (tests, experiments).
    Map(Box<dyn FnOnce(Tensor<5>) -> Tensor<5> + 'a>),
}

impl VolumeHook<'_> {
    /// The hook applied to `volume`.
    pub fn apply(self, volume: Tensor<5>) -> Tensor<5> {
        match self {
            Self::None => volume,
            Self::Weights(w) => volume * w,
            Self::Map(f) => f(volume),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constrained_parameters_come_back_into_range_and_stay_trainable() {
        let device = Device::flex().autodiff();
        let cfg = GuidanceConfig::new()
            .with_mode(GuidanceMode::Fs)
            .with_h(Some(10.0))
            .with_w(Some(10.0))
            .with_v(Some(15.0))
            .with_b(Some(1.0))
            .with_learnable(true);
        let mut layer = cfg.init(&device).unwrap();
        // What an Adam step can do: a width and a distance scale below 0, a negative floor.
        let set =
            |v: f32| Param::from_tensor(Tensor::<1>::from_floats([v], &device).require_grad());
        layer.w = set(-0.3);
        layer.v = set(0.0);
        layer.b = set(-2.0);
        assert!(
            layer.trained_config(&cfg).validate().is_err(),
            "out of range before"
        );
        let layer = layer.constrained();
        let get = |p: &Param<Tensor<1>>| p.val().into_scalar::<f32>();
        assert_eq!(get(&layer.w), MIN_SCALE);
        assert_eq!(get(&layer.v), MIN_SCALE);
        assert_eq!(get(&layer.b), 0.0);
        // In-range values are untouched.
        assert_eq!(get(&layer.h), 10.0);
        assert!(layer.w.val().is_require_grad() && layer.h.val().is_require_grad());
        layer.trained_config(&cfg).validate().unwrap();
    }
}
