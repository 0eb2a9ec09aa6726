//! Hint-consistency check before expansion (beyond the paper): a hint that disagrees with
//! the hints around it on the same surface is dropped before it can be expanded over a whole
//! region.
//!
//! **Decision**: the neighbours of hint `i` are the hints within `radius` px (Chebyshev; by
//! default three mean hint spacings, see `GuidanceConfig::consistent_hints`)
//! whose pixel colour is within the expansion's `tau` of `i`'s (max over R, G, B on 0..255,
//! as the expansion compares colours: the same surface, most likely). With at least
//! `MIN_NEIGHBOURS` of them, `i` is dropped when `|d_i - m| > threshold`, `m` what they
//! predict at `i` (below; at first their median). The median, not the mean, so that one
//! outlier does not make its neighbours look wrong; the decision for each hint uses the
//! original hints, so the order does not matter. A second pass (`reject_passes` 2) judges
//! every hint again by the hints the first let through ([`reject_inconsistent`]).
//!
//! **Decision** (fewer than `MIN_NEIGHBOURS` of the same colour): every hint within the
//! radius judges, whatever its colour. The hint stays when at least `MIN_SUPPORT` of them
//! agree with it (within `threshold + 0.1 px/px x distance`): a correct hint on a small or
//! richly textured surface has its own surface's hints around; an outlier rarely has two by
//! chance. Otherwise it is compared with what they predict, as above. Until this rule such
//! hints were kept unjudged, and on textured surfaces (colours vary more than `tau` over a
//! few px) that was most of them: on generated scenes with slanted layers (`examples/
//! tune_prior.rs --sparse --slant 0.2`, 4 scenes, N(0, 1 px) noise and 10 % outliers) 42 % of
//! the outliers at 0.5 % hints and 20 % at 5 % went through; with the rule 14 % and 5 %,
//! guided EPE 1.49 -> 1.35 (0.5 %), 1.43 -> 1.18 (1 %), 1.44 -> 1.04 (2 %), 1.19 -> 0.88
//! (5 %), while on clean hints it cost 0.811 -> 0.814 (0.5 %) and 0.566 -> 0.586 (1 %), nothing
//! from 2 % on (one support instead of two: half the gain; three: more loss on clean hints).
//!
//! **Decision** (noisy hints, `docs/results/support_nearest_noisy/RULE.md`): where the check's
//! noise estimate is at least [`CLEAN_NOISE_PX`], the check runs again with the supporters
//! looked for among the hint's 6 nearest neighbours of any colour, not all within the radius.
//! Among ~30 hints on several surfaces two agree with a random value by chance: on generated
//! scenes with N(0, 1 px) noise and 10 % outliers at 0.5 % hints 147 of the 152 wrong hints
//! that passed did so by support. Clean hints keep the support anywhere: there the nearest
//! only drops right hints, often a small surface's only one (2.5-3.6 % lost).
//!
//! **Decision** (noisy hints, `docs/results/denoise/RULE.md`): where the check estimates the
//! hints noisy, each kept hint its neighbours judged is drawn halfway to their plane's value
//! at it (`CheckRule::denoise`): one hint's noise averaged with the plane of the ~30 around it.
//! On weakly textured pixels, where stereo is blind, it takes the plane's value
//! (`CheckRule::denoise_weak`, `docs/results/denoise_strength/RULE_weak_width.md`).
//!
//! **Decision** (`ConsistencyFit::Plane`, the default): what `d_i` is compared with is the
//! value at `i` of a plane fitted to the neighbours, not their median. The median is right
//! on a fronto-parallel surface, and on a slanted one when the neighbours lie evenly on both
//! sides of the hint; near a surface's edge, or on a scan line, they lie on one side and the
//! median is off by the slope times half the radius (0.1 px/px over a 40 px radius: 2 px),
//! so correct hints are dropped, most where hints are sparse and the radius is large. The
//! fit is robust in three steps: neighbours within `threshold + 0.5 px/px x distance` of the
//! median (any plausible slope) start it; a least-squares plane through them (its slope
//! pulled towards 0 by a small ridge term, so that neighbours on one line give that line's
//! fit); the neighbours within `threshold` of that plane fit it once more. Fewer than
//! `MIN_NEIGHBOURS` at any step: the median decides, as before.
//!
//! The same neighbourhood and fit give each kept hint the slope of its surface, which the
//! expansion carries it along (`expand_slope`, `hint_slopes`).

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::guidance::hints::{Hint, SparseHints};
use crate::guidance::reach::{texture, WEAK_TEXTURE};
use crate::io::image::RgbImage;

/// Fewest same-colour neighbours a hint needs to be judged.
pub(crate) const MIN_NEIGHBOURS: usize = 3;

/// Hints that must agree with a hint judged by neighbours of any colour for it to stay.
const MIN_SUPPORT: usize = 2;

/// Slope (px per px) allowed between a hint and a neighbour that supports it.
const SUPPORT_SLOPE: f32 = 0.1;

/// Largest disparity slope (px per px) the plane fit's first step allows around the median.
const MAX_SLOPE: f32 = 0.5;

/// Ridge weight on the plane's slope, in px² per neighbour: negligible when the neighbours
/// spread over a few px, decisive along a direction they do not spread in.
const RIDGE: f64 = 4.0;

/// What a hint is compared with: its same-colour neighbours' median, or the value at the
/// hint of a robust plane through them (the default; module doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ConsistencyFit {
    /// The neighbours' median (fronto-parallel surfaces; the first checkpoints' check).
    Median,
    /// A robust plane through the neighbours, evaluated at the hint.
    #[default]
    Plane,
}

impl std::str::FromStr for ConsistencyFit {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "median" => Ok(Self::Median),
            "plane" => Ok(Self::Plane),
            o => Err(Error::invalid(
                "consistency fit",
                format!("'{o}' (expected median or plane)"),
            )),
        }
    }
}

/// A neighbour relative to the hint: (dx, dy, disparity).
type Near = (f32, f32, f32);

/// A plane `a + gx dx + gy dy` of disparity around the hint (which sits at dx = dy = 0).
#[derive(Debug, Clone, Copy)]
struct Plane {
    a: f64,
    gx: f64,
    gy: f64,
}

impl Plane {
    fn at(&self, x: f32, y: f32) -> f32 {
        (self.a + self.gx * x as f64 + self.gy * y as f64) as f32
    }
}

/// Least-squares plane through the points, the slope pulled towards 0 by the ridge term;
/// `None` when the system is singular.
fn plane_fit(points: impl Iterator<Item = Near> + Clone) -> Option<Plane> {
    let (mut n, mut sx, mut sy, mut sd) = (0f64, 0f64, 0f64, 0f64);
    for (x, y, d) in points.clone() {
        n += 1.0;
        sx += x as f64;
        sy += y as f64;
        sd += d as f64;
    }
    let (mx, my, md) = (sx / n, sy / n, sd / n);
    let (mut xx, mut xy, mut yy, mut xd, mut yd) = (0f64, 0f64, 0f64, 0f64, 0f64);
    for (x, y, d) in points {
        let (x, y, d) = (x as f64 - mx, y as f64 - my, d as f64 - md);
        xx += x * x;
        xy += x * y;
        yy += y * y;
        xd += x * d;
        yd += y * d;
    }
    // Centred normal equations of the slope, with the ridge term on its diagonal.
    let (xx, yy) = (xx + RIDGE * n, yy + RIDGE * n);
    let det = xx * yy - xy * xy;
    if !(det.is_finite() && det > 0.0) {
        return None;
    }
    let gx = (xd * yy - yd * xy) / det;
    let gy = (yd * xx - xd * xy) / det;
    // The plane passes through the centroid.
    Some(Plane {
        a: md - gx * mx - gy * my,
        gx,
        gy,
    })
}

