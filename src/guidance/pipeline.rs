//! The guided pipeline of one image, in one place: the hints are checked once (their size,
//! their values, the consistency check and its noise estimate: [`CheckedGuidance::check`]),
//! then expanded once for both the 1/4 fields of the cost volume and the hint prior
//! ([`CheckedGuidance::inputs`]). Inference (whole images and strips), training (samples and
//! validation), the benchmarks and the examples all go through it, so that a new step (a
//! band, a temporal prior) enters once.

use std::borrow::Cow;
use std::ops::Range;

use serde::Serialize;

use super::config::{adaptive_radius, hint_spacing};
use super::consistency::hint_slopes;
use super::expansion::{cross_expand_quarter, cross_expand_tilted, hint_only};
use super::fields::{GuidanceFields, QuarterFields, NO_DIST2};
use super::prior::{HintPrior, PriorParams, WideLayer};
use super::reach::{limit_reach, texture, wide_reach, WEAK_TEXTURE};
use super::temperature;
use super::{GuidanceConfig, SparseHints};
use crate::error::Result;
use crate::io::image::{Padding, RgbImage};

/// Hints checked for one image: the ones that passed the consistency check and the
/// configuration they run with. Strips of a tiled image take their rows
/// ([`CheckedGuidance::rows`]): the check runs on the whole image.
#[derive(Debug, Clone)]
pub struct CheckedGuidance<'a> {
    /// The hints that passed the consistency check (all the given ones when it is off).
    pub hints: Cow<'a, SparseHints>,
    /// The settings they run with: the given ones, with the noise the check estimated as
    /// the prior's noise where none was set ([`GuidanceConfig::consistent_hints`]).
    pub config: GuidanceConfig,
    /// How many hints were given, before the check.
    pub given: usize,
    /// The hints' own noise in px: the check's estimate, or `prior_noise` as set (`None`
    /// without either). The prior's noise (`config.prior_noise`) is less where the check
    /// drew the hints (`prior_noise_drawn`); the pin (`inference::pin`) tells clean hints by
    /// this one.
    pub noise_px: Option<f64>,
    /// How far in px the prior's wide layer reaches from the nearest hint (`None`: no
    /// limit), from the whole image's checked hints (`prior_wide_reach` times their spacing;
    /// 0 where they are too noisy for it, `prior_wide_noise`): strips keep it.
    pub wide_reach: Option<f64>,
    /// Per checked hint (row-major, `hints.list()` order), the slope the expansion carries
    /// it along (`expand_slope`); empty: the paper's constant value. From the whole image's
    /// hints: strips take their rows' part.
    pub slopes: Vec<(f32, f32)>,
    /// The radius in px the slopes were fitted over where the hints chose it
    /// (`expand_slope_auto`); `None`: the check's radius.
    pub slope_radius: Option<usize>,
    /// Per pixel (row-major, the hints' size), whether it is inside the declared
    /// `guided_area`; `None` where none is declared. Strips take their rows.
    pub area: Option<Vec<bool>>,
}

/// What the check made of the hints, for reports (`infer --json`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct HintReport {
    /// Hints given.
    pub given: usize,
    /// Hints that passed the consistency check.
    pub kept: usize,
    /// The hints' own noise (px): the check's estimate, or the one set. It widens the prior
    /// (times `prior_noise_drawn` where the check drew the hints).
    pub noise_px: Option<f64>,
    /// How far (px) the prior's wide layer reaches from the nearest hint
    /// (`prior_wide_reach`); `None`: no limit; 0: only where the image is weakly textured
    /// (noisy hints, `prior_wide_noise`).
    pub wide_reach_px: Option<f64>,
    /// Kept hints the expansion carries along a non-zero slope (`expand_slope`); `None`
    /// where the slope is off (the paper's constant value).
    pub tilted: Option<usize>,
    /// The radius (px) of the slope fit where the hints chose it (`expand_slope_auto`);
    /// `None`: the check's radius.
    pub slope_radius_px: Option<usize>,
    /// The prior's temperature the hints chose for this image (`prior_temp_auto`, module
    /// `guidance::temperature`; the mean over strips of a tiled image); `None` where it is
    /// not chosen per image.
    pub prior_temp: Option<f64>,
}

/// The guidance of one (padded) image, ready for the network: the 1/4 fields the
/// enhancement layer turns into the weight volume, and the hint prior where it is on.
#[derive(Debug, Clone)]
pub struct GuidanceInputs {
    /// 1/4 fields of the padded image.
    pub fields: QuarterFields,
    /// The hint prior on the padded full-resolution grid, `None` when it is off.
    pub prior: Option<HintPrior>,
}

impl<'a> CheckedGuidance<'a> {
    /// Checks `hints` for `left` once: their size, their values (finite, > 0, below
    /// `max_disp`), then the consistency check of `config` (which drops hints that disagree
    /// with their same-colour neighbours and estimates the noise of the rest).
    pub fn check(
        left: &RgbImage,
        hints: &'a SparseHints,
        config: &GuidanceConfig,
        max_disp: usize,
    ) -> Result<Self> {
        hints.check_size(left.width, left.height)?;
        hints.validate(max_disp)?;
        // Hints outside the declared area are dropped before the check.
        let (area, inside) = within_area(config, hints);
        let (kept, config, noise_px) = match inside {
            Cow::Borrowed(h) => config.consistent_hints(left, h)?,
            Cow::Owned(h) => {
                let (kept, config, noise) = config.consistent_hints(left, &h)?;
                (Cow::Owned(kept.into_owned()), config, noise)
            }
        };
        Self::derived(left, kept, config, hints.count(), noise_px, area)
    }

    /// `hints` for `left` as they are, without the check (hints already checked, or a
    /// caller that wants every one), with all the pipeline derives from them: the declared
    /// area (hints outside it dropped), the slopes and the wide layer's reach; the settings
    /// as given. The library's separate entry points ([`crate::guidance::full_fields`],
    /// [`crate::guidance::quarter_fields`], [`crate::guidance::hint_prior`]) run it.
    pub fn unchecked(
        left: &RgbImage,
        hints: &'a SparseHints,
        config: &GuidanceConfig,
    ) -> Result<Self> {
        hints.check_size(left.width, left.height)?;
        let (area, inside) = within_area(config, hints);
        let noise = config.prior_noise;
        Self::derived(left, inside, config.clone(), hints.count(), noise, area)
    }

    /// The hints to run with and what the pipeline derives from them: the wide layer's reach
    /// and the slopes (with the radius they were fitted over where the hints chose it).
    fn derived(
        left: &RgbImage,
        hints: Cow<'a, SparseHints>,
        config: GuidanceConfig,
        given: usize,
        noise_px: Option<f64>,
        area: Option<Vec<bool>>,
    ) -> Result<Self> {
        let wide_reach = wide_reach_of(&hints, &config);
        let (slopes, slope_radius) = slopes_of(left, &hints, &config)?;
        Ok(Self {
            hints,
            config,
            given,
            noise_px,
            wide_reach,
            slopes,
            slope_radius,
            area,
        })
    }

    /// What the check kept and estimated.
    pub fn report(&self) -> HintReport {
        HintReport {
            given: self.given,
            kept: self.hints.count(),
            noise_px: self.noise_px,
            wide_reach_px: self.wide_reach,
            tilted: (!self.slopes.is_empty())
                .then(|| self.slopes.iter().filter(|s| **s != (0.0, 0.0)).count()),
            slope_radius_px: self.slope_radius,
            prior_temp: None,
        }
    }

