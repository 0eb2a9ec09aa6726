//! The guidance configuration: which enhancement, its parameters and the expansion settings.

use serde::{Deserialize, Serialize};

use super::consistency::{
    reject_inconsistent, CheckRule, CheckedHints, ConsistencyFit, DEFAULT_DENOISE,
    DEFAULT_DENOISE_WEAK, DEFAULT_NOISE_DRAWN, DEFAULT_PASSES, DEFAULT_RESCUE_NEAREST,
    DEFAULT_SUPPORT_NEAREST,
};
use super::fields::Downsample;
use super::hints::SparseHints;
use super::patterns::HintRegion;
use super::prior::PriorParams;
use super::residual::ResidualParams;
use crate::error::{check_number, Bound, Error, Result};
use crate::io::image::RgbImage;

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
    /// Every mode, in this order (evaluation tables list them so): a new variant goes here
    /// too, and `eval` then shows it without further change.
    pub const ALL: [GuidanceMode; 5] = [Self::None, Self::Gsm, Self::Expand, Self::F, Self::Fs];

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

/// The hints' mean spacing in px, `sqrt(W H / n)` over the whole image.
pub(crate) fn hint_spacing(hints: &SparseHints) -> f64 {
    let n = hints.count().max(1) as f64;
    ((hints.width * hints.height) as f64 / n).sqrt()
}

/// The consistency check's default radius: three mean hint spacings, 10 to 60 px.
pub(crate) fn adaptive_radius(hints: &SparseHints) -> usize {
    (3.0 * hint_spacing(hints)).round().clamp(10.0, 60.0) as usize
}