/// The value the neighbours predict at the hint (module doc), `None` when they are too few.
fn predicted(near: &mut [Near], threshold: f32, fit: ConsistencyFit) -> Option<f32> {
    if near.len() < MIN_NEIGHBOURS {
        return None;
    }
    let mid = near.len() / 2;
    let median = near
        .select_nth_unstable_by(mid, |a, b| a.2.total_cmp(&b.2))
        .1
         .2;
    if fit == ConsistencyFit::Median {
        return Some(median);
    }
    let start = near
        .iter()
        .copied()
        .filter(|&(x, y, d)| (d - median).abs() <= threshold + MAX_SLOPE * x.abs().max(y.abs()));
    if start.clone().count() < MIN_NEIGHBOURS {
        return Some(median);
    }
    let Some(first) = plane_fit(start) else {
        return Some(median);
    };
    let inliers = near
        .iter()
        .copied()
        .filter(|&(x, y, d)| (d - first.at(x, y)).abs() <= threshold);
    if inliers.clone().count() < MIN_NEIGHBOURS {
        return Some(median);
    }
    Some(plane_fit(inliers).map_or(median, |p| p.at(0.0, 0.0)))
}

/// The hints of an image bucketed in cells of `radius` px, to find each hint's neighbours:
/// the other hints within `radius` px (Chebyshev), split by whether their pixel's colour is
/// within `tau` of the hint's (max over R, G, B on 0..255, as the expansion compares).
struct Neighbourhood<'a> {
    list: &'a [Hint],
    rgb: &'a [u8],
    w: usize,
    radius: usize,
    cell: usize,
    gw: usize,
    gh: usize,
    grid: Vec<Vec<u32>>,
    tau: f32,
}

impl<'a> Neighbourhood<'a> {
    /// `list` the judges (some of `hints.list()`); `rgb` the left image's 8-bit RGB, of the
    /// hints' size (checked by the callers).
    fn new(rgb: &'a [u8], hints: &SparseHints, list: &'a [Hint], radius: usize, tau: f32) -> Self {
        let (w, h) = (hints.width, hints.height);
        let cell = radius.max(1);
        let (gw, gh) = (w.div_ceil(cell), h.div_ceil(cell));
        // The neighbours of a hint lie in the 3x3 cells around its own.
        let mut grid: Vec<Vec<u32>> = vec![Vec::new(); gw * gh];
        for (k, p) in list.iter().enumerate() {
            grid[(p.y / cell) * gw + p.x / cell].push(k as u32);
        }
        Self {
            list,
            rgb,
            w,
            radius,
            cell,
            gw,
            gh,
            grid,
            tau,
        }
    }

    fn colour(&self, x: usize, y: usize) -> [f32; 3] {
        let i = 3 * (y * self.w + x);
        [
            self.rgb[i] as f32,
            self.rgb[i + 1] as f32,
            self.rgb[i + 2] as f32,
        ]
    }

    /// `p`'s neighbours relative to it: those of its colour into `near`, the others into
    /// `other` (both cleared first).
    fn collect(&self, p: &Hint, near: &mut Vec<Near>, other: &mut Vec<Near>) {
        near.clear();
        other.clear();
        let (radius, cell) = (self.radius, self.cell);
        let c = self.colour(p.x, p.y);
        let (cx, cy) = (p.x / cell, p.y / cell);
        for gy in cy.saturating_sub(1)..(cy + 2).min(self.gh) {
            for gx in cx.saturating_sub(1)..(cx + 2).min(self.gw) {
                for &k in &self.grid[gy * self.gw + gx] {
                    let q = self.list[k as usize];
                    if (q.x, q.y) == (p.x, p.y)
                        || q.x.abs_diff(p.x) > radius
                        || q.y.abs_diff(p.y) > radius
                    {
                        continue;
                    }
                    let cq = self.colour(q.x, q.y);
                    let diff = (0..3).map(|i| (cq[i] - c[i]).abs()).fold(0f32, f32::max);
                    let rel = (q.x as f32 - p.x as f32, q.y as f32 - p.y as f32, q.d);
                    if diff <= self.tau {
                        near.push(rel);
                    } else {
                        other.push(rel);
                    }
                }
            }
        }
    }
}

/// Fewest judged hints for a noise estimate.
const MIN_NOISE_SAMPLES: usize = 20;

/// The outcome of the check: the hints that pass, how many were dropped, and an estimate
/// of the kept hints' noise.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckedHints {
    /// The hints that pass.
    pub hints: SparseHints,
    /// How many were dropped.
    pub dropped: usize,
    /// **Decision**: the kept hints' noise in px, `1.4826 x` the median absolute difference
    /// between each judged, kept hint and what its neighbours predict (a robust standard
    /// deviation); `None` with fewer than 20 judged hints. It widens the hint prior
    /// (`GuidanceConfig::prior_params`): clean hints leave it near 0, N(0, 1 px) noise
    /// gives about 1.
    pub noise: Option<f32>,
    /// How many kept hints were drawn towards their neighbours' plane
    /// ([`CheckRule::denoise`]; 0 for clean hints).
    pub drawn: usize,
}

/// Passes of the check where `reject_passes` is unset. **Decision**
/// (`docs/results/check_passes/RULE.md`, fixed before its figures): 1. On the richly textured
/// generated scenes 2 passes gain 1.7 % with N(0, 1 px) + 10 % uniform hints (most of the right
/// hints the first pass drops come back) but lose 0.9 % along 16 scan lines (2.6 % at 10 %),
/// where wrong hints come back with them.
pub(crate) const DEFAULT_PASSES: usize = 1;

/// How many of `near` agree with a hint of disparity `d`: within `threshold` plus
/// `SUPPORT_SLOPE` px/px times their distance (the support rule's test); among the `nearest`
/// closest only, or all of them for 0 or at least their count. Reorders `near`.
fn agreeing(near: &mut [Near], d: f32, threshold: f32, nearest: usize) -> usize {
    let agrees =
        |&(x, y, v): &Near| (v - d).abs() <= threshold + SUPPORT_SLOPE * x.abs().max(y.abs());
    if nearest > 0 && near.len() > nearest {
        let dist2 = |&(x, y, _): &Near| x * x + y * y;
        near.select_nth_unstable_by(nearest - 1, |a, b| dist2(a).total_cmp(&dist2(b)));
        near[..nearest].iter().filter(|q| agrees(q)).count()
    } else {
        near.iter().filter(|q| agrees(q)).count()
    }
}