    /// The image rows `rows` of the checked hints (a strip of a tiled image), with the same
    /// settings.
    pub fn rows(&self, rows: Range<usize>) -> CheckedGuidance<'static> {
        let w = self.hints.width;
        let data = self.hints.data[rows.start * w..rows.end * w].to_vec();
        // The list is row-major: the strip's hints are one run of it.
        let slopes = if self.slopes.is_empty() {
            Vec::new()
        } else {
            let count = |d: &[f32]| d.iter().filter(|&&v| v > 0.0).count();
            let before = count(&self.hints.data[..rows.start * w]);
            self.slopes[before..before + count(&data)].to_vec()
        };
        CheckedGuidance {
            hints: Cow::Owned(SparseHints {
                width: w,
                height: rows.len(),
                data,
            }),
            config: self.config.clone(),
            given: self.given,
            noise_px: self.noise_px,
            wide_reach: self.wide_reach,
            slopes,
            slope_radius: self.slope_radius,
            area: self
                .area
                .as_ref()
                .map(|m| m[rows.start * w..rows.end * w].to_vec()),
        }
    }

    /// The checked hints expanded over `rgb` (8-bit RGB of their size) with colour threshold
    /// `tau` and arm length `length`, each along its slope where `expand_slope` is on: the
    /// one expansion of the prior's layers, the volume's fields and the pinned region.
    pub fn expand(&self, rgb: &[u8], tau: f64, length: usize) -> Result<GuidanceFields> {
        let area = self.area.as_deref();
        expand_within(rgb, &self.hints, &self.slopes, tau as f32, length, area)
    }

    /// The 1/4 fields and the prior of `left` padded by `pad` (`left` of the hints' size).
    /// **Decision**: the expansion runs once when both need it (an expanding mode with the
    /// prior on): the prior's full-resolution fields are padded and downsampled for the
    /// volume, the same fields as the fused 1/4 expansion's (tested in `expansion`).
    pub fn inputs(&self, left: &RgbImage, pad: Padding) -> Result<GuidanceInputs> {
        let (config, hints) = (&self.config, self.hints.as_ref());
        hints.check_size(left.width, left.height)?;
        let p = config.prior_params();
        if !p.active() {
            return Ok(GuidanceInputs {
                fields: self.quarter(left, pad)?,
                prior: None,
            });
        }
        let rgb = left.to_rgb8();
        let expanded = self
            .expand(&rgb, config.tau, config.length)?
            .pad(pad.top, pad.right);
        let fields = if config.mode.expands() {
            expanded.downsample(config.downsample_mode())?
        } else {
            hint_only(hints)
                .pad(pad.top, pad.right)
                .downsample(config.downsample_mode())?
        };
        let prior = prior_of(
            &rgb,
            hints,
            &self.slopes,
            config,
            &p,
            pad,
            &expanded,
            self.limits(),
        )?;
        Ok(GuidanceInputs { fields, prior })
    }
}

impl CheckedGuidance<'_> {
    /// The 1/4 fields alone of `left` padded by `pad` (`left` of the hints' size): those of
    /// [`CheckedGuidance::inputs`] without the prior (through the fused 1/4 expansion where
    /// nothing needs the full-resolution one; the same fields, tested in `expansion`).
    pub fn quarter(&self, left: &RgbImage, pad: Padding) -> Result<QuarterFields> {
        self.hints.check_size(left.width, left.height)?;
        let area = self.area.as_deref();
        quarter_fields_of(left, &self.hints, &self.slopes, &self.config, pad, area)
    }

    /// Where the wide layer stops: the hints' reach and the declared area.
    fn limits(&self) -> Limits<'_> {
        Limits {
            reach: self.wide_reach,
            area: self.area.as_deref(),
        }
    }

    /// The kept hints held out for `prior_temp_auto` (`guidance::temperature`), each with the
    /// prior the pipeline itself gives its pixel without it: in `temperature::FOLDS` folds
    /// (hint `k` of the row-major list in fold `k mod FOLDS`), the other folds build the prior
    /// exactly as [`CheckedGuidance::inputs`] does (both layers, slopes, widths) and the fold
    /// is held out. At most `temperature::MAX_HELD_OUT`, evenly chosen; hints no region of the
    /// other folds reaches are left out. On `left` padded by `pad`.
    pub(crate) fn held_out(
        &self,
        left: &RgbImage,
        pad: Padding,
    ) -> Result<Vec<temperature::HeldOut>> {
        let (config, p) = (&self.config, self.config.prior_params());
        if !p.active() {
            return Ok(Vec::new());
        }
        let rgb = left.to_rgb8();
        let list = self.hints.list();
        let (w, h) = (self.hints.width, self.hints.height);
        let mut out = Vec::new();
        let folds = temperature::FOLDS;
        let (tau, length, limits) = (config.tau as f32, config.length, self.limits());
        for fold in 0..folds {
            let (others, slopes) = fold_complement(&list, w, h, fold, &self.slopes);
            let expanded = expand_within(&rgb, &others, &slopes, tau, length, limits.area)?
                .pad(pad.top, pad.right);
            let prior = prior_of(&rgb, &others, &slopes, config, &p, pad, &expanded, limits)?;
            let Some(prior) = prior else { continue };
            for q in list.iter().skip(fold).step_by(folds) {
                let (y, x) = (q.y + pad.top, q.x);
                let i = y * prior.width + x;
                if prior.has_prior(i) {
                    out.push(temperature::HeldOut {
                        y,
                        x,
                        hint: q.d,
                        mu: prior.mu[i],
                        log_gain: prior.log_gain[i],
                        sigma: prior.sigma_at(i),
                    });
                }
            }
        }
        let step = out.len().div_ceil(temperature::MAX_HELD_OUT).max(1);
        Ok(out.into_iter().step_by(step).collect())
    }
}

/// The 1/4 fields of `left` (of the hints' size) without the size check: expansion and
/// downsampling in one pass for the expanding modes (through the full-resolution fields when
/// the hints carry `slopes` or an `area` confines them), the hint pixels alone otherwise.
fn quarter_fields_of(
    left: &RgbImage,
    hints: &SparseHints,
    slopes: &[(f32, f32)],
    config: &GuidanceConfig,
    pad: Padding,
    area: Option<&[bool]>,
) -> Result<QuarterFields> {
    if config.mode.expands() && (!slopes.is_empty() || area.is_some()) {
        let rgb = left.to_rgb8();
        expand_within(&rgb, hints, slopes, config.tau as f32, config.length, area)?
            .pad(pad.top, pad.right)
            .downsample(config.downsample_mode())
    } else if config.mode.expands() {
        cross_expand_quarter(
            left,
            hints,
            config.tau as f32,
            config.length,
            pad.top,
            pad.right,
            config.downsample_mode(),
        )
    } else {
        hint_only(hints)
            .pad(pad.top, pad.right)
            .downsample(config.downsample_mode())
    }
}

/// Distance scale in px of the wide layer's log-odds where `prior_wide_dist` is unset.
///
/// Decision (`docs/results/wide_dist/RULE.md`, fixed before its figures): 20 rather than the
/// first layer's 30, the value every recipe trained with. A hole in the hints is reached by
/// the wide layer's 60 px arms from hints on its border; with 30 px its log-odds fell by only
/// 2 there and it overrode a network that had those pixels right. On the generated scenes
/// (clean hints at 0.5, 2, 10 %, 4 holes of 0.2 x the height) 20 gains 0.7 % (richly
/// textured) and 0.4 % (half weakly textured) inside the holes and nothing with full
/// coverage (ratios 1.000); 15 lost 1.7 % inside the weakly textured set's holes.
pub(crate) const DEFAULT_WIDE_DIST: f64 = 20.0;