/// Configuration of the guidance: mode, parameters (full-resolution units) and expansion
/// settings. Unset parameters take the paper's inference-time values for the mode
/// ([`GuidanceConfig::resolved`]).
///
/// The one definition of the guidance settings: the library takes it, training configs read
/// it as their `[guidance]` table (serde, unknown keys rejected), the CLI's flags are its
/// fields (clap, feature `cli`; the mode is chosen per subcommand), and guided checkpoints
/// record it as JSON. A new parameter is one field here.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
#[cfg_attr(feature = "cli", derive(clap::Args))]
pub struct GuidanceConfig {
    /// The enhancement (the CLI sets it per subcommand: `infer --guidance`, `eval --modes`).
    #[cfg_attr(feature = "cli", arg(skip))]
    pub mode: GuidanceMode,
    /// GSM peak height (default 10).
    #[cfg_attr(feature = "cli", arg(long))]
    pub k: Option<f64>,
    /// GSM width in px (default 1).
    #[cfg_attr(feature = "cli", arg(long))]
    pub c: Option<f64>,
    /// Gaussian height of expand / f / fs (default 20).
    #[cfg_attr(feature = "cli", arg(long))]
    pub h: Option<f64>,
    /// Gaussian width in px of expand / f / fs (default 1).
    #[cfg_attr(feature = "cli", arg(long))]
    pub w: Option<f64>,
    /// Distance sensitivity in px (f: 30, fs: 1).
    #[cfg_attr(feature = "cli", arg(long))]
    pub v: Option<f64>,
    /// fs floor (default 0.1).
    #[cfg_attr(feature = "cli", arg(long))]
    pub b: Option<f64>,
    /// Colour threshold of the expansion's cross-based regions on 0..255 (paper: 15 at
    /// inference, 5 for fine-tuning).
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 15.0))]
    pub tau: f64,
    /// Arm length limit `L` of the expansion regions in px, anchor excluded (paper: 30).
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 30))]
    pub length: usize,
    /// Passage to the 1/4 grid: nearest or closest (default: nearest for gsm, closest for
    /// the expanding modes).
    #[cfg_attr(feature = "cli", arg(long))]
    pub downsample: Option<Downsample>,
    /// Whether the mode's parameters (gsm: k, c; expand: h, w; f: h, w, v; fs: h, w, v, b)
    /// are trained. All six are saved in checkpoints either way. Training only, so not a
    /// flag of the inference commands.
    #[cfg_attr(feature = "cli", arg(skip))]
    pub learnable: bool,
    /// Map disparities to the exact quarter level `d (D/4 - 1) / (D - 1)` of the
    /// align_corners trilinear upsampling instead of `d / 4` (the default, as Poggi's code
    /// and the parity fixture; SPEC §2.1 "Level mapping").
    #[cfg_attr(feature = "cli", arg(long))]
    pub exact_levels: bool,
    /// Log-odds `λ` of the hint prior before the soft-argmin (guidance at a second place,
    /// module `guidance::prior`); unset: what the checkpoint recorded, else off; 0: off.
    #[cfg_attr(feature = "cli", arg(long))]
    pub prior_logit: Option<f64>,
    /// Width `σ` in px of the hint prior's Gaussian (default 1).
    #[cfg_attr(feature = "cli", arg(long))]
    pub prior_width: Option<f64>,
    /// Distance scale `v` in px of the hint prior's log-odds (default 30, the arm length).
    #[cfg_attr(feature = "cli", arg(long))]
    pub prior_dist: Option<f64>,
    /// Temperature `T` of the network's distribution where the hint prior acts (default 1).
    #[cfg_attr(feature = "cli", arg(long))]
    pub prior_temp: Option<f64>,
    /// The hints' noise in px: the prior's Gaussian is `sqrt(prior_width² + noise²)` wide.
    /// Unset: the consistency check's estimate from the hints themselves (0 without the
    /// check); 0: the width as given.
    #[cfg_attr(feature = "cli", arg(long))]
    pub prior_noise: Option<f64>,
    /// Log-odds of the hint prior's wide layer: a second expansion with a larger colour
    /// threshold and longer arms (`prior_wide_tau`, `prior_wide_length`) that reaches pixels
    /// the first misses, with a weaker prior; unset or 0: no wide layer.
    #[cfg_attr(feature = "cli", arg(long))]
    pub prior_wide_logit: Option<f64>,
    /// Colour threshold of the wide layer (default 40).
    #[cfg_attr(feature = "cli", arg(long))]
    pub prior_wide_tau: Option<f64>,
    /// Arm length of the wide layer in px (default 60).
    #[cfg_attr(feature = "cli", arg(long))]
    pub prior_wide_length: Option<usize>,
    /// Distance scale in px of the wide layer's log-odds, which fall by `dist² / (2 V²)` with
    /// the distance to the pixel's hint (default 20; the recipes before it trained with 30).
    #[cfg_attr(feature = "cli", arg(long))]
    pub prior_wide_dist: Option<f64>,
    /// How far the wide layer reaches into gaps in the hints (module `guidance::reach`): it
    /// acts only within this many times the 25th percentile of the distance to the nearest
    /// hint (the hints' own spacing) of a hint. 0: no limit (the recipes before it).
    #[cfg_attr(feature = "cli", arg(long))]
    pub prior_wide_reach: Option<f64>,
    /// Beyond `prior_wide_reach`, the wide layer still acts where the image's texture (7x7
    /// mean |Sobel x| of the grey left image, 0..255) is below this: where stereo is blind.
    /// 0: nowhere beyond the reach.
    #[cfg_attr(feature = "cli", arg(long))]
    pub prior_wide_texture: Option<f64>,
    /// Above this hint noise in px (the consistency check's estimate, or `prior_noise` as
    /// set), the wide layer acts only where the image is weakly textured (below
    /// `prior_wide_texture`, 4 when unset): far-carried noisy hints only where stereo is
    /// blind. 0: never (module `guidance::reach`).
    #[cfg_attr(feature = "cli", arg(long))]
    pub prior_wide_noise: Option<f64>,
    /// Spatial scale `σ` in px of the residual propagation (module `guidance::residual`):
    /// the hints' residuals against the network's own output carried to the pixels the hint
    /// prior does not reach. Unset or 0: off; 20 is the measured setting (opt-in: it helped
    /// on generated scenes, not on the held-out real pair).
    #[cfg_attr(feature = "cli", arg(long))]
    pub residual_sigma: Option<f64>,
    /// Colour scale of the residual propagation, RGB distance on 0..255 (default 30).
    #[cfg_attr(feature = "cli", arg(long))]
    pub residual_colour: Option<f64>,
    /// Disparity scale in px of the residual propagation, on the network's own output
    /// (default 4).
    #[cfg_attr(feature = "cli", arg(long))]
    pub residual_disp: Option<f64>,
    /// Support floor `ε` of the residual propagation (default 1e-3).
    #[cfg_attr(feature = "cli", arg(long))]
    pub residual_floor: Option<f64>,
    /// Hint-consistency check before expansion (module `guidance::consistency`): a hint
    /// further than this many px from the median of its same-colour neighbours is dropped;
    /// unset: what the checkpoint recorded, else off; 0: every hint is used.
    #[cfg_attr(feature = "cli", arg(long))]
    pub reject: Option<f64>,
    /// Neighbourhood radius in px of the consistency check (default: three mean hint
    /// spacings, 10 to 60 px).
    #[cfg_attr(feature = "cli", arg(long))]
    pub reject_radius: Option<usize>,
    /// Passes of the consistency check: 1, or 2 (every hint judged again by the hints that
    /// passed the first; module `guidance::consistency`). Unset: the default (1).
    #[cfg_attr(feature = "cli", arg(long))]
    pub reject_passes: Option<usize>,
    /// A hint with too few same-colour neighbours stays when 2 hints agree with it among its
    /// this many nearest neighbours of any colour, where the check estimates the hints noisy
    /// (module `guidance::consistency`). Unset: the default (6); 0: among all within the
    /// radius.
    #[cfg_attr(feature = "cli", arg(long))]
    pub reject_support_nearest: Option<usize>,
    /// Where the check estimates the hints clean, a hint its neighbours' plane would drop
    /// stays when 2 of its this many nearest neighbours of any colour agree with it (module
    /// `guidance::consistency`). Unset: the default (0, off).
    #[cfg_attr(feature = "cli", arg(long))]
    pub reject_rescue_nearest: Option<usize>,
    /// With `reject_rescue_nearest`, only hints in front of the plane that would drop them
    /// are rescued (a parallax outlier lies behind it). Unset: false.
    #[cfg_attr(feature = "cli", arg(long))]
    pub reject_rescue_front: Option<bool>,
    /// Where the check estimates the hints noisy, each hint its neighbours judged is drawn
    /// this far (0..1) towards their plane's value at it (module `guidance::consistency`).
    /// Unset: the default (0.5); 0: off.
    #[cfg_attr(feature = "cli", arg(long))]
    pub reject_denoise: Option<f64>,
    /// The same for the hints on weakly textured pixels (7x7 mean |Sobel x| below 4), whoever
    /// judged them: where stereo is blind the drawn value is what the output takes. Unset: the
    /// default (1, the plane's value), or 0 where `reject_denoise` is 0.
    #[cfg_attr(feature = "cli", arg(long))]
    pub reject_denoise_weak: Option<f64>,
    /// Where the check drew noisy hints towards their plane (`reject_denoise`), the prior's
    /// noise is this times the check's estimate (the hints' own noise, before the draw):
    /// the drawn hints are less noisy than that. Unset: the default (1, the estimate as is);
    /// a `prior_noise` that is set is used as set.
    #[cfg_attr(feature = "cli", arg(long))]
    pub prior_noise_drawn: Option<f64>,
    /// At weakly textured pixels (7x7 mean |Sobel x| below 4), where stereo is blind, the
    /// prior's noise is this times what it is elsewhere (its width `sqrt(prior_width² +
    /// (this x noise)²)`). Unset: the default (0.707); 1: one width everywhere.
    #[cfg_attr(feature = "cli", arg(long))]
    pub prior_noise_weak: Option<f64>,
    /// The prior's temperature where the hints' own noise (the check's estimate, or
    /// `prior_noise` as set) is above 1 px (`NOISY_TEMP_PX`): a noisy hint only says where
    /// within about a pixel the surface is, and a sharper network picks the level within that.
    /// Unset or 0: `prior_temp` whatever the noise.
    #[cfg_attr(feature = "cli", arg(long))]
    pub prior_temp_noisy: Option<f64>,
    /// Choose the prior's temperature per image among 1, 1.5, 2, 3 and 5 by how well each
    /// predicts the kept hints held out in four folds, each under the prior the other folds
    /// give it (module `guidance::temperature`): a strong network gets a sharper distribution,
    /// a weak one a flatter. Unset: false (the temperature as recorded or set).
    #[cfg_attr(feature = "cli", arg(long))]
    pub prior_temp_auto: Option<bool>,
    /// Choose the radius the slopes are fitted over (`expand_slope`) per image among 2, 3 and
    /// 4.5 hint spacings by how close each carries the kept hints, held out in four folds, to
    /// their own values (no network; `pipeline::choose_slope_radius`). A `reject_radius` that
    /// is set is used as set. Unset: true (`docs/results/slope_radius/RULE.md`); false: the
    /// check's radius.
    #[cfg_attr(feature = "cli", arg(long))]
    pub expand_slope_auto: Option<bool>,
    /// What the consistency check compares a hint with: `plane` (default), a robust plane
    /// through its neighbours, or `median`, their median (the first guided checkpoints').
    #[cfg_attr(feature = "cli", arg(long))]
    pub reject_fit: Option<ConsistencyFit>,
    /// Carry each hint along its surface's slope, at most this steep (px per px), instead of
    /// at a constant value (beyond the paper; `consistency::hint_slopes`): the slope of a
    /// robust plane through the hint's same-colour neighbours within the consistency check's
    /// radius. Both the prior's layers and the expanding modes' fields take it. 0: the
    /// paper's constant value. Unset: 0.5 where the hint prior is on
    /// (`pipeline::DEFAULT_EXPAND_SLOPE`), the paper's constant value without it.
    #[cfg_attr(feature = "cli", arg(long))]
    pub expand_slope: Option<f64>,
    /// The part of the image the hints' sensor covers (`rows:FROM:TO`, `cols:FROM:TO`,
    /// `box:X0:Y0:X1:Y1` or `holes:COUNT:RADIUS[:SEED]`, fractions, as `eval --hint-region`):
    /// a forward LiDAR's band of rows. Hints outside it are dropped, and outside it the
    /// output is the network's own: the prior's layers, the expanded fields and the pinned
    /// pixels stop at its border (`pipeline::confine`). With the `guided` checkpoint, whose
    /// cost volume takes no hints, and every level searched (`--disp-range full`) that is the
    /// unguided output to the bit; a band drawn from the hints changes it a little. Unset:
    /// the expansion reaches as far as it goes, beyond the hints' area too.
    #[cfg_attr(feature = "cli", arg(long))]
    #[serde(with = "area_text")]
    pub guided_area: Option<HintRegion>,
}