/// Whether `p` is dropped, and what its neighbours in `around` predict at it when they judge
/// it (the rules of the module doc).
fn verdict(
    around: &Neighbourhood,
    p: &Hint,
    rule: &CheckRule,
    (near, other): &mut (Vec<Near>, Vec<Near>),
) -> (bool, Option<f32>) {
    let (threshold, fit) = (rule.threshold, rule.fit);
    around.collect(p, near, other);
    // How many share its colour, before the others join them.
    let own_colour = near.len();
    if own_colour < MIN_NEIGHBOURS {
        // Too few on the same surface: judged by every hint around (module doc).
        near.extend_from_slice(other);
        // Among the nearest only where `support_nearest` is set.
        if agreeing(near, p.d, threshold, rule.support_nearest) >= MIN_SUPPORT {
            return (false, None);
        }
    }
    match predicted(near, threshold, fit) {
        Some(v)
            if (p.d - v).abs() > threshold
                && rule.rescue_nearest > 0
                && (!rule.rescue_front || p.d > v) =>
        {
            // Clean hints: rescued by their nearest neighbours of any colour
            // ([`CheckRule::rescue_nearest`]); out of the noise estimate like supported ones.
            // The others join once: already there where too few shared its colour.
            if own_colour >= MIN_NEIGHBOURS {
                near.extend_from_slice(other);
            }
            if agreeing(near, p.d, threshold, rule.rescue_nearest) >= MIN_SUPPORT {
                (false, None)
            } else {
                (true, Some(v))
            }
        }
        Some(v) => ((p.d - v).abs() > threshold, Some(v)),
        None => (false, None),
    }
}

/// How the check judges: its threshold (px), neighbourhood radius (px), colour threshold (on
/// 0..255), fit, passes (1 or 2) and where supporters are looked for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CheckRule {
    /// A hint farther than this (px) from what its neighbours predict is dropped.
    pub threshold: f32,
    /// Neighbourhood radius in px (Chebyshev).
    pub radius: usize,
    /// Colour threshold on 0..255: the same surface, most likely.
    pub tau: f32,
    /// What a hint is compared with.
    pub fit: ConsistencyFit,
    /// 1, or 2: every hint judged again by the hints the first pass let through.
    pub passes: usize,
    /// With noisy hints (the estimate of the check with supporters anywhere at least
    /// [`CLEAN_NOISE_PX`]), a hint with too few same-colour neighbours stays when
    /// `MIN_SUPPORT` hints agree with it among its this many nearest neighbours of any colour
    /// (0: all within the radius, whatever the noise). Clean hints are checked as with 0: the
    /// nearest-neighbour support only drops right hints there, often a small surface's only
    /// one (`docs/results/support_nearest/RULE.md`).
    pub support_nearest: usize,
    /// With noisy hints (as for `support_nearest`), each kept hint its neighbours judged
    /// takes `(1 - denoise) d + denoise v`, `v` their plane's value at it (0: its own `d`):
    /// one hint's noise averaged with the ~30 around it. For the hints on textured pixels;
    /// see `denoise_weak`.
    pub denoise: f32,
    /// The same for the hints on weakly textured pixels (7x7 mean |Sobel x| of the grey image
    /// below 4, `guidance::reach`), whoever judged them: where stereo is
    /// blind the drawn value is what the output takes (by default 1, the plane's value).
    pub denoise_weak: f32,
    /// With clean hints (the estimate below [`CLEAN_NOISE_PX`]), a hint its neighbours'
    /// plane would drop stays when `MIN_SUPPORT` of its this many nearest neighbours of any
    /// colour agree with it (0: off): a thin or small surface judged by another surface's
    /// hints of its colour.
    pub rescue_nearest: usize,
    /// The rescue only for hints in front of (above) the plane that would drop them: a
    /// parallax outlier, a farther surface's value beside a depth edge, lies behind it.
    pub rescue_front: bool,
}

impl CheckRule {
    /// The rule of `threshold`, `radius` and `tau` with the defaults: the plane fit, one
    /// pass, supporters among the nearest neighbours for noisy hints.
    pub fn new(threshold: f32, radius: usize, tau: f32) -> Self {
        Self {
            threshold,
            radius,
            tau,
            fit: ConsistencyFit::Plane,
            passes: DEFAULT_PASSES,
            support_nearest: DEFAULT_SUPPORT_NEAREST,
            denoise: DEFAULT_DENOISE,
            denoise_weak: DEFAULT_DENOISE_WEAK,
            rescue_nearest: DEFAULT_RESCUE_NEAREST,
            rescue_front: false,
        }
    }
}

/// How far noisy hints are drawn to their neighbours' plane where `reject_denoise` is unset
/// ([`CheckRule::denoise`]). **Decision** (`docs/results/denoise/RULE.md`, fixed before its
/// figures): 0.5, the even mix, not tuned. On the generated scenes (richly textured, half weakly
/// textured, curved) guided EPE with N(0, 1 px) + 10 % outliers falls to 0.903 / 0.789 / 0.903x
/// (at 10 % hints 0.77 / 0.70 / 0.77x), with N(0, 0.5 px) + 5 % to 0.906 / 0.797 / 0.906x, along
/// 16 scan lines to 0.939 / 0.842 / 0.939x; clean hints are untouched. The noise estimate (the
/// prior's width) stays the hints' own, from before the draw.
pub(crate) const DEFAULT_DENOISE: f32 = 0.5;

/// How far noisy hints on weakly textured pixels are drawn to their neighbours' plane where
/// `reject_denoise_weak` is unset ([`CheckRule::denoise_weak`]). **Decision**
/// (`docs/results/denoise_strength/RULE_weak_width.md`, fixed before its figures, with the
/// narrower prior there, `config::DEFAULT_NOISE_WEAK`): 1, the plane's value. Where stereo is
/// blind the output takes the drawn value, and the plane through the ~30 hints around is far
/// better than one hint; where it sees, the full draw costs (W = 1 everywhere: 1-3 % lost on
/// the richly textured generated scenes, `RULE.md` there). On the half weakly textured
/// generated scenes guided EPE with N(0, 1 px) + 10 % outliers falls to 0.847x (0.928 / 0.847 /
/// 0.766 at 0.5 / 2 / 10 %), with N(0, 0.5 px) + 5 % to 0.876x, along 16 scan lines to 0.899x;
/// on the richly textured ones and with clean hints it stays within 0.03 %.
pub(crate) const DEFAULT_DENOISE_WEAK: f32 = 1.0;

/// Nearest neighbours that can rescue a clean hint where `reject_rescue_nearest` is unset
/// ([`CheckRule::rescue_nearest`]); 0 is off.
pub(crate) const DEFAULT_RESCUE_NEAREST: usize = 0;

/// The factor on the check's noise estimate that gives the prior's noise where the check drew
/// the hints (`prior_noise_drawn` unset): 1, the hints' own noise, as before the draw.
pub(crate) const DEFAULT_NOISE_DRAWN: f64 = 1.0;

/// Hints whose estimated noise (px, [`CheckedHints::noise`]) is below this count as clean:
/// the pin acts on them (`inference::pin`), and the support rule among the nearest
/// neighbours ([`CheckRule::support_nearest`]) does not.
pub const CLEAN_NOISE_PX: f64 = 0.25;

/// Nearest neighbours the support rule looks among where `reject_support_nearest` is unset
/// ([`CheckRule::support_nearest`]); 0 is all within the radius. **Decision**
/// (`docs/results/support_nearest_noisy/RULE.md`, fixed before its figures): 6, the first
/// ring of neighbours of a uniform pattern, not tuned. For every hint
/// (`docs/results/support_nearest/RULE.md`) it gained 3-9 % with noisy hints on the generated
/// scenes and lost 2.5-3.6 % with clean ones, where it only drops right hints; acting on noisy
/// hints only, it gains on two other generated sets (curved, thin structures) 8.7 % / 4.1 % with
/// N(0, 1 px) + 10 % outliers, 2.8 % / 1.5 % with N(0, 0.5 px) + 5 %, 6.7 % / 2.1 % along 16
/// scan lines, and leaves clean hints as they were.
pub(crate) const DEFAULT_SUPPORT_NEAREST: usize = 6;