/// The multiple of the hints' own spacing that the wide layer reaches from the nearest hint
/// where `prior_wide_reach` is unset (`guidance::reach`); 0 is no limit. **Decision**
/// (`docs/results/wide_reach/RULE.md`): off. On the generated scenes with holes in the hints a
/// reach of 5 gains 8 % inside the holes of richly textured scenes and loses 24 % where half the
/// surfaces are weakly textured, where the far-carried hints are what the network lacks.
pub(crate) const DEFAULT_WIDE_REACH: f64 = 0.0;

/// The texture below which the wide layer acts beyond its reach where `prior_wide_texture`
/// is unset (`guidance::reach`); 0 is nowhere. **Decision**
/// (`docs/results/wide_reach/RULE_texture.md`): 0, with the reach off. Reach 5 with texture 4
/// draws inside the holes of the half weakly textured generated scenes (0.9999) and gains in
/// the richly textured ones (0.924), but loses 2.5 % on the rows without hints of the former
/// and 0.9 % with full coverage at 10 % in the latter; on Motorcycle it is the opt-in for holes.
pub(crate) const DEFAULT_WIDE_TEXTURE: f64 = 0.0;

/// The hint noise (px) above which the wide layer keeps to weakly textured pixels where
/// `prior_wide_noise` is unset; 0 is never. **Decision**
/// (`docs/results/wide_noise/RULE.md`, fixed before its figures): 0. With N(0, 1 px) noise
/// and 10 % outliers, G = 1 loses 25-77 % on the richly textured generated scenes, where the
/// wide layer is what makes noisy hints work; on Motorcycle it gained 3 % (0.5 % hints).
pub(crate) const DEFAULT_WIDE_NOISE: f64 = 0.0;

/// The texture below which the wide layer still acts with noisy hints (`prior_wide_noise`)
/// where `prior_wide_texture` is unset: the weak texture of `guidance::reach::texture`.
pub(crate) const NOISY_WIDE_TEXTURE: f64 = WEAK_TEXTURE as f64;

/// Whether `config`'s hints are too noisy for the wide layer beyond weak texture: their
/// noise (`prior_noise`, the check's estimate once checked) above `prior_wide_noise` (> 0).
fn wide_noisy(config: &GuidanceConfig) -> bool {
    let limit = config.prior_wide_noise.unwrap_or(DEFAULT_WIDE_NOISE);
    limit > 0.0 && config.prior_noise.unwrap_or(0.0) > limit
}

/// The steepest slope (px per px) along which the expansion carries a hint where
/// `expand_slope` is unset and the hint prior is on; 0 is the paper's constant value.
/// **Decision** (`docs/results/expand_slope/RULE.md`, fixed before its figures): 0.5, the
/// consistency check's own largest plausible slope, not tuned. On the generated scenes with
/// clean hints at 0.5 / 2 / 10 % it lowers guided EPE to 0.97 / 0.90 / 0.68x (richly
/// textured) and 0.79 / 0.67 / 0.50x (half weakly textured), with 16 LiDAR beams to 0.93x /
/// 0.78x, inside holes in the hints to 0.94x / 0.72x; with N(0, 1 px) noise and 10 % outliers
/// it is level (1.002x / 0.985x). Without the prior (the paper's volume modes, the
/// `guided-fs` checkpoint) nothing measured it: they keep the constant value unless set.
pub(crate) const DEFAULT_EXPAND_SLOPE: f64 = 0.5;

/// Whether the slope fit's radius is chosen per image ([`choose_slope_radius`]) where
/// `expand_slope_auto` is unset. **Decision** (`docs/results/slope_radius/RULE.md`, fixed
/// before its figures): on. On the generated scenes (richly / half weakly textured) guided
/// EPE 0.972 / 0.967x over clean and noisy hints at 0.5-10 % (clean 10 % 0.877 / 0.851x; no
/// row above 0.999), 0.978 / 0.964x with 16 LiDAR beams, covered rows 0.92x with hints only
/// in rows 0.4-1; it costs about 0.2 s a Motorcycle frame at 5-10 % hints (12 slope fits and
/// expansions).
pub(crate) const DEFAULT_EXPAND_SLOPE_AUTO: bool = true;

/// The declared `guided_area` of `config` as a pixel mask of the hints' size (`None` where
/// none is), and the hints inside it (all of them without one).
pub(crate) fn within_area<'h>(
    config: &GuidanceConfig,
    hints: &'h SparseHints,
) -> (Option<Vec<bool>>, Cow<'h, SparseHints>) {
    let Some(region) = config.guided_area else {
        return (None, Cow::Borrowed(hints));
    };
    let mask = region.mask(hints.width, hints.height);
    let mut inside = hints.clone();
    for (d, _) in inside.data.iter_mut().zip(&mask).filter(|(_, &m)| !m) {
        *d = 0.0;
    }
    (Some(mask), Cow::Owned(inside))
}

/// The cross-based expansion of `hints` along their `slopes`, cleared outside `area`.
pub(crate) fn expand_within(
    rgb: &[u8],
    hints: &SparseHints,
    slopes: &[(f32, f32)],
    tau: f32,
    length: usize,
    area: Option<&[bool]>,
) -> Result<GuidanceFields> {
    let mut fields = cross_expand_tilted(rgb, hints, slopes, tau, length)?;
    confine(&mut fields, area);
    Ok(fields)
}

/// Clears `fields` outside `area` (a mask of their size; `None`: nothing to clear): where
/// the sensor does not see, no guidance.
fn confine(fields: &mut GuidanceFields, area: Option<&[bool]>) {
    let Some(area) = area else { return };
    assert_eq!(
        area.len(),
        fields.disp.len(),
        "the area and the fields share a size"
    );
    for (i, _) in area.iter().enumerate().filter(|(_, &inside)| !inside) {
        fields.disp[i] = 0.0;
        fields.dist2[i] = NO_DIST2;
    }
}

/// Where the prior's wide layer stops: `reach` px from the nearest hint (`None`: no limit;
/// `prior_wide_reach`) and the declared `area` (a mask of the hints' size; `None`: none).
#[derive(Debug, Clone, Copy)]
struct Limits<'a> {
    /// The wide layer's reach from the nearest hint in px.
    reach: Option<f64>,
    /// Pixels inside the declared `guided_area`.
    area: Option<&'a [bool]>,
}

/// Per hint of `hints` (a whole image's, checked), the slope the expansion carries it along
/// under `config` (`consistency::hint_slopes` over the consistency check's radius, tau and
/// threshold, 3 px where the check is off; with `expand_slope_auto` (by default), the radius
/// the hints choose, [`choose_slope_radius`], returned too); empty where `expand_slope` is 0,
/// or unset with the prior off.
pub(crate) fn slopes_of(
    left: &RgbImage,
    hints: &SparseHints,
    config: &GuidanceConfig,
) -> Result<(Slopes, Option<usize>)> {
    let default = if config.prior_params().active() {
        DEFAULT_EXPAND_SLOPE
    } else {
        0.0
    };
    let max = config.expand_slope.unwrap_or(default) as f32;
    if max <= 0.0 || hints.count() == 0 {
        return Ok((Vec::new(), None));
    }
    let threshold = config.reject.filter(|&t| t > 0.0).unwrap_or(3.0) as f32;
    let auto = config
        .expand_slope_auto
        .unwrap_or(DEFAULT_EXPAND_SLOPE_AUTO);
    let chosen = match config.reject_radius {
        None if auto => choose_slope_radius(left, hints, config, threshold, max)?,
        _ => None,
    };
    let radius = config
        .reject_radius
        .or(chosen)
        .unwrap_or_else(|| adaptive_radius(hints));
    let slopes = hint_slopes(left, hints, radius, config.tau as f32, threshold, max)?;
    Ok((slopes, chosen))
}