/// `guided_area` in a `[guidance]` table and a checkpoint's record as the CLI writes it
/// (`"rows:0.4:1"`), checked by the same parser.
mod area_text {
    use super::HintRegion;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &Option<HintRegion>, s: S) -> Result<S::Ok, S::Error> {
        match v {
            Some(r) => s.serialize_some(&r.to_string()),
            None => s.serialize_none(),
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<HintRegion>, D::Error> {
        Option::<String>::deserialize(d)?
            .map(|t| t.parse().map_err(serde::de::Error::custom))
            .transpose()
    }
}

impl Default for GuidanceConfig {
    /// Mode `none`, every parameter unset, the paper's inference-time expansion (tau 15, L 30).
    fn default() -> Self {
        Self {
            mode: GuidanceMode::None,
            k: None,
            c: None,
            h: None,
            w: None,
            v: None,
            b: None,
            tau: 15.0,
            length: 30,
            downsample: None,
            learnable: false,
            exact_levels: false,
            prior_logit: None,
            prior_width: None,
            prior_dist: None,
            prior_temp: None,
            prior_noise: None,
            prior_wide_logit: None,
            prior_wide_tau: None,
            prior_wide_length: None,
            prior_wide_dist: None,
            prior_wide_reach: None,
            prior_wide_texture: None,
            prior_wide_noise: None,
            residual_sigma: None,
            residual_colour: None,
            residual_disp: None,
            residual_floor: None,
            reject: None,
            reject_radius: None,
            reject_passes: None,
            reject_support_nearest: None,
            reject_rescue_nearest: None,
            reject_rescue_front: None,
            reject_denoise: None,
            reject_denoise_weak: None,
            prior_noise_drawn: None,
            prior_noise_weak: None,
            prior_temp_noisy: None,
            prior_temp_auto: None,
            expand_slope_auto: None,
            reject_fit: None,
            expand_slope: None,
            guided_area: None,
        }
    }
}

/// `with_<field>` setters, so that a config reads as one expression.
macro_rules! setters {
    ($($setter:ident => $field:ident: $ty:ty),* $(,)?) => {
        $(
            #[doc = concat!("This config with `", stringify!($field), "` set.")]
            pub fn $setter(mut self, value: $ty) -> Self {
                self.$field = value;
                self
            }
        )*
    };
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

/// The prior's noise at weakly textured pixels as a factor of its noise elsewhere where
/// `prior_noise_weak` is unset ([`GuidanceConfig::prior_weak_width`]). **Decision**
/// (`docs/results/denoise_strength/RULE_weak_width.md`, fixed before its figures, with the full
/// draw there, `consistency::DEFAULT_DENOISE_WEAK`): `1 / √2`, the noise of a hint drawn fully to
/// a plane as noisy as one hint. Where the image is textured a narrower prior overrides a network
/// that sees (0.5x the noise everywhere: 5-20 % lost on the richly textured generated scenes,
/// `RULE.md` there); where it is weak the network's distribution carries little and the drawn
/// hint is what the output takes.
pub(crate) const DEFAULT_NOISE_WEAK: f64 = 0.707;

/// The hints' noise in px above which `prior_temp_noisy` replaces the prior's temperature
/// ([`GuidanceConfig::with_noisy_temp`]): the boundary between the sensor classes N(0, 0.5) and
/// N(0, 1) of every table (check estimates 0.54-0.90 px and 1.01-1.83 px on generated scenes,
/// `docs/results/wide_noise/RULE.md`), fixed there and not tuned.
pub const NOISY_TEMP_PX: f64 = 1.0;

impl GuidanceConfig {
    /// The default configuration ([`GuidanceConfig::default`]).
    pub fn new() -> Self {
        Self::default()
    }

    setters! {
        with_mode => mode: GuidanceMode,
        with_k => k: Option<f64>,
        with_c => c: Option<f64>,
        with_h => h: Option<f64>,
        with_w => w: Option<f64>,
        with_v => v: Option<f64>,
        with_b => b: Option<f64>,
        with_tau => tau: f64,
        with_length => length: usize,
        with_downsample => downsample: Option<Downsample>,
        with_learnable => learnable: bool,
        with_exact_levels => exact_levels: bool,
        with_prior_logit => prior_logit: Option<f64>,
        with_prior_width => prior_width: Option<f64>,
        with_prior_dist => prior_dist: Option<f64>,
        with_prior_temp => prior_temp: Option<f64>,
        with_prior_noise => prior_noise: Option<f64>,
        with_prior_wide_logit => prior_wide_logit: Option<f64>,
        with_prior_wide_tau => prior_wide_tau: Option<f64>,
        with_prior_wide_length => prior_wide_length: Option<usize>,
        with_prior_wide_dist => prior_wide_dist: Option<f64>,
        with_prior_wide_reach => prior_wide_reach: Option<f64>,
        with_prior_wide_texture => prior_wide_texture: Option<f64>,
        with_prior_wide_noise => prior_wide_noise: Option<f64>,
        with_residual_sigma => residual_sigma: Option<f64>,
        with_residual_colour => residual_colour: Option<f64>,
        with_residual_disp => residual_disp: Option<f64>,
        with_residual_floor => residual_floor: Option<f64>,
        with_reject => reject: Option<f64>,
        with_reject_radius => reject_radius: Option<usize>,
        with_reject_passes => reject_passes: Option<usize>,
        with_reject_support_nearest => reject_support_nearest: Option<usize>,
        with_reject_rescue_nearest => reject_rescue_nearest: Option<usize>,
        with_reject_rescue_front => reject_rescue_front: Option<bool>,
        with_reject_denoise => reject_denoise: Option<f64>,
        with_reject_denoise_weak => reject_denoise_weak: Option<f64>,
        with_prior_noise_drawn => prior_noise_drawn: Option<f64>,
        with_prior_noise_weak => prior_noise_weak: Option<f64>,
        with_prior_temp_noisy => prior_temp_noisy: Option<f64>,
        with_prior_temp_auto => prior_temp_auto: Option<bool>,
        with_expand_slope_auto => expand_slope_auto: Option<bool>,
        with_reject_fit => reject_fit: Option<ConsistencyFit>,
        with_expand_slope => expand_slope: Option<f64>,
        with_guided_area => guided_area: Option<HintRegion>,
    }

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

    /// The residual propagation's parameters with their defaults filled in (module
    /// `guidance::residual`, where they were chosen and measured): `σ` unset is off; colour
    /// 30; disparity 4 px; floor 1e-3.
    ///
    /// **Decision**: off unless asked for. It lowered the EPE on generated scenes at every
    /// density (0.5 %: 0.904 -> 0.727, `docs/results/residual/generated.txt`) but not on the
    /// held-out real pair: Motorcycle's bad-3 rose at every density (module docs).
    pub fn residual_params(&self) -> ResidualParams {
        ResidualParams {
            sigma: self.residual_sigma.unwrap_or(0.0),
            colour: self.residual_colour.unwrap_or(30.0),
            disp: self.residual_disp.unwrap_or(4.0),
            floor: self.residual_floor.unwrap_or(1e-3),
        }
    }

    /// The hint prior's parameters with their defaults filled in (log-odds 0 = off, width
    /// 1 px widened by the hints' noise, distance scale 30 px, temperature 1).
    ///
    /// **Decision**: the width is `sqrt(prior_width² + noise²)`, the Gaussian of a hint
    /// that is itself off by N(0, noise): the likelihood of a noisy measurement. The prior
    /// width was chosen on clean and mildly noisy hints (0.5 px); with N(0, 1 px) noise a
    /// fixed 0.5 px makes the prior pull the output onto each hint's error. Measured on
    /// generated scenes with slanted layers (`examples/tune_prior.rs --sparse --slant 0.2`):
    /// fixed widths 0.5 / 1.0 / 1.5 px give 0.814 / 0.820 / 0.876 at clean 0.5 % hints and
    /// 1.345 / 1.249 / 1.190 with N(0, 1 px) noise and 10 % outliers: no fixed width suits
    /// both, the estimate (module `consistency`, `CheckedHints::noise`) picks per image.
    pub fn prior_params(&self) -> PriorParams {
        let width = self.prior_width.unwrap_or(1.0);
        let noise = self.prior_noise.unwrap_or(0.0);
        PriorParams {
            logit: self.prior_logit.unwrap_or(0.0),
            width: (width * width + noise * noise).sqrt(),
            dist: self.prior_dist.unwrap_or(30.0),
            temp: self.prior_temp.unwrap_or(1.0),
        }
    }

    /// The prior's width at weakly textured pixels where it differs from
    /// [`prior_params`](Self::prior_params)'s (`prior_noise_weak`, by default 0.707; `None`
    /// where it is 1).
    pub fn prior_weak_width(&self) -> Option<f64> {
        let f = self.prior_noise_weak.unwrap_or(DEFAULT_NOISE_WEAK);
        if f == 1.0 {
            return None;
        }
        let width = self.prior_width.unwrap_or(1.0);
        let noise = f * self.prior_noise.unwrap_or(0.0);
        Some((width * width + noise * noise).sqrt())
    }

    /// The hints that pass the consistency check (all of them when it is off), this config
    /// with the prior's noise filled in where `prior_noise` is unset (the config to build
    /// these hints' prior with), and the hints' own noise (the check's estimate, or
    /// `prior_noise` as set; `None` without either). The prior's noise is the estimate, times
    /// `prior_noise_drawn` where the check drew the hints towards their plane. The radius is
    /// `reject_radius`, or by default three times the mean hint spacing (`sqrt(W H / n)`),
    /// between 10 and 60 px, so that sparse hints still have neighbours to be judged by.
    pub fn consistent_hints<'a>(
        &self,
        left: &RgbImage,
        hints: &'a SparseHints,
    ) -> Result<(
        std::borrow::Cow<'a, SparseHints>,
        GuidanceConfig,
        Option<f64>,
    )> {
        match self.check_rule(hints) {
            Some(rule) => {
                let CheckedHints {
                    hints: kept,
                    noise,
                    drawn,
                    ..
                } = reject_inconsistent(left, hints, &rule)?;
                let own = noise.map(f64::from);
                let factor = if drawn > 0 {
                    self.prior_noise_drawn.unwrap_or(DEFAULT_NOISE_DRAWN)
                } else {
                    1.0
                };
                let cfg = GuidanceConfig {
                    prior_noise: self.prior_noise.or(own.map(|n| n * factor)),
                    ..self.clone()
                };
                let own = self.prior_noise.or(own);
                Ok((std::borrow::Cow::Owned(kept), cfg.with_noisy_temp(own), own))
            }
            _ => Ok((
                std::borrow::Cow::Borrowed(hints),
                self.with_noisy_temp(self.prior_noise),
                self.prior_noise,
            )),
        }
    }

    /// The consistency check's rule for `hints` under this config (`None` where `reject` is
    /// unset or 0): the one place the `reject_*` settings become a [`CheckRule`].
    pub fn check_rule(&self, hints: &SparseHints) -> Option<CheckRule> {
        let t = self.reject.filter(|&t| t > 0.0)?;
        let radius = self.reject_radius.unwrap_or_else(|| adaptive_radius(hints));
        Some(CheckRule {
            fit: self.reject_fit.unwrap_or_default(),
            passes: self.reject_passes.unwrap_or(DEFAULT_PASSES),
            support_nearest: self
                .reject_support_nearest
                .unwrap_or(DEFAULT_SUPPORT_NEAREST),
            rescue_nearest: self.reject_rescue_nearest.unwrap_or(DEFAULT_RESCUE_NEAREST),
            rescue_front: self.reject_rescue_front.unwrap_or(false),
            denoise: self.reject_denoise.map_or(DEFAULT_DENOISE, |w| w as f32),
            // `reject_denoise 0` turns every draw off, unless this one is set.
            denoise_weak: self
                .reject_denoise_weak
                .or(self.reject_denoise.filter(|&w| w == 0.0))
                .map_or(DEFAULT_DENOISE_WEAK, |w| w as f32),
            ..CheckRule::new(t as f32, radius, self.tau as f32)
        })
    }

    /// This config with `prior_temp_noisy` as its temperature where the hints' own noise
    /// `noise` is above [`NOISY_TEMP_PX`] and that is set (not 0); else unchanged.
    pub fn with_noisy_temp(&self, noise: Option<f64>) -> GuidanceConfig {
        match self.prior_temp_noisy.filter(|&t| t > 0.0) {
            Some(t) if noise.is_some_and(|n| n > NOISY_TEMP_PX) => GuidanceConfig {
                prior_temp: Some(t),
                ..self.clone()
            },
            _ => self.clone(),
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
        for (name, val, bound) in [
            ("k", p.k, Bound::Finite),
            ("c", p.c, Bound::Positive),
            ("h", p.h, Bound::Finite),
            ("w", p.w, Bound::Positive),
            ("v", p.v, Bound::Positive),
            ("b", p.b, Bound::Finite),
        ] {
            check_number(&format!("guidance parameter {name}"), val, bound)?;
        }
        if !self.tau.is_finite() {
            return Err(Error::invalid("tau", "must be finite"));
        }
        // Optional ones, checked where set.
        for (name, v, bound) in [
            (
                "prior_wide_logit",
                self.prior_wide_logit,
                Bound::NonNegative,
            ),
            ("prior_wide_tau", self.prior_wide_tau, Bound::NonNegative),
            ("prior_wide_dist", self.prior_wide_dist, Bound::Positive),
            (
                "prior_wide_reach",
                self.prior_wide_reach,
                Bound::NonNegative,
            ),
            (
                "prior_wide_texture",
                self.prior_wide_texture,
                Bound::NonNegative,
            ),
            (
                "prior_wide_noise",
                self.prior_wide_noise,
                Bound::NonNegative,
            ),
            ("prior_noise", self.prior_noise, Bound::NonNegative),
            (
                "prior_noise_drawn",
                self.prior_noise_drawn,
                Bound::NonNegative,
            ),
            (
                "prior_noise_weak",
                self.prior_noise_weak,
                Bound::NonNegative,
            ),
            (
                "prior_temp_noisy",
                self.prior_temp_noisy,
                Bound::NonNegative,
            ),
            ("reject", self.reject, Bound::NonNegative),
            ("expand_slope", self.expand_slope, Bound::NonNegative),
        ] {
            if let Some(v) = v {
                check_number(&format!("guidance parameter {name}"), v, bound)?;
            }
        }
        for (name, d) in [
            ("reject_denoise", self.reject_denoise),
            ("reject_denoise_weak", self.reject_denoise_weak),
        ] {
            if let Some(d) = d.filter(|d| !(0.0..=1.0).contains(d)) {
                return Err(Error::invalid(
                    format!("guidance parameter {name}"),
                    format!("{d} (expected 0 to 1)"),
                ));
            }
        }
        if let Some(n) = self.reject_passes {
            if !(1..=2).contains(&n) {
                return Err(Error::invalid(
                    "guidance parameter reject_passes",
                    format!("{n} (expected 1 or 2)"),
                ));
            }
        }
        self.prior_params().validate()?;
        self.residual_params().validate()
    }

    /// This config with every parameter it leaves unset taken from `from` (the mode, tau, L
    /// and the flags stay this config's): how a checkpoint's recorded guidance fills in what
    /// the caller did not set.
    pub fn with_unset_from(self, from: &GuidanceConfig) -> GuidanceConfig {
        GuidanceConfig {
            k: self.k.or(from.k),
            c: self.c.or(from.c),
            h: self.h.or(from.h),
            w: self.w.or(from.w),
            v: self.v.or(from.v),
            b: self.b.or(from.b),
            downsample: self.downsample.or(from.downsample),
            prior_logit: self.prior_logit.or(from.prior_logit),
            prior_width: self.prior_width.or(from.prior_width),
            prior_dist: self.prior_dist.or(from.prior_dist),
            prior_temp: self.prior_temp.or(from.prior_temp),
            prior_noise: self.prior_noise.or(from.prior_noise),
            prior_wide_logit: self.prior_wide_logit.or(from.prior_wide_logit),
            prior_wide_tau: self.prior_wide_tau.or(from.prior_wide_tau),
            prior_wide_length: self.prior_wide_length.or(from.prior_wide_length),
            prior_wide_dist: self.prior_wide_dist.or(from.prior_wide_dist),
            prior_wide_reach: self.prior_wide_reach.or(from.prior_wide_reach),
            prior_wide_texture: self.prior_wide_texture.or(from.prior_wide_texture),
            prior_wide_noise: self.prior_wide_noise.or(from.prior_wide_noise),
            residual_sigma: self.residual_sigma.or(from.residual_sigma),
            residual_colour: self.residual_colour.or(from.residual_colour),
            residual_disp: self.residual_disp.or(from.residual_disp),
            residual_floor: self.residual_floor.or(from.residual_floor),
            reject: self.reject.or(from.reject),
            reject_radius: self.reject_radius.or(from.reject_radius),
            reject_passes: self.reject_passes.or(from.reject_passes),
            reject_support_nearest: self.reject_support_nearest.or(from.reject_support_nearest),
            reject_rescue_nearest: self.reject_rescue_nearest.or(from.reject_rescue_nearest),
            reject_rescue_front: self.reject_rescue_front.or(from.reject_rescue_front),
            reject_denoise: self.reject_denoise.or(from.reject_denoise),
            reject_denoise_weak: self.reject_denoise_weak.or(from.reject_denoise_weak),
            prior_noise_drawn: self.prior_noise_drawn.or(from.prior_noise_drawn),
            prior_noise_weak: self.prior_noise_weak.or(from.prior_noise_weak),
            prior_temp_noisy: self.prior_temp_noisy.or(from.prior_temp_noisy),
            prior_temp_auto: self.prior_temp_auto.or(from.prior_temp_auto),
            expand_slope_auto: self.expand_slope_auto.or(from.expand_slope_auto),
            reject_fit: self.reject_fit.or(from.reject_fit),
            expand_slope: self.expand_slope.or(from.expand_slope),
            guided_area: self.guided_area.or(from.guided_area),
            ..self
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `ALL` lists each mode once, and each reads back from its name.
    #[test]
    fn every_mode_is_listed_once_and_reads_back_from_its_name() {
        for (i, m) in GuidanceMode::ALL.iter().enumerate() {
            assert_eq!(m.name().parse::<GuidanceMode>().unwrap(), *m);
            assert!(!GuidanceMode::ALL[..i].contains(m), "{m:?} twice");
        }
    }

    /// The prior's width is widened by the hints' noise: the check's estimate when
    /// `prior_noise` is unset, the caller's value when set; a negative noise is refused.
    #[test]
    fn the_prior_width_follows_the_hint_noise() {
        let cfg = GuidanceConfig::new()
            .with_prior_logit(Some(40.0))
            .with_prior_width(Some(0.5));
        assert_eq!(cfg.prior_params().width, 0.5);
        let width = cfg.clone().with_prior_noise(Some(1.2)).prior_params().width;
        assert!(
            (width - 1.3).abs() < 1e-12,
            "sqrt(0.25 + 1.44) = 1.3, got {width}"
        );

        // Hints on a plane with +-0.8 px alternating errors: the check keeps them all and
        // estimates their spread.
        let (w, h) = (60, 40);
        let img = RgbImage::from_rgb8(w, h, &vec![80u8; 3 * w * h]).unwrap();
        let mut hints = SparseHints::empty(w, h);
        for (k, i) in (0..w * h).step_by(7).enumerate() {
            hints.data[i] = 30.0 + if k % 2 == 0 { 0.8 } else { -0.8 };
        }
        let checked = cfg.clone().with_reject(Some(3.0));
        let (kept, with_noise, own) = checked.consistent_hints(&img, &hints).unwrap();
        assert_eq!(kept.count(), hints.count());
        let noise = with_noise.prior_noise.expect("estimated");
        // The hints are drawn towards their plane; by default the prior's noise is their own.
        assert_eq!(own, Some(noise));
        let (_, halved, own_too) = checked
            .clone()
            .with_prior_noise_drawn(Some(0.5))
            .consistent_hints(&img, &hints)
            .unwrap();
        assert_eq!(
            own_too, own,
            "the hints' own noise does not follow the factor"
        );
        let half = halved.prior_noise.expect("estimated");
        assert!((half - 0.5 * noise).abs() < 1e-9, "{half} against {noise}");
        // One grey: every hint is on weak texture and drawn fully to its plane (about 30) by
        // default; `reject_denoise 0` turns that draw off too, unless it is set.
        let on = kept.data.iter().filter(|&&d| d > 0.0);
        let off_plane = on.map(|d| (d - 30.0).abs()).fold(0f32, f32::max);
        assert!(off_plane < 0.5, "{off_plane} (0.8 before the draw)");
        let off = checked.clone().with_reject_denoise(Some(0.0));
        assert_eq!(
            off.consistent_hints(&img, &hints).unwrap().0.data,
            hints.data
        );
        let weak_only = off.with_reject_denoise_weak(Some(1.0));
        assert_eq!(
            weak_only.consistent_hints(&img, &hints).unwrap().0.data,
            kept.data
        );
        assert!(
            (1.0..1.4).contains(&noise),
            "noise {noise} (1.4826 x 0.8 = 1.19)"
        );
        assert!(with_noise.prior_params().width > 0.9);
        // The caller's value wins; without the check nothing is estimated.
        let (_, set, _) = checked
            .clone()
            .with_prior_noise(Some(0.0))
            .consistent_hints(&img, &hints)
            .unwrap();
        assert_eq!(set.prior_noise, Some(0.0));
        let (_, off, _) = cfg.consistent_hints(&img, &hints).unwrap();
        assert_eq!(off.prior_noise, None);

        let e = cfg
            .with_prior_noise(Some(-1.0))
            .validate()
            .unwrap_err()
            .to_string();
        assert!(e.contains("prior_noise") && e.contains(">= 0"), "{e}");
    }

    /// Every `reject_*` setting reaches the check's rule, each with its default when unset;
    /// `reject_denoise 0` also turns the weak-texture draw off unless that is set.
    #[test]
    fn every_check_setting_reaches_the_rule() {
        let hints = SparseHints::empty(100, 100);
        assert_eq!(GuidanceConfig::new().check_rule(&hints), None, "no check");
        let off = GuidanceConfig::new().with_reject(Some(0.0));
        assert_eq!(off.check_rule(&hints), None, "0: no check");
        let base = GuidanceConfig::new().with_reject(Some(3.0));
        let defaults = base.check_rule(&hints).unwrap();
        assert_eq!(defaults, CheckRule::new(3.0, adaptive_radius(&hints), 15.0));
        let all = base
            .clone()
            .with_reject(Some(2.5))
            .with_reject_radius(Some(17))
            .with_tau(9.0)
            .with_reject_fit(Some(ConsistencyFit::Median))
            .with_reject_passes(Some(2))
            .with_reject_support_nearest(Some(4))
            .with_reject_rescue_nearest(Some(5))
            .with_reject_rescue_front(Some(true))
            .with_reject_denoise(Some(0.25))
            .with_reject_denoise_weak(Some(0.75));
        assert_eq!(
            all.check_rule(&hints).unwrap(),
            CheckRule {
                threshold: 2.5,
                radius: 17,
                tau: 9.0,
                fit: ConsistencyFit::Median,
                passes: 2,
                support_nearest: 4,
                denoise: 0.25,
                denoise_weak: 0.75,
                rescue_nearest: 5,
                rescue_front: true,
            }
        );
        let no_draw = base.clone().with_reject_denoise(Some(0.0));
        let rule = no_draw.check_rule(&hints).unwrap();
        assert_eq!((rule.denoise, rule.denoise_weak), (0.0, 0.0));
        let weak_only = no_draw.with_reject_denoise_weak(Some(1.0));
        let rule = weak_only.check_rule(&hints).unwrap();
        assert_eq!((rule.denoise, rule.denoise_weak), (0.0, 1.0));
    }

    /// `prior_temp_noisy` replaces the prior's temperature only where the hints' own noise
    /// (the check's estimate, or `prior_noise` as set) is above 1 px, and only when set.
    #[test]
    fn the_noisy_temperature_follows_the_hints_own_noise() {
        let (w, h) = (60, 40);
        let img = RgbImage::from_rgb8(w, h, &vec![80u8; 3 * w * h]).unwrap();
        let plane = |err: f32| {
            let mut hints = SparseHints::empty(w, h);
            for (k, i) in (0..w * h).step_by(7).enumerate() {
                hints.data[i] = 30.0 + if k % 2 == 0 { err } else { -err };
            }
            hints
        };
        let cfg = GuidanceConfig::new()
            .with_prior_logit(Some(40.0))
            .with_prior_temp(Some(3.0))
            .with_reject(Some(3.0));
        let noisy = cfg.clone().with_prior_temp_noisy(Some(2.0));
        let temp_of = |c: &GuidanceConfig, err: f32| {
            let (_, c, own) = c.consistent_hints(&img, &plane(err)).unwrap();
            (c.prior_params().temp, own.expect("estimated"))
        };
        // +-0.8 px: estimate 1.19 px (1.4826 x 0.8), above the limit; +-0.4 px: 0.59 px.
        let (t, n) = temp_of(&noisy, 0.8);
        assert!(n > NOISY_TEMP_PX && t == 2.0, "noise {n}, temperature {t}");
        let (t, n) = temp_of(&noisy, 0.4);
        assert!(n < NOISY_TEMP_PX && t == 3.0, "noise {n}, temperature {t}");
        assert_eq!(temp_of(&cfg, 0.8).0, 3.0, "unset: the temperature as given");
        let zero = cfg.clone().with_prior_temp_noisy(Some(0.0));
        assert_eq!(temp_of(&zero, 0.8).0, 3.0, "0: off");
        // Without the check the noise as set decides.
        let unchecked = noisy.clone().with_reject(None);
        for (noise, want) in [(1.5, 2.0), (1.0, 3.0), (0.5, 3.0)] {
            let set = unchecked.clone().with_prior_noise(Some(noise));
            let (_, c, _) = set.consistent_hints(&img, &plane(0.8)).unwrap();
            assert_eq!(c.prior_params().temp, want, "prior_noise {noise}");
        }
        let (_, c, _) = unchecked.consistent_hints(&img, &plane(0.8)).unwrap();
        assert_eq!(c.prior_params().temp, 3.0, "no check, no noise: unchanged");
        let e = cfg
            .with_prior_temp_noisy(Some(-2.0))
            .validate()
            .unwrap_err()
            .to_string();
        assert!(e.contains("prior_temp_noisy") && e.contains(">= 0"), "{e}");
    }

    /// `reject_rescue_nearest` and `reject_rescue_front` reach the check: exact hints on a
    /// bar behind a background of the same colour are dropped, rescued with K = 6, and not
    /// rescued when only hints in front are.
    #[test]
    fn the_rescue_options_reach_the_check() {
        let (w, h) = (44, 40);
        let img = RgbImage::from_rgb8(w, h, &vec![90u8; 3 * w * h]).unwrap();
        let mut hints = SparseHints::empty(w, h);
        for y in (1..h).step_by(4) {
            for x in (1..w).step_by(4) {
                hints.data[y * w + x] = 20.0;
            }
        }
        for y in (0..h).step_by(2) {
            hints.data[y * w + 31] = 10.0;
        }
        let base = GuidanceConfig::new()
            .with_reject(Some(3.0))
            .with_reject_radius(Some(8));
        let bar = |cfg: GuidanceConfig| {
            let (kept, _, _) = cfg.consistent_hints(&img, &hints).unwrap();
            (0..h).filter(|&y| kept.data[y * w + 31] > 0.0).count()
        };
        let plain = bar(base.clone());
        assert!(plain < h / 4, "{plain}");
        let rescue = base.with_reject_rescue_nearest(Some(6));
        assert_eq!(bar(rescue.clone()), h / 2);
        assert_eq!(bar(rescue.with_reject_rescue_front(Some(true))), plain);
    }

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

    /// A declared area is written and read as the CLI spells it, in a checkpoint's JSON
    /// record and a TOML `[guidance]` table, through the CLI's parser (a bad one is an error
    /// that says what is expected); absent, it stays unset.
    #[test]
    fn a_declared_area_round_trips_as_text() {
        let cfg = GuidanceConfig::new().with_guided_area(Some("rows:0.4:1".parse().unwrap()));
        let json = serde_json::to_string(&cfg).unwrap();
        assert!(json.contains(r#""guided_area":"rows:0.4:1""#), "{json}");
        assert_eq!(serde_json::from_str::<GuidanceConfig>(&json).unwrap(), cfg);
        let t: GuidanceConfig = toml::from_str(r#"guided_area = "rows:0.4:1""#).unwrap();
        assert_eq!(t.guided_area, cfg.guided_area);
        let e = toml::from_str::<GuidanceConfig>(r#"guided_area = "rows:0.9:0.1""#)
            .unwrap_err()
            .to_string();
        assert!(e.contains("FROM < TO"), "{e}");
        let none: GuidanceConfig = serde_json::from_str("{}").unwrap();
        assert_eq!(none.guided_area, None);
    }
}