/// The hints that pass the check of `rule`, how many were dropped and the kept hints' noise.
///
/// With 2 passes every given hint is judged again, by the same rules, by the hints that
/// passed the first pass only: outliers among a hint's neighbours no longer bend its fit or
/// lend support to other outliers, and a right hint the first pass dropped for that reason
/// comes back. The second pass's verdicts and residuals are the result.
pub fn reject_inconsistent(
    left: &RgbImage,
    hints: &SparseHints,
    rule: &CheckRule,
) -> Result<CheckedHints> {
    hints.check_size(left.width, left.height)?;
    if !(1..=2).contains(&rule.passes) {
        return Err(Error::invalid(
            "reject_passes",
            format!("{} (expected 1 or 2)", rule.passes),
        ));
    }
    // The image's colours and the hints' list once, for every run of the check below.
    let (rgb, list) = (left.to_rgb8(), hints.list());
    let anywhere = checked_by(
        (&rgb, &list),
        hints,
        &CheckRule {
            support_nearest: 0,
            rescue_nearest: 0,
            ..*rule
        },
    );
    let noisy = anywhere
        .0
        .noise
        .is_some_and(|n| f64::from(n) >= CLEAN_NOISE_PX);
    let (mut out, predictions) = if rule.support_nearest > 0 && noisy {
        checked_by(
            (&rgb, &list),
            hints,
            &CheckRule {
                rescue_nearest: 0,
                ..*rule
            },
        )
    } else if rule.rescue_nearest > 0 && !noisy {
        checked_by(
            (&rgb, &list),
            hints,
            &CheckRule {
                support_nearest: 0,
                ..*rule
            },
        )
    } else {
        anywhere
    };
    if noisy {
        // Towards the neighbours' plane (`denoise`, `denoise_weak`), within the given
        // hints' range.
        let top = hints.data.iter().copied().fold(0f32, f32::max);
        let w = hints.width;
        // The texture only where weakly textured hints are drawn apart.
        let weak =
            (rule.denoise_weak != rule.denoise).then(|| texture(&rgb, hints.width, hints.height));
        for (p, v) in list.iter().zip(&predictions) {
            let i = p.y * w + p.x;
            let Some(v) = v.filter(|_| out.hints.data[i] > 0.0) else {
                continue;
            };
            let weight = if weak.as_ref().is_some_and(|t| t[i] < WEAK_TEXTURE) {
                rule.denoise_weak
            } else {
                rule.denoise
            };
            let mixed = (1.0 - weight) * p.d + weight * v;
            if weight > 0.0 && mixed > 0.0 {
                out.hints.data[i] = mixed.min(top);
                out.drawn += 1;
            }
        }
    }
    Ok(out)
}

/// The check of `rule` as it stands (no gate on the noise), on validated inputs (`rgb` the
/// left image's 8-bit RGB, `list` = `hints.list()`), with what the neighbours predict at each
/// hint they judged (in `list` order).
fn checked_by(
    (rgb, list): (&[u8], &[Hint]),
    hints: &SparseHints,
    rule: &CheckRule,
) -> (CheckedHints, Vec<Option<f32>>) {
    let (radius, tau, passes) = (rule.radius, rule.tau, rule.passes);
    // Per hint: dropped, and the judges' prediction when judged.
    let judged_by = |judges: &[Hint]| -> Vec<(bool, Option<f32>)> {
        let around = Neighbourhood::new(rgb, hints, judges, radius, tau);
        list.par_iter()
            .map_init(
                || (Vec::new(), Vec::new()),
                |scratch, p| verdict(&around, p, rule, scratch),
            )
            .collect()
    };
    let mut verdicts = judged_by(list);
    if passes == 2 {
        let kept: Vec<Hint> = list
            .iter()
            .zip(&verdicts)
            .filter(|(_, v)| !v.0)
            .map(|(p, _)| *p)
            .collect();
        verdicts = judged_by(&kept);
    }
    let w = hints.width;
    let mut out = hints.clone();
    let mut dropped = 0;
    let mut residuals = Vec::new();
    for (p, &(drop, prediction)) in list.iter().zip(&verdicts) {
        if drop {
            out.data[p.y * w + p.x] = 0.0;
            dropped += 1;
        } else if let Some(v) = prediction {
            residuals.push((p.d - v).abs());
        }
    }
    let noise = (residuals.len() >= MIN_NOISE_SAMPLES).then(|| {
        let mid = residuals.len() / 2;
        1.4826 * *residuals.select_nth_unstable_by(mid, f32::total_cmp).1
    });
    let predictions = verdicts.into_iter().map(|(_, v)| v).collect();
    (
        CheckedHints {
            hints: out,
            dropped,
            noise,
            drawn: 0,
        },
        predictions,
    )
}