/// Per hint of a list, the slope `(gx, gy)` the expansion carries it along (empty: constant).
type Slopes = Vec<(f32, f32)>;

/// The hints of `list` (row-major, of a `w x h` image) outside fold `fold` of the held-out
/// tests (hint `k` is in fold `k mod temperature::FOLDS`), with their `slopes` where there
/// are any: what judges that fold's hints.
fn fold_complement(
    list: &[crate::guidance::hints::Hint],
    w: usize,
    h: usize,
    fold: usize,
    slopes: &[(f32, f32)],
) -> (SparseHints, Slopes) {
    let mut others = SparseHints::empty(w, h);
    let mut kept = Vec::new();
    let folds = temperature::FOLDS;
    for (k, q) in list.iter().enumerate().filter(|(k, _)| k % folds != fold) {
        others.data[q.y * w + q.x] = q.d;
        kept.extend(slopes.get(k));
    }
    (others, kept)
}

/// The candidate radii of `expand_slope_auto`, in mean hint spacings `sqrt(W H / n)` (each
/// clamped to 10-60 px like the check's; 3 is the check's own). Fixed by
/// `docs/results/slope_radius/RULE.md`, not tuned.
const SLOPE_RADIUS_SPACINGS: [f64; 3] = [2.0, 3.0, 4.5];

/// The radius of the slope fit that carries the kept `hints` closest to themselves, or `None`
/// (the check's radius) on a tie (within 0.001 px a hint) or with fewer than 20 held out: in
/// the folds of `guidance::temperature`, each fold's hints held out against the first-layer
/// expansion of the others with their slopes fitted over each candidate radius, the error at
/// each held-out hint the expansion reaches capped at 3 px. No network: a slope only carries
/// a value, which a clean held-out hint measures exactly.
fn choose_slope_radius(
    left: &RgbImage,
    hints: &SparseHints,
    config: &GuidanceConfig,
    threshold: f32,
    max: f32,
) -> Result<Option<usize>> {
    let (w, h) = (hints.width, hints.height);
    let spacing = hint_spacing(hints);
    let mut radii: Vec<usize> = SLOPE_RADIUS_SPACINGS
        .iter()
        .map(|k| (k * spacing).round().clamp(10.0, 60.0) as usize)
        .collect();
    radii.dedup();
    // The check's own radius: three spacings, the second candidate.
    let default = adaptive_radius(hints);
    if radii.len() < 2 {
        return Ok(None);
    }
    let (rgb, list) = (left.to_rgb8(), hints.list());
    let tau = config.tau as f32;
    let folds = temperature::FOLDS;
    let mut errors = vec![0f64; radii.len()];
    let mut held = 0;
    for fold in 0..folds {
        let (others, _) = fold_complement(&list, w, h, fold, &[]);
        if others.count() == 0 {
            continue;
        }
        for (c, (&r, e)) in radii.iter().zip(errors.iter_mut()).enumerate() {
            let slopes = hint_slopes(left, &others, r, tau, threshold, max)?;
            let f = cross_expand_tilted(&rgb, &others, &slopes, tau, config.length)?;
            for q in list.iter().skip(fold).step_by(folds) {
                let i = q.y * w + q.x;
                if f.in_region(i) {
                    *e += f64::from((f.disp[i] - q.d).abs().min(temperature::CAP_PX));
                    held += usize::from(c == 0);
                }
            }
        }
    }
    if held < temperature::MIN_HELD_OUT {
        return Ok(None);
    }
    Ok(temperature::better_than_current(
        &radii, &errors, default, held,
    ))
}

/// The wide layer's reach in px for `hints` (a whole image's) under `config`: `None` where
/// the prior or its wide layer is off or `prior_wide_reach` is 0; 0 px where the hints are
/// too noisy for it (`prior_wide_noise`: weak texture only).
pub(crate) fn wide_reach_of(hints: &SparseHints, config: &GuidanceConfig) -> Option<f64> {
    let wide_on = config.prior_params().active() && config.prior_wide_logit.unwrap_or(0.0) > 0.0;
    if !wide_on {
        return None;
    }
    if wide_noisy(config) {
        return Some(0.0);
    }
    let k = config.prior_wide_reach.unwrap_or(DEFAULT_WIDE_REACH);
    wide_reach(hints, k)
}

