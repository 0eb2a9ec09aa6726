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
use serde::{Deserialize, Serialize};

use super::consistency::reject_inconsistent;
use super::fields::{Downsample, QuarterFields};
use super::hints::SparseHints;
use super::prior::PriorParams;
use crate::error::{Error, Result};
use crate::image_io::RgbImage;

/// Which enhancement to apply.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum GuidanceMode {
    /// No guidance: the layer is the identity.
    #[default]
    None,
    /// Guided Stereo Matching (Poggi et al. 2019): Gaussian at hint pixels only.
    Gsm,
    /// Sparsity expansion with the plain Gaussian `g` on every region pixel.
    Expand,
    /// Expansion with the distance-weighted `f`.
    F,
    /// Expansion with the shifted distance-weighted `f^s` (the paper's best).
    Fs,
}

impl GuidanceMode {
    /// The name used on the command line and in configs.
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Gsm => "gsm",
            Self::Expand => "expand",
            Self::F => "f",
            Self::Fs => "fs",
        }
    }

    /// Whether the mode grows regions (all but `none` and `gsm`).
    pub fn expands(self) -> bool {
        matches!(self, Self::Expand | Self::F | Self::Fs)
    }
}

impl std::str::FromStr for GuidanceMode {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "none" | "baseline" => Ok(Self::None),
            "gsm" => Ok(Self::Gsm),
            "expand" | "expansion" => Ok(Self::Expand),
            "f" => Ok(Self::F),
            "fs" | "f^s" => Ok(Self::Fs),
            o => Err(Error::invalid(
                "guidance mode",
                format!("'{o}' (expected none, gsm, expand, f or fs)"),
            )),
        }
    }
}

/// The consistency check's default radius: three mean hint spacings, 10 to 60 px.
pub(crate) fn adaptive_radius(hints: &SparseHints) -> usize {
    let n = hints.count().max(1) as f64;
    let spacing = ((hints.width * hints.height) as f64 / n).sqrt();
    (3.0 * spacing).round().clamp(10.0, 60.0) as usize
}

/// Configuration of the guidance: mode, parameters (full-resolution units) and expansion
/// settings. Unset parameters take the paper's inference-time values for the mode
/// ([`GuidanceConfig::resolved`]).
#[derive(Config, Debug)]
pub struct GuidanceConfig {
    /// The enhancement.
    #[config(default = "GuidanceMode::None")]
    pub mode: GuidanceMode,
    /// GSM peak height (default 10).
    pub k: Option<f64>,
    /// GSM width in px (default 1).
    pub c: Option<f64>,
    /// Gaussian height of expand / f / f^s (default 20).
    pub h: Option<f64>,
    /// Gaussian width in px of expand / f / f^s (default 1).
    pub w: Option<f64>,
    /// Distance sensitivity in px (f: 30, f^s: 1).
    pub v: Option<f64>,
    /// f^s floor (default 0.1).
    pub b: Option<f64>,
    /// Colour threshold of the cross-based regions on 0..255 (paper: 15 at inference).
    #[config(default = 15.0)]
    pub tau: f64,
    /// Arm length limit `L` in px, anchor excluded (paper: 30).
    #[config(default = 30)]
    pub length: usize,
    /// Passage to the 1/4 grid (default: nearest for gsm, closest for the expanding modes).
    pub downsample: Option<Downsample>,
    /// Whether the mode's parameters (gsm: k, c; expand: h, w; f: h, w, v; fs: h, w, v, b)
    /// are trained. All six are saved in checkpoints either way.
    #[config(default = false)]
    pub learnable: bool,
    /// Quarter level of a full-resolution disparity: `false` (default, as Poggi's code and
    /// the parity fixture) uses `d / 4`; `true` uses the exact level `d (D/4 - 1) / (D - 1)`
    /// of the align_corners trilinear upsampling (SPEC §2.1 "Level mapping").
    #[config(default = false)]
    pub exact_levels: bool,
    /// Log-odds `λ` of the hint prior before the soft-argmin (guidance at a second place,
    /// see [`crate::guidance::prior`]); unset or 0: no prior.
    pub prior_logit: Option<f64>,
    /// Width `σ` in px of the prior's Gaussian (default 1).
    pub prior_width: Option<f64>,
    /// Distance scale `v` in px of the prior's log-odds (default 30, the arm length).
    pub prior_dist: Option<f64>,
    /// Temperature `T` of the network's distribution where the prior acts (default 1).
    pub prior_temp: Option<f64>,
    /// Log-odds of the prior's wide layer: a second expansion with a larger colour
    /// threshold and arms that reaches pixels the first misses, with a weaker prior; unset
    /// or 0: no wide layer.
    pub prior_wide_logit: Option<f64>,
    /// Colour threshold of the wide layer (default 40).
    pub prior_wide_tau: Option<f64>,
    /// Arm length of the wide layer in px (default 60).
    pub prior_wide_length: Option<usize>,
    /// Hint-consistency check before expansion ([`crate::guidance::consistency`]): a hint
    /// further than this many px from the median of its same-colour neighbours is dropped;
    /// unset or 0: every hint is used.
    pub reject: Option<f64>,
    /// Neighbourhood radius in px of the consistency check (default: three mean hint
    /// spacings, 10 to 60 px).
    pub reject_radius: Option<usize>,
}

/// Resolved parameters (every value set).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct GuidanceParams {
    /// GSM height.
    pub k: f64,
    /// GSM width.
    pub c: f64,
    /// Gaussian height.
    pub h: f64,
    /// Gaussian width.
    pub w: f64,
    /// Distance sensitivity.
    pub v: f64,
    /// f^s floor.
    pub b: f64,
}