/// The disparity slope `(gx, gy)` (px per px along x and along y) of the surface under each
/// hint, in `hints.list()` order: what the tilted expansion carries a hint along
/// (`GuidanceConfig::expand_slope`; `expansion::cross_expand_tilted`).
///
/// **Decision**: the check's robust plane, through the hint and its same-colour neighbours
/// within `radius` px (`tau` on 0..255): those within `threshold + 0.5 px/px x distance` of
/// the hint's value start it, those within `threshold` of that first plane fit it again, the
/// hint itself in both. Only the slope is used, anchored at the hint's own value (a kept hint
/// is trusted at its pixel). Fewer than [`MIN_NEIGHBOURS`] neighbours at either step, or a
/// singular fit: slope 0, the paper's constant value. Same colour only, unlike the check's
/// fallback: a slope taken across a colour edge would carry one surface's tilt onto another.
/// The ridge term keeps the slope at 0 along a direction the neighbours do not spread in (one
/// scan line). A slope steeper than `max_slope` is scaled down to it.
pub(crate) fn hint_slopes(
    left: &RgbImage,
    hints: &SparseHints,
    radius: usize,
    tau: f32,
    threshold: f32,
    max_slope: f32,
) -> Result<Vec<(f32, f32)>> {
    hints.check_size(left.width, left.height)?;
    let (rgb, list) = (left.to_rgb8(), hints.list());
    let around = Neighbourhood::new(&rgb, hints, &list, radius, tau);
    Ok(list
        .par_iter()
        .map_init(
            || (Vec::new(), Vec::new()),
            |(near, other): &mut (Vec<Near>, Vec<Near>), p| {
                around.collect(p, near, other);
                near.retain(|&(x, y, d)| {
                    (d - p.d).abs() <= threshold + MAX_SLOPE * x.abs().max(y.abs())
                });
                if near.len() < MIN_NEIGHBOURS {
                    return (0.0, 0.0);
                }
                near.push((0.0, 0.0, p.d));
                let Some(first) = plane_fit(near.iter().copied()) else {
                    return (0.0, 0.0);
                };
                near.retain(|&(x, y, d)| (d - first.at(x, y)).abs() <= threshold);
                if near.len() <= MIN_NEIGHBOURS {
                    return (0.0, 0.0);
                }
                let Some(plane) = plane_fit(near.iter().copied()) else {
                    return (0.0, 0.0);
                };
                let norm = plane.gx.hypot(plane.gy) as f32;
                let k = if norm > max_slope {
                    max_slope / norm
                } else {
                    1.0
                };
                (k * plane.gx as f32, k * plane.gy as f32)
            },
        )
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The check with `fit` and the default rule otherwise: threshold 3 px, `radius`, tau 15.
    fn check_fit(
        img: &RgbImage,
        hints: &SparseHints,
        fit: ConsistencyFit,
        radius: usize,
    ) -> CheckedHints {
        let rule = CheckRule {
            fit,
            ..CheckRule::new(3.0, radius, 15.0)
        };
        reject_inconsistent(img, hints, &rule).unwrap()
    }

    /// Two surfaces side by side (grey 60 at 20 px, grey 200 at 50 px, a slant on the
    /// left one), hints every 3 px.
    fn scene() -> (RgbImage, SparseHints) {
        let (w, h) = (60, 30);
        let mut data = Vec::with_capacity(3 * w * h);
        let mut hints = SparseHints::empty(w, h);
        for y in 0..h {
            for x in 0..w {
                let v: u8 = if x < 30 { 60 } else { 200 };
                data.extend([v, v, v]);
                if x % 3 == 0 && y % 3 == 0 {
                    hints.data[y * w + x] = if x < 30 { 20.0 + 0.2 * x as f32 } else { 50.0 };
                }
            }
        }
        (RgbImage::from_rgb8(w, h, &data).unwrap(), hints)
    }

    /// A richly textured surface at 20 px (every pixel its own grey: few hints share a
    /// colour, so most are judged by all around and the support rule decides) but for its
    /// first `flat` columns (one grey), a hint every 3 px, off by up to `noise` px; the same
    /// with 40 % of them outliers (25-45 px), and which those are.
    fn textured_with_outliers(
        flat: usize,
        noise: f32,
    ) -> (RgbImage, SparseHints, SparseHints, Vec<bool>) {
        let (w, h) = (60, 30);
        let mut rng = crate::rng::SplitMix64(11);
        let grey: Vec<u8> = (0..w * h)
            .flat_map(|i| {
                let g = (rng.next_u64() % 256) as u8;
                [if i % w < flat { 128 } else { g }; 3]
            })
            .collect();
        let img = RgbImage::from_rgb8(w, h, &grey).unwrap();
        let mut clean = SparseHints::empty(w, h);
        for y in (0..h).step_by(3) {
            for x in (0..w).step_by(3) {
                let off = if noise > 0.0 {
                    noise * (2.0 * (rng.next_u64() % 1001) as f32 / 1000.0 - 1.0)
                } else {
                    0.0
                };
                clean.data[y * w + x] = 20.0 + off;
            }
        }
        let mut hints = clean.clone();
        let mut wrong = vec![false; hints.data.len()];
        for (i, d) in hints.data.iter_mut().enumerate() {
            if *d > 0.0 && rng.next_u64() % 10 < 4 {
                *d = 25.0 + (rng.next_u64() % 20) as f32;
                wrong[i] = true;
            }
        }
        (img, clean, hints, wrong)
    }

    /// Wrong hints the check of `rule` keeps and right ones it drops.
    fn audit(
        img: &RgbImage,
        hints: &SparseHints,
        wrong: &[bool],
        rule: &CheckRule,
    ) -> (usize, usize) {
        let c = reject_inconsistent(img, hints, rule).unwrap();
        let kept = |i: usize| c.hints.data[i] > 0.0;
        let given = (0..hints.data.len()).filter(|&i| hints.data[i] > 0.0);
        let wrong_kept = given.clone().filter(|&i| wrong[i] && kept(i)).count();
        let right_dropped = given.filter(|&i| !wrong[i] && !kept(i)).count();
        (wrong_kept, right_dropped)
    }

    /// A second pass judges every hint by the hints the first let through: on the textured
    /// surface with 40 % outliers it keeps at most as many outliers and gives back right hints
    /// the first pass dropped because the outliers around them bent their fit; without
    /// outliers both passes agree; 0 or 3 passes are an error naming the setting.
    #[test]
    fn a_second_pass_judges_by_the_hints_that_passed() {
        let (img, clean, hints, wrong) = textured_with_outliers(0, 0.0);
        let audit = |passes: usize| {
            let rule = CheckRule {
                passes,
                ..CheckRule::new(3.0, 8, 15.0)
            };
            audit(&img, &hints, &wrong, &rule)
        };
        let (one, two) = (audit(1), audit(2));
        // Measured: one pass keeps 42 of the 80 outliers and drops 20 right hints, two 38 and 2.
        assert!(two.0 <= one.0 && two.1 < one.1, "one {one:?}, two {two:?}");
        for fit in [ConsistencyFit::Median, ConsistencyFit::Plane] {
            let a = check_fit(&img, &clean, fit, 8);
            let b = reject_inconsistent(
                &img,
                &clean,
                &CheckRule {
                    fit,
                    passes: 2,
                    ..CheckRule::new(3.0, 8, 15.0)
                },
            )
            .unwrap();
            assert_eq!(a, b);
        }
        for bad in [0, 3] {
            let e = reject_inconsistent(
                &img,
                &hints,
                &CheckRule {
                    passes: bad,
                    ..CheckRule::new(3.0, 8, 15.0)
                },
            )
            .unwrap_err()
            .to_string();
            assert!(e.contains("reject_passes") && e.contains("1 or 2"), "{e}");
        }
    }

    /// Supporters among the nearest neighbours only, for noisy hints: on the textured surface
    /// with 40 % outliers and the right hints off by up to 1 px (the check estimates them
    /// noisy), K = 6 keeps under half the outliers that supporters anywhere within the radius
    /// keep and drops at most a few more right hints; K above the neighbours' count is all of
    /// them; clean hints (the same scene, exact right hints: estimate below 0.25 px) are
    /// checked as with supporters anywhere.
    #[test]
    fn support_is_looked_for_among_the_nearest_neighbours() {
        let (img, _, hints, wrong) = textured_with_outliers(20, 1.0);
        let rule = |k: usize| CheckRule {
            support_nearest: k,
            ..CheckRule::new(3.0, 8, 15.0)
        };
        let (all, near) = (
            audit(&img, &hints, &wrong, &rule(0)),
            audit(&img, &hints, &wrong, &rule(6)),
        );
        // Measured: supporters anywhere keep 31 of the 80 outliers and drop 19 right hints;
        // among the 6 nearest 13 and 20.
        assert!(
            2 * near.0 < all.0 && near.1 <= all.1 + 5,
            "all {all:?}, nearest {near:?}"
        );
        let check = |h: &SparseHints, k: usize| reject_inconsistent(&img, h, &rule(k)).unwrap();
        let noise = check(&hints, 0).noise.expect("an estimate");
        assert!(f64::from(noise) >= CLEAN_NOISE_PX, "{noise}");
        assert_eq!(check(&hints, 1000), check(&hints, 0));
        let (img, _, exact, _) = textured_with_outliers(20, 0.0);
        let check = |k: usize| reject_inconsistent(&img, &exact, &rule(k)).unwrap();
        let noise = check(0).noise.expect("an estimate");
        assert!(f64::from(noise) < CLEAN_NOISE_PX, "{noise}");
        assert_eq!(check(6), check(0));
    }

    /// Noisy hints drawn halfway to their neighbours' plane: on one flat grey surface at 20 px
    /// with every hint off by up to 1 px (the check estimates them noisy), W = 0.5 brings them
    /// closer to the truth on average (each judged one to `(d + v) / 2`); exact hints change
    /// nothing; W outside 0..1 is an error naming it.
    #[test]
    fn noisy_hints_are_drawn_towards_their_neighbours_plane() {
        let (w, h) = (40, 30);
        let img = RgbImage::from_rgb8(w, h, &vec![90; 3 * w * h]).unwrap();
        let mut rng = crate::rng::SplitMix64(5);
        let (mut exact, mut noisy) = (SparseHints::empty(w, h), SparseHints::empty(w, h));
        for y in (1..h).step_by(3) {
            for x in (1..w).step_by(3) {
                exact.data[y * w + x] = 20.0;
                noisy.data[y * w + x] = 20.0 + 2.0 * (rng.next_u64() % 1001) as f32 / 1000.0 - 1.0;
            }
        }
        let rule = |d: f32| CheckRule {
            denoise: d,
            denoise_weak: d,
            ..CheckRule::new(3.0, 8, 15.0)
        };
        let check = |h: &SparseHints, d: f32| reject_inconsistent(&img, h, &rule(d)).unwrap();
        let err = |c: &CheckedHints| {
            let kept: Vec<f32> = c.hints.data.iter().copied().filter(|&d| d > 0.0).collect();
            kept.iter().map(|d| (d - 20.0).abs()).sum::<f32>() / kept.len() as f32
        };
        let (plain, drawn) = (check(&noisy, 0.0), check(&noisy, 0.5));
        assert!(f64::from(plain.noise.unwrap()) >= CLEAN_NOISE_PX);
        assert_eq!(
            plain.hints.count(),
            drawn.hints.count(),
            "the same hints kept"
        );
        assert!(
            err(&drawn) < 0.75 * err(&plain),
            "{} {}",
            err(&drawn),
            err(&plain)
        );
        // Most hints were judged, and moved.
        let moved = (0..w * h)
            .filter(|&i| drawn.hints.data[i] != plain.hints.data[i])
            .count();
        assert!(moved > plain.hints.count() / 2, "{moved}");
        assert_eq!(check(&exact, 0.5), check(&exact, 0.0), "clean: untouched");
        for bad in [-0.1, 1.5, f64::NAN] {
            let e = crate::guidance::GuidanceConfig::new()
                .with_reject_denoise(Some(bad))
                .validate()
                .unwrap_err()
                .to_string();
            assert!(e.contains("reject_denoise"), "{e}");
        }
    }

    /// Hints on weakly textured pixels take `denoise_weak`, the others `denoise`: on an image
    /// whose left half is one grey and whose right half alternates two black and two white
    /// columns (texture far above 4).
    #[test]
    fn the_draw_follows_the_texture() {
        let (w, h) = (48, 30);
        let mut rgb = vec![90u8; 3 * w * h];
        for y in 0..h {
            for x in w / 2..w {
                let v = if x % 4 < 2 { 0 } else { 255 };
                rgb[3 * (y * w + x)..3 * (y * w + x) + 3].copy_from_slice(&[v; 3]);
            }
        }
        let halves = RgbImage::from_rgb8(w, h, &rgb).unwrap();
        let mut rng = crate::rng::SplitMix64(8);
        let mut noisy = SparseHints::empty(w, h);
        for y in (1..h).step_by(2) {
            for x in (1..w).step_by(2) {
                noisy.data[y * w + x] = 20.0 + 2.0 * (rng.next_u64() % 1001) as f32 / 1000.0 - 1.0;
            }
        }
        let rule = |d: f32, weak: f32| CheckRule {
            denoise: d,
            denoise_weak: weak,
            ..CheckRule::new(3.0, 6, 15.0)
        };
        let moved = |img: &RgbImage, r: CheckRule| {
            let c = reject_inconsistent(img, &noisy, &r).unwrap();
            let moved: Vec<usize> = (0..w * h)
                .filter(|&i| c.hints.data[i] != noisy.data[i])
                .collect();
            assert_eq!(moved.len(), c.drawn, "drawn counts the moved hints");
            // The left half's last 3 columns see the stripes in their 7x7 window: left out.
            let left = moved.iter().filter(|&&i| i % w < w / 2 - 3).count();
            let right = moved.iter().filter(|&&i| i % w >= w / 2).count();
            (left, right)
        };
        let per_half = (w / 2 / 2) * (h / 2);
        let (left, right) = moved(&halves, rule(0.0, 1.0));
        assert!(
            left > per_half / 2 && right == 0,
            "weak only: {left} {right}"
        );
        let (left, right) = moved(&halves, rule(0.5, 0.0));
        assert!(
            left == 0 && right > per_half / 2,
            "textured only: {left} {right}"
        );

        for (name, cfg) in [
            (
                "reject_denoise",
                crate::guidance::GuidanceConfig::new().with_reject_denoise(Some(1.5)),
            ),
            (
                "reject_denoise_weak",
                crate::guidance::GuidanceConfig::new().with_reject_denoise_weak(Some(-0.5)),
            ),
        ] {
            let e = cfg.validate().unwrap_err().to_string();
            assert!(e.contains(name) && e.contains("0 to 1"), "{e}");
        }
    }

    /// `rescue_nearest`: a hint with no neighbour of its own colour is judged by the others
    /// once; the one among them that agrees with it is one supporter, not two, and does not
    /// rescue it (as it did not keep it).
    #[test]
    fn a_hint_without_same_colour_neighbours_is_not_rescued_by_one_neighbour_twice() {
        let (w, h) = (40, 40);
        let (px, py) = (20, 20);
        let mut rgb = vec![90u8; 3 * w * h];
        rgb[3 * (py * w + px)..3 * (py * w + px) + 3].fill(200);
        let img = RgbImage::from_rgb8(w, h, &rgb).unwrap();
        let mut hints = SparseHints::empty(w, h);
        for y in (2..h).step_by(4) {
            for x in (2..w).step_by(4) {
                hints.data[y * w + x] = 20.0;
            }
        }
        hints.data[py * w + px] = 40.0;
        // Its nearest neighbour, of the background's colour, agrees with it.
        hints.data[py * w + px + 1] = 40.0;
        let rule = CheckRule {
            rescue_nearest: 6,
            ..CheckRule::new(3.0, 8, 15.0)
        };
        let checked = reject_inconsistent(&img, &hints, &rule).unwrap();
        assert!(f64::from(checked.noise.unwrap()) < CLEAN_NOISE_PX);
        assert_eq!(
            checked.hints.data[py * w + px],
            0.0,
            "one supporter does not rescue"
        );
        assert_eq!(checked.hints.data[(py - 2) * w + px + 2], 20.0);
    }

    /// `rescue_nearest`: exact hints on a thin bar of the background's colour (its same-colour
    /// judges are the background's) are dropped by the plane and rescued by the bar's own
    /// hints beside them; a lone outlier is not; noisy hints are checked as without it. With
    /// `rescue_front` a second bar behind the background (as parallax outliers lie) is not
    /// rescued, the bar in front still is.
    #[test]
    fn clean_hints_on_a_thin_bar_are_rescued_by_their_nearest_neighbours() {
        let (w, h) = (44, 40);
        let img = RgbImage::from_rgb8(w, h, &vec![90; 3 * w * h]).unwrap();
        let mut hints = SparseHints::empty(w, h);
        for y in (1..h).step_by(4) {
            for x in (1..w).step_by(4).filter(|&x| x.abs_diff(21) > 2) {
                hints.data[y * w + x] = 20.0;
            }
        }
        for y in (0..h).step_by(2) {
            hints.data[y * w + 21] = 40.0;
        }
        hints.data[9 * w + 5] = 60.0;
        let behind = |hints: &mut SparseHints| {
            for y in (0..h).step_by(2) {
                hints.data[y * w + 31] = 10.0;
            }
        };
        let rule = |k: usize| CheckRule {
            rescue_nearest: k,
            ..CheckRule::new(3.0, 8, 15.0)
        };
        let column =
            |c: &CheckedHints, x: usize| (0..h).filter(|&y| c.hints.data[y * w + x] > 0.0).count();
        let bar = |c: &CheckedHints| column(c, 21);
        let (plain, rescued) = (
            reject_inconsistent(&img, &hints, &rule(0)).unwrap(),
            reject_inconsistent(&img, &hints, &rule(6)).unwrap(),
        );
        assert!(f64::from(plain.noise.unwrap()) < CLEAN_NOISE_PX);
        assert!(
            bar(&plain) < h / 4,
            "the plane drops the bar: {}",
            bar(&plain)
        );
        assert_eq!(bar(&rescued), h / 2, "every bar hint rescued");
        assert_eq!(
            rescued.hints.data[9 * w + 5],
            0.0,
            "the lone outlier still goes"
        );
        assert_eq!(rescued.hints.count(), hints.count() - 1);
        let mut both = hints.clone();
        behind(&mut both);
        let plain = reject_inconsistent(&img, &both, &rule(0)).unwrap();
        assert!(column(&plain, 31) < h / 4, "{}", column(&plain, 31));
        let all = reject_inconsistent(&img, &both, &rule(6)).unwrap();
        assert_eq!((bar(&all), column(&all, 31)), (h / 2, h / 2));
        let front = CheckRule {
            rescue_front: true,
            ..rule(6)
        };
        let front = reject_inconsistent(&img, &both, &front).unwrap();
        assert_eq!(bar(&front), h / 2, "in front: rescued");
        assert_eq!(column(&front, 31), column(&plain, 31), "behind: as without");
        // Noisy hints: as without it.
        let mut rng = crate::rng::SplitMix64(3);
        let mut noisy = hints.clone();
        for d in noisy.data.iter_mut().filter(|d| **d > 0.0) {
            *d += 2.0 * (rng.next_u64() % 1001) as f32 / 1000.0 - 1.0;
        }
        assert_eq!(
            reject_inconsistent(&img, &noisy, &rule(6)).unwrap(),
            reject_inconsistent(&img, &noisy, &rule(0)).unwrap()
        );
    }

    #[test]
    fn outliers_go_edges_and_slants_stay() {
        for fit in [ConsistencyFit::Median, ConsistencyFit::Plane] {
            let (img, mut hints) = scene();
            // A gross outlier on each surface, and a left-surface hint next to the edge with
            // the right surface's value (what LiDAR parallax does).
            hints.data[9 * 60 + 9] = 80.0;
            hints.data[12 * 60 + 45] = 5.0;
            hints.data[15 * 60 + 27] = 50.0;
            let CheckedHints {
                hints: kept,
                dropped,
                ..
            } = check_fit(&img, &hints, fit, 8);
            assert_eq!(dropped, 3, "{fit:?}: exactly the three wrong hints");
            for i in [9 * 60 + 9, 12 * 60 + 45, 15 * 60 + 27] {
                assert_eq!(kept.data[i], 0.0, "{fit:?}: hint {i} kept");
            }
            // Everything else stays, the slant (0.2 px a pixel, 1.6 px over the radius) and
            // the hints on both sides of the edge included.
            assert_eq!(kept.count(), hints.count() - 3);
        }
    }

    /// A steep slant (0.25 px a pixel along x) judged over a large radius: the median
    /// drops correct hints near the surface's ends, where the neighbours lie on one side;
    /// the plane keeps every correct hint and still drops the outliers, also on a single
    /// scan line (neighbours along one row only).
    #[test]
    fn the_plane_keeps_slanted_surfaces_and_drops_outliers() {
        let (w, h) = (80, 40);
        let img = RgbImage::from_rgb8(w, h, &vec![90u8; 3 * w * h]).unwrap();
        let mut hints = SparseHints::empty(w, h);
        for y in (0..h).step_by(4) {
            for x in (0..w).step_by(4) {
                hints.data[y * w + x] = 10.0 + 0.25 * x as f32 + 0.05 * y as f32;
            }
        }
        let outliers = [8 * w + 40, 20 * w + 4, 36 * w + 76];
        for &i in &outliers {
            hints.data[i] += 12.0;
        }
        let CheckedHints {
            hints: median,
            dropped: dropped_median,
            ..
        } = check_fit(&img, &hints, ConsistencyFit::Median, 24);
        let CheckedHints {
            hints: plane,
            dropped: dropped_plane,
            ..
        } = reject_inconsistent(&img, &hints, &CheckRule::new(3.0, 24, 15.0)).unwrap();
        assert_eq!(dropped_plane, 3, "the plane drops exactly the outliers");
        for &i in &outliers {
            assert_eq!(plane.data[i], 0.0);
        }
        assert!(
            dropped_median > 10,
            "the median drops correct hints too ({dropped_median})"
        );
        assert!(median.count() < plane.count());

        // One scan line: the slope along y cannot be seen, the ridge keeps it at 0.
        let mut line = SparseHints::empty(w, h);
        for x in (0..w).step_by(2) {
            line.data[20 * w + x] = 10.0 + 0.25 * x as f32;
        }
        line.data[20 * w + 2] = 40.0;
        let CheckedHints {
            hints: kept,
            dropped,
            ..
        } = reject_inconsistent(&img, &line, &CheckRule::new(3.0, 24, 15.0)).unwrap();
        assert_eq!((dropped, kept.data[20 * w + 2]), (1, 0.0));
    }

    /// A richly textured surface (no two hints share a colour within tau): every hint is
    /// judged by the hints around, whatever their colour. An outlier goes; a small object of
    /// three hints in front stays, each supported by the other two; a hint alone on its own
    /// small object goes (nothing supports it).
    #[test]
    fn hints_without_same_colour_neighbours_are_judged_by_all_around() {
        let (w, h) = (60, 40);
        let mut hints = SparseHints::empty(w, h);
        let mut put = |x: usize, y: usize, d: f32| hints.data[y * w + x] = d;
        for y in (2..h).step_by(6) {
            for x in (2..w).step_by(6) {
                put(x, y, 30.0 + 0.05 * x as f32);
            }
        }
        put(32, 14, 75.0); // an outlier
        for (x, y) in [(20, 20), (23, 21), (21, 23)] {
            put(x, y, 60.0); // a small object in front
        }
        put(44, 30, 50.0); // alone on its object
                           // Each hint pixel its own colour, 20 grey levels or more from every other one: no
                           // same-colour neighbours, the fallback is what is tested.
        let mut data = vec![128u8; 3 * w * h];
        for (k, p) in hints.list().iter().enumerate() {
            let i = 3 * (p.y * w + p.x);
            data[i] = (20 * (k % 12)) as u8;
            data[i + 1] = (20 * (k / 12 % 12)) as u8;
        }
        let img = RgbImage::from_rgb8(w, h, &data).unwrap();
        for fit in [ConsistencyFit::Median, ConsistencyFit::Plane] {
            let CheckedHints {
                hints: kept,
                dropped,
                ..
            } = check_fit(&img, &hints, fit, 12);
            assert_eq!(kept.data[14 * w + 32], 0.0, "{fit:?}: the outlier stayed");
            assert_eq!(kept.data[30 * w + 44], 0.0, "{fit:?}: the lone hint stayed");
            for (x, y) in [(20, 20), (23, 21), (21, 23)] {
                assert_eq!(
                    kept.data[y * w + x],
                    60.0,
                    "{fit:?}: object hint ({x}, {y})"
                );
            }
            assert_eq!(dropped, 2, "{fit:?}: only those two");
        }
    }

    /// The noise estimate: near 0 for exact hints on a slanted plane, near sigma for
    /// N(0, sigma) noise (Box-Muller from the seeded generator), none with too few hints.
    #[test]
    fn the_kept_hints_noise_is_estimated() {
        let (w, h) = (120, 80);
        let img = RgbImage::from_rgb8(w, h, &vec![100u8; 3 * w * h]).unwrap();
        let mut rng = crate::rng::SplitMix64(7);
        let mut normal = || {
            let (u1, u2) = (crate::rng::unit(&mut rng), crate::rng::unit(&mut rng));
            ((-2.0 * (1.0 - u1).ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
        };
        for sigma in [0.0f32, 0.5, 1.0] {
            let mut hints = SparseHints::empty(w, h);
            for y in (0..h).step_by(5) {
                for x in (0..w).step_by(5) {
                    hints.data[y * w + x] =
                        20.0 + 0.1 * x as f32 + 0.05 * y as f32 + sigma * normal();
                }
            }
            let c = reject_inconsistent(&img, &hints, &CheckRule::new(3.0, 15, 15.0)).unwrap();
            let noise = c.noise.expect("384 hints judged");
            // The neighbours' own noise adds to the spread a little (their plane is fitted).
            assert!(
                (noise - sigma).abs() <= 0.15 * sigma + 0.02,
                "sigma {sigma}: estimated {noise}"
            );
        }
        let mut few = SparseHints::empty(w, h);
        for x in (0..60).step_by(5) {
            few.data[10 * w + x] = 30.0;
        }
        let c = reject_inconsistent(&img, &few, &CheckRule::new(3.0, 15, 15.0)).unwrap();
        assert_eq!(c.noise, None, "12 hints: too few for an estimate");
    }

    #[test]
    fn lonely_hints_are_kept() {
        let (img, _) = scene();
        let mut hints = SparseHints::empty(60, 30);
        hints.data[5 * 60 + 5] = 20.0;
        hints.data[5 * 60 + 8] = 90.0;
        for fit in [ConsistencyFit::Median, ConsistencyFit::Plane] {
            let CheckedHints {
                hints: kept,
                dropped,
                ..
            } = check_fit(&img, &hints, fit, 8);
            assert_eq!((dropped, &kept), (0, &hints));
        }
    }

    #[test]
    fn the_fit_parses() {
        assert_eq!(
            "plane".parse::<ConsistencyFit>().unwrap(),
            ConsistencyFit::Plane
        );
        assert_eq!(
            "median".parse::<ConsistencyFit>().unwrap(),
            ConsistencyFit::Median
        );
        let e = "mean".parse::<ConsistencyFit>().unwrap_err().to_string();
        assert!(e.contains("'mean'") && e.contains("median or plane"), "{e}");
    }

    /// The slopes the tilted expansion carries hints along: on a plane seen by scan lines
    /// (rows 12 px apart, a hint every 3 px) every hint gets the plane's slope (less the
    /// ridge term's pull towards 0); on one scan
    /// line the ridge keeps the slope across it at 0; beside a colour edge a hint takes its
    /// own surface's slope, not the other's; a slope above the limit is scaled down to it in
    /// the same direction; a hint without three same-colour neighbours gets 0.
    #[test]
    fn hint_slopes_follow_the_surface_under_each_hint() {
        let (w, h) = (72, 48);
        let mut data = vec![0u8; 3 * w * h];
        let mut hints = SparseHints::empty(w, h);
        let plane = |x: usize, y: usize| {
            if x < 36 {
                20.0 + 0.2 * x as f32 - 0.1 * y as f32
            } else {
                40.0 + 0.05 * y as f32
            }
        };
        for y in 0..h {
            for x in 0..w {
                let v: u8 = if x < 36 { 60 } else { 200 };
                data[3 * (y * w + x)..][..3].copy_from_slice(&[v, v, v]);
                if y % 12 == 6 && x % 3 == 0 {
                    hints.data[y * w + x] = plane(x, y);
                }
            }
        }
        let img = RgbImage::from_rgb8(w, h, &data).unwrap();
        let slopes = hint_slopes(&img, &hints, 30, 15.0, 3.0, 0.5).unwrap();
        let list = hints.list();
        assert_eq!(slopes.len(), list.len());
        for (p, &(gx, gy)) in list.iter().zip(&slopes) {
            let want = if p.x < 36 { (0.2, -0.1) } else { (0.0, 0.05) };
            // Within the ridge term's pull towards 0 (a few % here).
            let near = |g: f32, want: f32| (g - want).abs() <= 0.1 * want.abs() + 1e-3;
            assert!(
                near(gx, want.0) && near(gy, want.1),
                "({}, {}): ({gx}, {gy}) against {want:?}",
                p.x,
                p.y
            );
        }
        // The limit scales the slope, keeping its direction.
        let limited = hint_slopes(&img, &hints, 30, 15.0, 3.0, 0.1).unwrap();
        for (&(gx, gy), &(lx, ly)) in slopes.iter().zip(&limited) {
            let norm = gx.hypot(gy);
            let k = if norm > 0.1 { 0.1 / norm } else { 1.0 };
            assert!((lx - k * gx).abs() < 1e-6 && (ly - k * gy).abs() < 1e-6);
        }
        // One scan line: nothing says how the surface tilts across it.
        let mut line = SparseHints::empty(w, h);
        for x in (0..30).step_by(2) {
            line.data[20 * w + x] = plane(x, 20);
        }
        for &(gx, gy) in &hint_slopes(&img, &line, 30, 15.0, 3.0, 0.5).unwrap() {
            assert!((gx - 0.2).abs() < 0.02 && gy == 0.0, "({gx}, {gy})");
        }
        // Two hints of one colour: too few neighbours, the constant value.
        let mut pair = SparseHints::empty(w, h);
        pair.data[10 * w + 5] = 21.0;
        pair.data[10 * w + 9] = 22.0;
        pair.data[30 * w + 50] = 41.0;
        let few = hint_slopes(&img, &pair, 30, 15.0, 3.0, 0.5).unwrap();
        assert_eq!(few, vec![(0.0, 0.0); 3]);
    }
}