/// The hint prior of parameters `p` (`config`'s, on: the callers return early when it is
/// off) from the expanded hints `expanded` (tau, L of `config`, padded by `pad`, confined to
/// the declared area), with the wide layer's expansion of `rgb` (along the hints' `slopes`)
/// where it is on, cut to `limits.reach` px from the nearest hint but where the image is
/// weakly textured (`prior_wide_texture`; with noisy hints, `prior_wide_noise`, 4 when
/// unset) and to `limits.area`.
#[allow(clippy::too_many_arguments)]
fn prior_of(
    rgb: &[u8],
    hints: &SparseHints,
    slopes: &[(f32, f32)],
    config: &GuidanceConfig,
    p: &PriorParams,
    pad: Padding,
    expanded: &GuidanceFields,
    limits: Limits,
) -> Result<Option<HintPrior>> {
    // The image's texture, computed at most once: the wide layer's reach and the weakly
    // textured pixels' width both read it.
    let texture_map = std::cell::OnceCell::new();
    let tex = || texture_map.get_or_init(|| texture(rgb, hints.width, hints.height));
    let wide = match config.prior_wide_logit {
        Some(logit) if logit > 0.0 => {
            let tau = config.prior_wide_tau.unwrap_or(40.0) as f32;
            let length = config.prior_wide_length.unwrap_or(60);
            let mut fields = expand_within(rgb, hints, slopes, tau, length, limits.area)?;
            if let Some(r) = limits.reach {
                let weak = config.prior_wide_texture.unwrap_or(if wide_noisy(config) {
                    NOISY_WIDE_TEXTURE
                } else {
                    DEFAULT_WIDE_TEXTURE
                });
                let keep = |i: usize| weak > 0.0 && (tex()[i] as f64) < weak;
                limit_reach(&mut fields, hints, r, keep);
            }
            Some((fields.pad(pad.top, pad.right), logit))
        }
        _ => None,
    };
    let wide = wide.as_ref().map(|(f, logit)| WideLayer {
        fields: std::slice::from_ref(f),
        logit: *logit,
        dist: config.prior_wide_dist.unwrap_or(DEFAULT_WIDE_DIST),
    });
    let prior = HintPrior::from_layers(std::slice::from_ref(expanded), wide, p);
    Ok(match (prior, config.prior_weak_width()) {
        (Some(prior), Some(sigma)) => {
            // Weakly textured pixels of the image, on the padded grid (rows added on top,
            // columns on the right).
            let (w, h, tex) = (hints.width, hints.height, tex());
            let pw = prior.width;
            let weak = |i: usize| {
                let (y, x) = (i / pw, i % pw);
                y >= pad.top
                    && x < w
                    && y - pad.top < h
                    && tex[(y - pad.top) * w + x] < WEAK_TEXTURE
            };
            Some(prior.with_sigma_where(sigma as f32, weak))
        }
        (prior, _) => prior,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::guidance::{hint_prior, quarter_fields, GuidanceMode};

    /// A 37x29 image of two colour halves with a hint every 5th pixel of every 3rd row,
    /// and one hint far off its neighbours (an outlier the check drops).
    fn scene() -> (RgbImage, SparseHints) {
        let (w, h) = (37, 29);
        let mut rgb = vec![0u8; w * h * 3];
        for y in 0..h {
            for x in 0..w {
                let v = if x < w / 2 { 40 } else { 200 };
                rgb[(y * w + x) * 3..][..3].copy_from_slice(&[v, v / 2, 255 - v]);
            }
        }
        let mut hints = SparseHints::empty(w, h);
        for y in (0..h).step_by(3) {
            for x in (0..w).step_by(5) {
                hints.data[y * w + x] = if x < w / 2 { 20.0 } else { 50.0 };
            }
        }
        hints.data[9 * w + 5] = 90.0;
        (RgbImage::from_rgb8(w, h, &rgb).unwrap(), hints)
    }

    /// The held-out hints of `prior_temp_auto`: every kept hint the other folds' regions
    /// reach, at its padded pixel, with the prior those folds give it (each half of the scene
    /// is one constant plane, so that is the hint's own value), the first layer's log-odds
    /// there; none with the prior off.
    #[test]
    fn held_out_hints_get_the_prior_of_the_other_folds() {
        let (left, hints) = scene();
        let pad = Padding::to_multiple(left.height, left.width, 16);
        let config = GuidanceConfig::new()
            .with_prior_logit(Some(40.0))
            .with_reject(Some(3.0));
        let checked = CheckedGuidance::check(&left, &hints, &config, 192).unwrap();
        let held = checked.held_out(&left, pad).unwrap();
        let kept = checked.hints.list();
        assert_eq!(held.len(), kept.len());
        let mut seen: Vec<(usize, usize)> = held.iter().map(|o| (o.y - pad.top, o.x)).collect();
        seen.sort();
        let mut want: Vec<(usize, usize)> = kept.iter().map(|q| (q.y, q.x)).collect();
        want.sort();
        assert_eq!(seen, want, "each kept hint once, the dropped outlier not");
        let prior = checked.inputs(&left, pad).unwrap().prior.unwrap();
        for o in &held {
            assert!((o.mu - o.hint).abs() < 1e-3, "{o:?}");
            assert!(o.log_gain <= 40.0 && o.log_gain > 39.0, "{o:?}");
            assert_eq!(o.sigma, prior.sigma_at(o.y * prior.width + o.x));
            assert!([20.0, 50.0].contains(&o.hint), "{o:?}");
        }
        let off = CheckedGuidance::check(&left, &hints, &config.with_prior_logit(None), 192);
        assert!(off.unwrap().held_out(&left, pad).unwrap().is_empty());
    }

    /// `expand_slope_auto`: on a surface whose slope changes (a sine of period 80 px in x), a
    /// plane fitted over more neighbours averages its slope away (over a radius of 16, 24 and
    /// 36 px about 0.85, 0.69 and 0.40 of it), so the held-out hints choose the smallest
    /// candidate; on a plane the largest; a `reject_radius` that is set, or the option off,
    /// keeps the check's radius.
    #[test]
    fn the_slope_radius_is_the_one_that_carries_held_out_hints_best() {
        let (w, h) = (160, 160);
        let left = RgbImage::from_rgb8(w, h, &vec![90u8; 3 * w * h]).unwrap();
        let surface = |f: &dyn Fn(f32) -> f32| {
            let mut hints = SparseHints::empty(w, h);
            for y in (4..h).step_by(8) {
                for x in (4..w).step_by(8) {
                    hints.data[y * w + x] = f(x as f32);
                }
            }
            hints
        };
        let period = 80.0 / std::f32::consts::TAU;
        let wavy = surface(&|x| 40.0 + 5.0 * (x / period).sin());
        let plane = surface(&|x| 30.0 + 0.1 * x);
        // 400 hints on 25,600 px: spacing 8 px, candidates 16, 24 (the check's), 36.
        assert_eq!(adaptive_radius(&wavy), 24);
        let config = GuidanceConfig::new()
            .with_prior_logit(Some(40.0))
            .with_reject(Some(3.0));
        let (slopes, chosen) = slopes_of(&left, &wavy, &config).unwrap();
        assert_eq!(chosen, Some(16));
        assert_eq!(slopes.len(), wavy.count());
        let fixed = slopes_of(
            &left,
            &wavy,
            &config.clone().with_expand_slope_auto(Some(false)),
        );
        let (fixed, none) = fixed.unwrap();
        assert_eq!(none, None);
        assert_ne!(fixed, slopes, "the radius chosen is the one fitted");
        // On a plane the fit is exact but for its ridge term, which more neighbours weaken:
        // the largest radius, as on the planar generated scenes.
        assert_eq!(slopes_of(&left, &plane, &config).unwrap().1, Some(36));
        let set = config.clone().with_reject_radius(Some(24));
        assert_eq!(slopes_of(&left, &wavy, &set).unwrap().1, None);
        // Through the check (which keeps the plane's clean hints as they are), reported.
        let checked = CheckedGuidance::check(&left, &plane, &config, 192).unwrap();
        assert_eq!(checked.report().slope_radius_px, Some(36));
        assert_eq!(checked.rows(0..80).slope_radius, Some(36), "strips keep it");
    }

    /// A declared `guided_area` (the lower half of the scene): the hints above its border are
    /// dropped before the check, no prior, expanded or 1/4 field reaches above it, and below
    /// it the guidance is that of the hints below alone; strips take their rows of it.
    #[test]
    fn a_declared_area_confines_the_guidance() {
        use crate::guidance::patterns::HintRegion;
        let (left, hints) = scene();
        let (w, h) = (left.width, left.height);
        let region: HintRegion = "rows:0.5:1".parse().unwrap();
        let line = (0..h).find(|&y| region.contains(0, y, w, h)).unwrap();
        assert_eq!(line, 14);
        let config = GuidanceConfig::new()
            .with_mode(GuidanceMode::Expand)
            .with_prior_logit(Some(40.0))
            .with_prior_wide_logit(Some(15.0))
            .with_reject(Some(3.0));
        let declared = config.clone().with_guided_area(Some(region));
        let pad = Padding::to_multiple(h, w, 16);
        let checked = CheckedGuidance::check(&left, &hints, &declared, 192).unwrap();
        let below = region.apply(&hints);
        let reference = CheckedGuidance::check(&left, &below, &config, 192).unwrap();
        assert!(checked.hints.data[..line * w].iter().all(|&d| d == 0.0));
        assert_eq!(checked.hints.data, reference.hints.data);
        assert_eq!(checked.slopes, reference.slopes);
        let got = checked.inputs(&left, pad).unwrap();
        let want = reference.inputs(&left, pad).unwrap();
        let (prior, free) = (got.prior.unwrap(), want.prior.unwrap());
        let at = |y: usize, x: usize| (y + pad.top) * prior.width + x;
        let reached_above = (0..line).any(|y| (0..w).any(|x| free.has_prior(at(y, x))));
        assert!(
            reached_above,
            "without the area the expansion reaches above the line"
        );
        for y in 0..h {
            for x in 0..w {
                let i = at(y, x);
                if y < line {
                    assert!(!prior.has_prior(i), "({x}, {y})");
                } else {
                    assert_eq!(prior.has_prior(i), free.has_prior(i), "({x}, {y})");
                    assert_eq!(prior.mu[i], free.mu[i], "({x}, {y})");
                    assert_eq!(prior.log_gain[i], free.log_gain[i], "({x}, {y})");
                }
            }
        }
        let expanded = checked.expand(&left.to_rgb8(), 15.0, 30).unwrap();
        assert!((0..line * w).all(|i| !expanded.in_region(i)));
        assert!((line * w..h * w).any(|i| expanded.in_region(i)));
        // The library's separate entry points confine alike, with or without the prior.
        let want_q = quarter_fields(&left, &checked.hints, &checked.config, pad).unwrap();
        assert_eq!(got.fields, want_q);
        // Without the prior (the paper's volume modes) the 1/4 fields stop at it too: no cell
        // wholly above the line is guided, where without the area some are.
        let no_prior = config.clone().with_prior_logit(Some(0.0));
        let quarter = |c: &GuidanceConfig| {
            let checked = CheckedGuidance::check(&left, &below, c, 192).unwrap();
            checked.inputs(&left, pad).unwrap().fields
        };
        let above = |q: &QuarterFields| {
            let rows = (line + pad.top) / 4;
            q.region[..rows * q.width].iter().any(|&g| g)
        };
        assert!(above(&quarter(&no_prior)));
        assert!(!above(&quarter(&no_prior.with_guided_area(Some(region)))));
        let top = checked.rows(0..line);
        assert_eq!(top.area.map(|a| a.iter().any(|&b| b)), Some(false));
    }

    /// `cfg` must fail validation with an error that names `name` and says `why`.
    fn rejected(cfg: GuidanceConfig, name: &str, why: &str) {
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains(name) && e.contains(why), "{e}");
    }

    #[test]
    fn inputs_equal_the_separate_fields_and_prior_for_every_mode() {
        let (left, hints) = scene();
        let pad = Padding::to_multiple(left.height, left.width, 16);
        for mode in [
            GuidanceMode::None,
            GuidanceMode::Gsm,
            GuidanceMode::Expand,
            GuidanceMode::F,
            GuidanceMode::Fs,
        ] {
            for logit in [None, Some(40.0)] {
                let config = GuidanceConfig::new()
                    .with_mode(mode)
                    .with_prior_logit(logit)
                    .with_reject(Some(3.0));
                let checked = CheckedGuidance::check(&left, &hints, &config, 192).unwrap();
                // The outlier is dropped, the rest kept.
                assert_eq!(checked.given, hints.count(), "{mode:?}");
                assert_eq!(checked.hints.data[9 * 37 + 5], 0.0, "{mode:?}");
                assert_eq!(checked.report().kept, hints.count() - 1, "{mode:?}");
                let got = checked.inputs(&left, pad).unwrap();
                let want_q = quarter_fields(&left, &checked.hints, &checked.config, pad).unwrap();
                let want_p = hint_prior(&left, &checked.hints, &checked.config, pad).unwrap();
                assert_eq!(got.fields, want_q, "{mode:?} {logit:?}");
                assert_eq!(got.prior.is_some(), logit.is_some(), "{mode:?}");
                if let (Some(a), Some(b)) = (&got.prior, &want_p) {
                    assert_eq!(a.dense(0..a.guided_px()), b.dense(0..b.guided_px()));
                    assert_eq!(a.guided_px(), b.guided_px());
                    assert!(a.guided_px() > 0);
                }
            }
        }
    }

    /// `prior_wide_dist` changes the log-odds of the wide layer's own pixels, by its scale
    /// against the distance the expansion gives them, and of no other pixel; unset it is
    /// [`DEFAULT_WIDE_DIST`]; 0 or NaN is an error naming it.
    #[test]
    fn the_wide_layer_takes_its_own_distance_scale() {
        let (left, hints) = scene();
        let pad = Padding::to_multiple(left.height, left.width, 16);
        // Short first arms, so that the wide layer (60 px arms) has pixels of its own.
        let base = GuidanceConfig::new()
            .with_mode(GuidanceMode::None)
            .with_length(1)
            .with_prior_logit(Some(40.0))
            .with_prior_dist(Some(30.0))
            .with_prior_wide_logit(Some(15.0));
        let prior = |cfg: &GuidanceConfig| {
            let checked = CheckedGuidance::check(&left, &hints, cfg, 192).unwrap();
            checked.inputs(&left, pad).unwrap().prior.expect("a prior")
        };
        let same = prior(&base.clone().with_prior_wide_dist(Some(30.0)));
        let unset = prior(&base);
        let default = prior(&base.clone().with_prior_wide_dist(Some(DEFAULT_WIDE_DIST)));
        assert_eq!(unset, default);
        assert_ne!(unset, same);
        let own = prior(&base.clone().with_prior_wide_dist(Some(3.0)));
        let (mut wide_px, mut first_px) = (0, 0);
        for (i, (&a, &b)) in same.log_gain.iter().zip(&own.log_gain).enumerate() {
            assert_eq!(same.mu[i], own.mu[i], "pixel {i}");
            if a == f32::NEG_INFINITY || a > 15.0 {
                // No prior, or the first layer's (log-odds 40): untouched.
                assert_eq!(a, b, "pixel {i}");
                first_px += usize::from(a > 15.0);
                continue;
            }
            // A wide pixel: 15 - d² / 1800 with v = 30, so 15 - d² / 18 with 3.
            let d2 = ((15.0 - a as f64) * 1800.0).round();
            let want = 15.0 - d2 / 18.0;
            assert!(
                (b as f64 - want).abs() < 1e-3,
                "pixel {i}: d² {d2}, {b} against {want}"
            );
            wide_px += usize::from(d2 > 0.0);
        }
        assert!(wide_px > 20 && first_px > 20, "{wide_px} {first_px}");
        for bad in [0.0, -2.0, f64::NAN] {
            rejected(
                base.clone().with_prior_wide_dist(Some(bad)),
                "prior_wide_dist",
                "> 0",
            );
        }
    }

    /// `prior_wide_reach`: with the hints only in the upper half, the wide layer keeps the
    /// pixels within `K q` px of their nearest hint and loses the rest (the lower half's deep
    /// rows); the first layer's pixels and the wide pixels within reach are untouched; 0 is
    /// no limit; `prior_wide_texture` keeps the weakly textured pixels beyond the reach;
    /// strips keep the whole image's reach; negative or NaN is an error naming it.
    #[test]
    fn the_wide_layer_stops_short_of_gaps_in_the_hints() {
        let (left, mut hints) = scene();
        let (w, h) = (hints.width, hints.height);
        hints.data[15 * w..].fill(0.0);
        let pad = Padding::to_multiple(h, w, 16);
        let base = GuidanceConfig::new()
            .with_mode(GuidanceMode::None)
            .with_length(1)
            .with_prior_logit(Some(40.0))
            .with_prior_wide_logit(Some(15.0));
        let run = |k: f64, tex: f64| {
            let cfg = base
                .clone()
                .with_prior_wide_reach(Some(k))
                .with_prior_wide_texture(Some(tex));
            let checked = CheckedGuidance::check(&left, &hints, &cfg, 192).unwrap();
            let prior = checked.inputs(&left, pad).unwrap().prior.expect("a prior");
            (checked, prior)
        };
        let (all_checked, all) = run(0.0, 0.0);
        assert_eq!(all_checked.wide_reach, None, "0: no limit");
        let (checked, cut) = run(2.0, 0.0);
        // Beyond the reach, texture 4 keeps the flat halves and cuts the columns near the
        // colour edge between them (their 7x7 window sees it).
        let (_, gated) = run(2.0, 4.0);
        let tex = texture(&left.to_rgb8(), w, h);
        let mut gated_lost = 0;
        let reach = checked.wide_reach.expect("a reach");
        // Brute force: the distance from each pixel to its nearest hint.
        let pts: Vec<(usize, usize)> = (0..w * h)
            .filter(|&i| hints.data[i] > 0.0)
            .map(|i| (i % w, i / w))
            .collect();
        let (mut kept, mut lost) = (0, 0);
        for y in 0..h {
            for x in 0..w {
                let e2 = pts
                    .iter()
                    .map(|&(a, b)| (x.abs_diff(a).pow(2) + y.abs_diff(b).pow(2)) as f64)
                    .fold(f64::INFINITY, f64::min);
                let i = (y + pad.top) * (w + pad.right) + x;
                let (a, b) = (all.log_gain[i], cut.log_gain[i]);
                let wide = a != f32::NEG_INFINITY && a <= 15.0;
                let g = gated.log_gain[i];
                if wide && e2 > reach * reach {
                    assert_eq!(b, f32::NEG_INFINITY, "({x}, {y}) e² {e2} beyond {reach}");
                    lost += 1;
                    if tex[y * w + x] < 4.0 {
                        assert_eq!((g, gated.mu[i]), (a, all.mu[i]), "({x}, {y}) weak");
                    } else {
                        assert_eq!(g, f32::NEG_INFINITY, "({x}, {y}) textured");
                        gated_lost += 1;
                    }
                } else {
                    assert_eq!(a, g, "({x}, {y})");
                    assert_eq!((a, all.mu[i]), (b, cut.mu[i]), "({x}, {y})");
                    kept += usize::from(wide);
                }
            }
        }
        assert!(lost > 20 && kept > 20, "lost {lost}, kept {kept}");
        assert!(
            gated_lost > 0 && gated_lost < lost / 2,
            "{gated_lost} of {lost}"
        );
        assert!(reach > 1.0 && reach < 10.0, "{reach}");
        assert_eq!(checked.report().wide_reach_px, Some(reach));
        assert_eq!(checked.rows(20..29).wide_reach, Some(reach));
        let unset = base.clone();
        let default = CheckedGuidance::check(&left, &hints, &unset, 192).unwrap();
        assert_eq!(
            default.wide_reach,
            wide_reach(&hints, DEFAULT_WIDE_REACH),
            "unset: the default"
        );
        for bad in [-1.0, f64::NAN] {
            let reach = base.clone().with_prior_wide_reach(Some(bad));
            rejected(reach, "prior_wide_reach", ">= 0");
            let texture = base.clone().with_prior_wide_texture(Some(bad));
            rejected(texture, "prior_wide_texture", ">= 0");
        }
    }

    /// `prior_wide_noise`: with hints noisier than it, the wide layer keeps only the weakly
    /// textured pixels (the flat halves) and loses the textured ones (beside the colour edge);
    /// the first layer is untouched; hints at or below it, 0 and an explicit
    /// `prior_wide_texture` above every pixel's texture change nothing; the report says reach
    /// 0 and strips keep it; negative or NaN is an error naming it.
    #[test]
    fn noisy_hints_keep_the_wide_layer_to_weak_texture() {
        let (left, hints) = scene();
        let (w, h) = (hints.width, hints.height);
        let pad = Padding::to_multiple(h, w, 16);
        let base = GuidanceConfig::new()
            .with_mode(GuidanceMode::None)
            .with_length(1)
            .with_prior_logit(Some(40.0))
            .with_prior_wide_logit(Some(15.0))
            .with_prior_noise(Some(1.5));
        let run = |cfg: GuidanceConfig| {
            let checked = CheckedGuidance::check(&left, &hints, &cfg, 192).unwrap();
            let prior = checked.inputs(&left, pad).unwrap().prior.expect("a prior");
            (checked, prior)
        };
        let (plain_checked, plain) = run(base.clone());
        assert_eq!(plain_checked.wide_reach, None, "unset: never");
        let (checked, noisy) = run(base.clone().with_prior_wide_noise(Some(1.0)));
        assert_eq!(checked.report().wide_reach_px, Some(0.0));
        assert_eq!(checked.rows(9..20).wide_reach, Some(0.0));
        let tex = texture(&left.to_rgb8(), w, h);
        let (mut kept, mut lost) = (0, 0);
        for y in 0..h {
            for x in 0..w {
                let i = (y + pad.top) * (w + pad.right) + x;
                let (a, g) = (plain.log_gain[i], noisy.log_gain[i]);
                let wide = a != f32::NEG_INFINITY && a <= 15.0 && hints.data[y * w + x] == 0.0;
                if wide && tex[y * w + x] >= 4.0 {
                    assert_eq!(g, f32::NEG_INFINITY, "({x}, {y}) textured");
                    lost += 1;
                } else {
                    assert_eq!((g, noisy.mu[i]), (a, plain.mu[i]), "({x}, {y})");
                    kept += usize::from(wide);
                }
            }
        }
        assert!(lost > 5 && kept > 5 * lost, "lost {lost}, kept {kept}");
        for same in [
            base.clone()
                .with_prior_wide_noise(Some(1.0))
                .with_prior_noise(Some(1.0)),
            base.clone().with_prior_wide_noise(Some(0.0)),
            base.clone()
                .with_prior_wide_noise(Some(1.0))
                .with_prior_wide_texture(Some(1e6)),
        ] {
            let (_, p) = run(same.clone());
            assert_eq!(p.log_gain, plain.log_gain, "{same:?}");
            assert_eq!(p.mu, plain.mu);
        }
        for bad in [-1.0, f64::NAN] {
            let cfg = base.clone().with_prior_wide_noise(Some(bad));
            rejected(cfg, "prior_wide_noise", ">= 0");
        }
    }

    /// `prior_noise_weak`: the prior is narrower at the weakly textured pixels (the flat
    /// halves), as wide as before beside the colour edge; 1 is one width everywhere, unset
    /// the default factor 0.707; the values and gains are untouched; negative is an error
    /// naming it.
    #[test]
    fn weakly_textured_pixels_take_a_narrower_prior() {
        let (left, hints) = scene();
        let (w, h) = (hints.width, hints.height);
        let pad = Padding::to_multiple(h, w, 16);
        let base = GuidanceConfig::new()
            .with_mode(GuidanceMode::None)
            .with_prior_logit(Some(40.0))
            .with_prior_width(Some(0.5))
            .with_prior_noise(Some(1.2));
        let run = |cfg: GuidanceConfig| {
            let checked = CheckedGuidance::check(&left, &hints, &cfg, 192).unwrap();
            checked.inputs(&left, pad).unwrap().prior.expect("a prior")
        };
        let plain = run(base.clone().with_prior_noise_weak(Some(1.0)));
        assert!(plain.sigma_px.is_empty(), "1: one width");
        let narrow = run(base.clone().with_prior_noise_weak(Some(0.5)));
        assert_eq!(
            (narrow.mu.clone(), narrow.log_gain.clone()),
            (plain.mu.clone(), plain.log_gain.clone())
        );
        let (wide, thin) = ((0.25f32 + 1.44).sqrt(), (0.25f32 + 0.36).sqrt());
        assert!((plain.sigma - wide).abs() < 1e-6);
        let tex = texture(&left.to_rgb8(), w, h);
        let (mut weak, mut textured) = (0, 0);
        for y in 0..h {
            for x in 0..w {
                let i = (y + pad.top) * (w + pad.right) + x;
                if tex[y * w + x] < WEAK_TEXTURE {
                    assert!((narrow.sigma_at(i) - thin).abs() < 1e-6, "({x}, {y})");
                    weak += 1;
                } else {
                    assert_eq!(narrow.sigma_at(i), plain.sigma, "({x}, {y})");
                    textured += 1;
                }
            }
        }
        assert!(weak > 2 * textured && textured > 0, "{weak} {textured}");
        let default = run(base.clone());
        let i = (3 + pad.top) * (w + pad.right) + 2;
        let expected = (0.25f32 + (0.707f32 * 1.2).powi(2)).sqrt();
        assert!(tex[3 * w + 2] < WEAK_TEXTURE);
        assert!(
            (default.sigma_at(i) - expected).abs() < 1e-6,
            "unset: 0.707"
        );
        rejected(
            base.with_prior_noise_weak(Some(-0.5)),
            "prior_noise_weak",
            ">= 0",
        );
    }

    #[test]
    fn the_check_names_bad_hints_once_and_strips_keep_their_rows() {
        let (left, hints) = scene();
        let config = GuidanceConfig::new().with_mode(GuidanceMode::Fs);
        let small = SparseHints::empty(10, 10);
        let e = CheckedGuidance::check(&left, &small, &config, 192)
            .unwrap_err()
            .to_string();
        assert!(e.contains("10x10") && e.contains("37x29"), "{e}");
        let mut bad = hints.clone();
        bad.data[3] = 500.0;
        let e = CheckedGuidance::check(&left, &bad, &config, 192)
            .unwrap_err()
            .to_string();
        assert!(e.contains("500"), "{e}");
        let checked = CheckedGuidance::check(&left, &hints, &config, 192).unwrap();
        // Without the consistency check every hint is kept and the noise is not estimated.
        assert_eq!(checked.report().kept, hints.count());
        assert_eq!(checked.report().noise_px, None);
        let strip = checked.rows(6..13);
        assert_eq!((strip.hints.width, strip.hints.height), (37, 7));
        assert_eq!(strip.hints.data[..], hints.data[6 * 37..13 * 37]);
        assert_eq!(strip.given, hints.count());
        assert_eq!(
            (checked.wide_reach, strip.wide_reach),
            (None, None),
            "no wide layer"
        );
    }

    /// `expand_slope`: on a slanted plane seen by scan lines 10 px apart, the prior's first
    /// and wide layers (every pixel guided, the same log-odds) and the volume's fields with
    /// and without the prior carry each hint along the plane (within the ridge term's pull),
    /// where the paper's constant value is off by the slope times the offset; strips take
    /// their rows' slopes; unset is the default with the prior on and off without it; -1 and
    /// NaN are errors naming it.
    #[test]
    fn hints_are_carried_along_their_surfaces_slope() {
        let (w, h) = (48, 41);
        let left = RgbImage::from_rgb8(w, h, &vec![90u8; 3 * w * h]).unwrap();
        let plane = |x: usize, y: usize| 30.0 + 0.15 * x as f32 - 0.2 * y as f32;
        let mut hints = SparseHints::empty(w, h);
        for y in (0..h).step_by(10) {
            for x in (0..w).step_by(4) {
                hints.data[y * w + x] = plane(x, y);
            }
        }
        let pad = Padding::to_multiple(h, w, 16);
        let base = GuidanceConfig::new()
            .with_mode(GuidanceMode::Fs)
            .with_length(3)
            .with_prior_logit(Some(40.0))
            .with_prior_wide_logit(Some(15.0));
        let tilted_cfg = base.clone().with_expand_slope(Some(0.5));
        let checked = CheckedGuidance::check(&left, &hints, &tilted_cfg, 192).unwrap();
        assert_eq!(checked.slopes.len(), hints.count());
        let inputs = checked.inputs(&left, pad).unwrap();
        let prior = inputs.prior.expect("a prior");
        let off = base.clone().with_expand_slope(Some(0.0));
        let flat = CheckedGuidance::check(&left, &hints, &off, 192).unwrap();
        assert!(flat.slopes.is_empty(), "0: off");
        // Unset: the default with the prior on, off without it.
        let unset = CheckedGuidance::check(&left, &hints, &base, 192).unwrap();
        let default = base.clone().with_expand_slope(Some(DEFAULT_EXPAND_SLOPE));
        let want = CheckedGuidance::check(&left, &hints, &default, 192).unwrap();
        assert_eq!(unset.slopes, want.slopes);
        assert!(!unset.slopes.is_empty());
        let no_prior = base.clone().with_prior_logit(None);
        let paper = CheckedGuidance::check(&left, &hints, &no_prior, 192).unwrap();
        assert!(paper.slopes.is_empty(), "the paper's modes: off");
        let flat_prior = flat.inputs(&left, pad).unwrap().prior.expect("a prior");
        let (mut worst, mut flat_worst) = (0f32, 0f32);
        for y in 0..h {
            for x in 0..w {
                let i = (y + pad.top) * (w + pad.right) + x;
                assert!(prior.log_gain[i] > f32::NEG_INFINITY, "({x}, {y}) guided");
                worst = worst.max((prior.mu[i] - plane(x, y)).abs());
                flat_worst = flat_worst.max((flat_prior.mu[i] - plane(x, y)).abs());
                assert_eq!(prior.log_gain[i], flat_prior.log_gain[i]);
            }
        }
        // Rows 4-6 of every gap are the wide layer's (the first one's arms are 3 px).
        assert!(worst < 0.2 && flat_worst > 0.9, "{worst} / {flat_worst}");
        // The volume's fields: the tilted expansion downsampled.
        let want = cross_expand_tilted(&left.to_rgb8(), &hints, &checked.slopes, 15.0, 3)
            .unwrap()
            .pad(pad.top, pad.right)
            .downsample(tilted_cfg.downsample_mode())
            .unwrap();
        assert_eq!(inputs.fields, want);
        let without_prior = CheckedGuidance::check(
            &left,
            &hints,
            &tilted_cfg.clone().with_prior_logit(None),
            192,
        )
        .unwrap();
        assert_eq!(without_prior.inputs(&left, pad).unwrap().fields, want);
        // A strip of rows 15..35 holds the hints of rows 20 and 30, with their slopes.
        let strip = checked.rows(15..35);
        let first = hints.data[..20 * w].iter().filter(|&&d| d > 0.0).count();
        assert_eq!(strip.slopes.len(), strip.hints.count());
        // The report counts the hints with a slope: all of them on this plane.
        assert_eq!(checked.report().tilted, Some(hints.count()));
        assert_eq!(flat.report().tilted, None);
        assert_eq!(
            strip.slopes[..],
            checked.slopes[first..first + strip.slopes.len()]
        );
        for bad in [-1.0, f64::NAN] {
            rejected(
                base.clone().with_expand_slope(Some(bad)),
                "expand_slope",
                ">= 0",
            );
        }
    }
}