impl GuidanceConfig {
    /// The parameters with the paper's inference-only defaults filled in (SPEC §2): GSM
    /// k = 10, c = 1; expand h = 20, w = 1; f w = 1, h = 20, v = 30; f^s w = 1, h = 20,
    /// v = 1, b = 0.1.
    pub fn resolved(&self) -> GuidanceParams {
        let v_default = if self.mode == GuidanceMode::F {
            30.0
        } else {
            1.0
        };
        GuidanceParams {
            k: self.k.unwrap_or(10.0),
            c: self.c.unwrap_or(1.0),
            h: self.h.unwrap_or(20.0),
            w: self.w.unwrap_or(1.0),
            v: self.v.unwrap_or(v_default),
            b: self.b.unwrap_or(0.1),
        }
    }

    /// The hint prior's parameters with their defaults filled in (log-odds 0 = off, width
    /// 1 px, distance scale 30 px, temperature 1).
    pub fn prior_params(&self) -> PriorParams {
        PriorParams {
            logit: self.prior_logit.unwrap_or(0.0),
            width: self.prior_width.unwrap_or(1.0),
            dist: self.prior_dist.unwrap_or(30.0),
            temp: self.prior_temp.unwrap_or(1.0),
        }
    }

    /// The hints that pass the consistency check (all of them when it is off). The radius is `reject_radius`, or by default three times the mean hint
    /// spacing (`sqrt(W H / n)`), between 10 and 60 px, so that sparse hints still have
    /// neighbours to be judged by.
    pub fn consistent_hints<'a>(
        &self,
        left: &RgbImage,
        hints: &'a SparseHints,
    ) -> Result<std::borrow::Cow<'a, SparseHints>> {
        match self.reject {
            Some(t) if t > 0.0 => {
                let radius = self.reject_radius.unwrap_or_else(|| adaptive_radius(hints));
                let (kept, _) =
                    reject_inconsistent(left, hints, t as f32, radius, self.tau as f32)?;
                Ok(std::borrow::Cow::Owned(kept))
            }
            _ => Ok(std::borrow::Cow::Borrowed(hints)),
        }
    }

    /// The downsampling in effect.
    pub fn downsample_mode(&self) -> Downsample {
        self.downsample.unwrap_or(if self.mode.expands() {
            Downsample::Closest
        } else {
            Downsample::Nearest
        })
    }

    /// Checks the parameters (widths and v > 0, everything finite).
    pub fn validate(&self) -> Result<()> {
        let p = self.resolved();
        for (name, val, positive) in [
            ("k", p.k, false),
            ("c", p.c, true),
            ("h", p.h, false),
            ("w", p.w, true),
            ("v", p.v, true),
            ("b", p.b, false),
        ] {
            if !val.is_finite() || (positive && val <= 0.0) {
                return Err(Error::invalid(
                    format!("guidance parameter {name}"),
                    format!(
                        "{val} (must be finite{})",
                        if positive { " and > 0" } else { "" }
                    ),
                ));
            }
        }
        if !self.tau.is_finite() {
            return Err(Error::invalid("tau", "must be finite"));
        }
        for (name, v) in [
            ("prior_wide_logit", self.prior_wide_logit),
            ("prior_wide_tau", self.prior_wide_tau),
            ("reject", self.reject),
        ] {
            if let Some(v) = v {
                if !v.is_finite() || v < 0.0 {
                    return Err(Error::invalid(
                        format!("guidance parameter {name}"),
                        format!("{v} (must be finite and >= 0)"),
                    ));
                }
            }
        }
        self.prior_params().validate()
    }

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
            mode: self.mode.name().to_string(),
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
    /// Mode name (see [`GuidanceMode`]).
    pub mode: String,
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
        self.mode.parse().unwrap_or_default()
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

    /// The weight volume `[B, 1, levels, H4, W4]` for a batch of 1/4 fields;
    /// `max_disp` = `4 * levels` full-resolution levels. `None` when no cell is guided
    /// (or the mode is `none`): the volume is then left untouched.
    pub fn weights(
        &self,
        fields: &[QuarterFields],
        levels: usize,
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
        let max_disp = 4 * levels;
        // Full-resolution disparity -> quarter level (SPEC §2.1 "Level mapping").
        let s = if self.exact_levels && levels > 1 {
            (levels - 1) as f32 / (max_disp - 1) as f32
        } else {
            0.25
        };
        let d_hint = stack(&|f| f.disp.iter().map(|d| d * s).collect());
        let region = stack(&|f| f.region.iter().map(|&r| r as u8 as f32).collect());
        let level = Tensor::<1, Int>::arange(0..levels as i64, device)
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
        Ok(match self.weights(fields, levels, &volume.device()) {
            Some(w) => volume * w,
            None => volume,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_consistency_radius_follows_the_hint_spacing() {
        let mut h = SparseHints::empty(100, 100);
        h.data[0] = 1.0;
        assert_eq!(adaptive_radius(&h), 60, "one hint: the cap");
        for i in (0..10_000).step_by(4) {
            h.data[i] = 1.0;
        }
        // 2,500 hints on 10,000 px: spacing 2 px, radius at the floor.
        assert_eq!(adaptive_radius(&h), 10);
        let mut h = SparseHints::empty(100, 100);
        for i in (0..10_000).step_by(100) {
            h.data[i] = 1.0;
        }
        // 100 hints: spacing 10 px, three spacings.
        assert_eq!(adaptive_radius(&h), 30);
    }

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
