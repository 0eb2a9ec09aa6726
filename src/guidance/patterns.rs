//! Hints as sensors deliver them, sampled from ground truth for evaluation: a sampling
//! pattern (uniform, LiDAR-like scan lines, a regular grid), the part of the image the sensor
//! covers (a band of rows, a box) and a noise model (Gaussian noise on every hint and a
//! fraction of gross outliers). Everything is a function of the seed.

use std::str::FromStr;

use crate::error::{Error, Result};
use crate::guidance::hints::SparseHints;
use crate::io::disparity::Disparity;
use crate::rng::{unit, SplitMix64};

/// Where hints come from on the image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "lowercase", tag = "kind")]
pub enum HintPattern {
    /// A uniformly random subset of the valid ground-truth pixels (nested across densities).
    #[default]
    Uniform,
    /// `beams` horizontal scan lines, as a LiDAR projected into a rectified camera: evenly
    /// spaced rows (seeded offset, each beam wandering by at most one row), points along
    /// each beam every few columns (as many as the density asks), and at depth edges the
    /// parallax between LiDAR and camera: a point within 3 px of a jump of more than 2 px
    /// takes, with probability 1/2, the farthest (smallest) disparity within 4 px.
    Lidar {
        /// Number of beams.
        beams: usize,
    },
    /// A regular grid of `cols x rows` points (a ToF sensor), seeded sub-cell offset.
    Grid {
        /// Points per row.
        cols: usize,
        /// Rows of points.
        rows: usize,
    },
}

impl FromStr for HintPattern {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        let bad = |why: &str| {
            Error::invalid(
                "hint pattern",
                format!("'{s}': {why} (expected uniform, lidar:BEAMS or grid:WxH)"),
            )
        };
        if s == "uniform" {
            return Ok(Self::Uniform);
        }
        if let Some(b) = s.strip_prefix("lidar:") {
            let beams: usize = b.parse().map_err(|_| bad("BEAMS is not a number"))?;
            if beams == 0 {
                return Err(bad("BEAMS must be > 0"));
            }
            return Ok(Self::Lidar { beams });
        }
        if let Some(g) = s.strip_prefix("grid:") {
            let (c, r) = g.split_once('x').ok_or_else(|| bad("missing 'x'"))?;
            let cols: usize = c.parse().map_err(|_| bad("W is not a number"))?;
            let rows: usize = r.parse().map_err(|_| bad("H is not a number"))?;
            if cols == 0 || rows == 0 {
                return Err(bad("W and H must be > 0"));
            }
            return Ok(Self::Grid { cols, rows });
        }
        Err(bad("unknown pattern"))
    }
}

impl std::fmt::Display for HintPattern {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Uniform => write!(f, "uniform"),
            Self::Lidar { beams } => write!(f, "lidar:{beams}"),
            Self::Grid { cols, rows } => write!(f, "grid:{cols}x{rows}"),
        }
    }
}

/// A standard normal draw (Box-Muller).
fn normal(rng: &mut SplitMix64) -> f64 {
    let u1 = 1.0 - unit(rng);
    let u2 = unit(rng);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

impl HintPattern {
    /// Samples hints from `gt` with this pattern. `density` (fraction of the valid pixels)
    /// sets the number of hints for `uniform` and the spacing along the beams for `lidar`;
    /// `grid` has as many points as its size (those on valid ground truth).
    pub fn sample(&self, gt: &Disparity, density: f64, seed: u64) -> Result<SparseHints> {
        if !(density > 0.0 && density <= 1.0) {
            return Err(Error::invalid(
                "hint density",
                format!("{density} is not in (0, 1]"),
            ));
        }
        let (w, h) = (gt.width, gt.height);
        let mut hints = SparseHints::empty(w, h);
        let mut rng = SplitMix64(seed ^ 0x005e_ed0f_5ca9);
        match *self {
            Self::Uniform => return SparseHints::sample_from_gt(gt, density, seed),
            Self::Lidar { beams } => {
                let valid = gt.data.iter().filter(|&&g| Disparity::is_valid(g)).count();
                let per_beam = density * valid as f64 / beams as f64;
                let step = (w as f64 / per_beam.max(1.0)).max(1.0);
                let spacing = h as f64 / beams as f64;
                let offset = unit(&mut rng) * spacing;
                for b in 0..beams {
                    let mut y = (offset + b as f64 * spacing) as isize;
                    let mut x = unit(&mut rng) * step;
                    while (x as usize) < w {
                        // The beam wanders by at most one row, and stays in the image.
                        y = (y + (rng.next_u64() % 3) as isize - 1).clamp(0, h as isize - 1);
                        let (xi, yi) = (x as usize, y as usize);
                        let g = gt.get(xi, yi);
                        if Disparity::is_valid(g) {
                            hints.data[yi * w + xi] = edge_parallax(gt, xi, yi, &mut rng);
                        }
                        x += step;
                    }
                }
            }
            Self::Grid { cols, rows } => {
                let (ox, oy) = (unit(&mut rng), unit(&mut rng));
                for r in 0..rows {
                    for c in 0..cols {
                        let x = ((c as f64 + ox) * w as f64 / cols as f64) as usize;
                        let y = ((r as f64 + oy) * h as f64 / rows as f64) as usize;
                        let g = gt.get(x.min(w - 1), y.min(h - 1));
                        if Disparity::is_valid(g) {
                            hints.data[y.min(h - 1) * w + x.min(w - 1)] = g;
                        }
                    }
                }
            }
        }
        Ok(hints)
    }
}

/// The value a LiDAR point at `(x, y)` reports: the ground truth, or near a depth edge (a jump
/// of more than 2 px within 3 columns), with probability 1/2, the smallest valid disparity
/// within 4 columns (the background seen past the foreground's edge from the LiDAR's
/// viewpoint).
fn edge_parallax(gt: &Disparity, x: usize, y: usize, rng: &mut SplitMix64) -> f32 {
    let g = gt.get(x, y);
    let w = gt.width;
    let near = |r: usize| (x.saturating_sub(r)..=(x + r).min(w - 1)).map(|xx| gt.get(xx, y));
    let edge = near(3).any(|v| Disparity::is_valid(v) && (v - g).abs() > 2.0);
    if edge && rng.next_u64() & 1 == 1 {
        near(4)
            .filter(|&v| Disparity::is_valid(v))
            .fold(g, f32::min)
    } else {
        g
    }
}

/// The part of the image a sensor covers, in fractions of the image's width and height: a
/// forward LiDAR sees a band of rows, a ToF camera with a narrower field of view a box, and
/// either loses whole areas (no returns from glass, dark or distant surfaces: `holes`).
/// Hints outside it are dropped ([`HintRegion::apply`]) after sampling at the asked density
/// over the whole image, so the covered part keeps that density.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
#[serde(rename_all = "lowercase", tag = "kind")]
pub enum HintRegion {
    /// Rows from `from * height` to `to * height` (`rows:FROM:TO`).
    Rows {
        /// First row, fraction of the height.
        from: f64,
        /// End row, fraction of the height.
        to: f64,
    },
    /// Columns from `from * width` to `to * width` (`cols:FROM:TO`).
    Cols {
        /// First column, fraction of the width.
        from: f64,
        /// End column, fraction of the width.
        to: f64,
    },
    /// A box `x0..x1` by `y0..y1` (`box:X0:Y0:X1:Y1`), fractions.
    Box {
        /// Left edge, fraction of the width.
        x0: f64,
        /// Top edge, fraction of the height.
        y0: f64,
        /// Right edge, fraction of the width.
        x1: f64,
        /// Bottom edge, fraction of the height.
        y1: f64,
    },
    /// The whole image but `count` discs of radius `radius * height` px whose centres are
    /// uniform over the image, drawn from `seed` (`holes:COUNT:RADIUS[:SEED]`, seed 0 unless
    /// given): dropouts of whole areas. The discs may overlap and reach past the border.
    Holes {
        /// Number of discs, 1 to [`MAX_HOLES`].
        count: u32,
        /// Radius, fraction of the height, in (0, 1].
        radius: f64,
        /// Seed of the centres.
        seed: u64,
    },
}

/// Most discs a `holes` region may have.
pub const MAX_HOLES: u32 = 1000;

impl HintRegion {
    /// Whether pixel `(x, y)` of a `w x h` image is inside: its centre within the bounds,
    /// or for `holes` outside every disc. For many pixels use [`Self::mask`], which draws
    /// the discs once.
    pub fn contains(&self, x: usize, y: usize, w: usize, h: usize) -> bool {
        self.inside(w, h)(x, y)
    }

    /// The test of [`Self::contains`] for a `w x h` image, with the discs of `holes` drawn
    /// once.
    fn inside(&self, w: usize, h: usize) -> impl Fn(usize, usize) -> bool {
        let (x0, x1, y0, y1) = match *self {
            Self::Rows { from, to } => (0.0, 1.0, from, to),
            Self::Cols { from, to } => (from, to, 0.0, 1.0),
            Self::Box { x0, y0, x1, y1 } => (x0, x1, y0, y1),
            Self::Holes { .. } => (0.0, 1.0, 0.0, 1.0),
        };
        let (centres, r2) = match *self {
            Self::Holes {
                count,
                radius,
                seed,
            } => {
                let mut rng = SplitMix64(seed ^ 0x4F1E_5D0C_7A3B_9E21);
                let centres: Vec<(f64, f64)> = (0..count)
                    .map(|_| (unit(&mut rng) * w as f64, unit(&mut rng) * h as f64))
                    .collect();
                (centres, (radius * h as f64).powi(2))
            }
            _ => (Vec::new(), 0.0),
        };
        move |x, y| {
            let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
            let (fx, fy) = (px / w as f64, py / h as f64);
            (x0..x1).contains(&fx)
                && (y0..y1).contains(&fy)
                && centres
                    .iter()
                    .all(|&(cx, cy)| (px - cx).powi(2) + (py - cy).powi(2) > r2)
        }
    }

    /// Per pixel of a `w x h` image, row-major: inside.
    pub fn mask(&self, w: usize, h: usize) -> Vec<bool> {
        let inside = self.inside(w, h);
        (0..w * h).map(|i| inside(i % w, i / w)).collect()
    }

    /// `hints` with those outside the region removed.
    pub fn apply(&self, hints: &SparseHints) -> SparseHints {
        let mut out = hints.clone();
        let w = hints.width;
        let inside = self.inside(w, hints.height);
        for (i, d) in out.data.iter_mut().enumerate() {
            if !inside(i % w, i / w) {
                *d = 0.0;
            }
        }
        out
    }
}

impl FromStr for HintRegion {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        let bad = |why: &str| {
            Error::invalid(
                "hint region",
                format!(
                    "'{s}': {why} (expected rows:FROM:TO, cols:FROM:TO or box:X0:Y0:X1:Y1, \
                     fractions of the image from 0 to 1, e.g. rows:0.4:1, or \
                     holes:COUNT:RADIUS[:SEED], COUNT discs of RADIUS times the height, e.g. \
                     holes:12:0.08)"
                ),
            )
        };
        let (kind, rest) = s.split_once(':').ok_or_else(|| bad("no ':'"))?;
        let parts: Vec<&str> = rest.split(':').map(str::trim).collect();
        if kind == "holes" {
            let (count, radius, seed) = match *parts.as_slice() {
                [c, r] => (c, r, "0"),
                [c, r, seed] => (c, r, seed),
                _ => return Err(bad("wrong number of values")),
            };
            let count: u32 = count
                .parse()
                .ok()
                .filter(|c| (1..=MAX_HOLES).contains(c))
                .ok_or_else(|| {
                    bad(&format!(
                        "COUNT must be a whole number from 1 to {MAX_HOLES}"
                    ))
                })?;
            let radius: f64 = radius
                .parse()
                .ok()
                .filter(|r| *r > 0.0 && *r <= 1.0)
                .ok_or_else(|| bad("RADIUS must be a number in (0, 1]"))?;
            let seed: u64 = seed
                .parse()
                .map_err(|_| bad("SEED must be a whole number >= 0"))?;
            return Ok(Self::Holes {
                count,
                radius,
                seed,
            });
        }
        let v: Vec<f64> = parts
            .iter()
            .map(|p| p.parse::<f64>())
            .collect::<std::result::Result<_, _>>()
            .map_err(|_| bad("a bound is not a number"))?;
        let span = |a: f64, b: f64| {
            if (0.0..=1.0).contains(&a) && (0.0..=1.0).contains(&b) && a < b {
                Ok(())
            } else {
                Err(bad("each range must be FROM < TO within [0, 1]"))
            }
        };
        match (kind, v.as_slice()) {
            ("rows", &[from, to]) => span(from, to).map(|_| Self::Rows { from, to }),
            ("cols", &[from, to]) => span(from, to).map(|_| Self::Cols { from, to }),
            ("box", &[x0, y0, x1, y1]) => {
                span(x0, x1)?;
                span(y0, y1).map(|_| Self::Box { x0, y0, x1, y1 })
            }
            ("rows" | "cols" | "box", _) => Err(bad("wrong number of bounds")),
            _ => Err(bad("unknown kind")),
        }
    }
}

impl std::fmt::Display for HintRegion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match *self {
            Self::Rows { from, to } => write!(f, "rows:{from}:{to}"),
            Self::Cols { from, to } => write!(f, "cols:{from}:{to}"),
            Self::Box { x0, y0, x1, y1 } => write!(f, "box:{x0}:{y0}:{x1}:{y1}"),
            Self::Holes {
                count,
                radius,
                seed,
            } => write!(f, "holes:{count}:{radius}:{seed}"),
        }
    }
}

/// Noise on hints: every hint plus `N(0, sigma)` px, and a fraction `outliers` of them
/// replaced by a uniform value over `range` (the ground truth's range in evaluation).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct HintNoise {
    /// Standard deviation of the Gaussian noise in px.
    pub sigma: f64,
    /// Fraction of hints replaced by a uniform value.
    pub outliers: f64,
}

impl HintNoise {
    /// Whether the model changes anything.
    pub fn is_clean(&self) -> bool {
        self.sigma == 0.0 && self.outliers == 0.0
    }

    /// Checks the model: sigma finite and >= 0, outliers in [0, 1].
    pub fn validate(&self) -> Result<()> {
        if !self.sigma.is_finite() || self.sigma < 0.0 {
            return Err(Error::invalid(
                "hint noise",
                format!("sigma {} (must be finite and >= 0)", self.sigma),
            ));
        }
        if !(0.0..=1.0).contains(&self.outliers) {
            return Err(Error::invalid(
                "hint outliers",
                format!("{} is not a fraction in [0, 1]", self.outliers),
            ));
        }
        Ok(())
    }

    /// `hints` with the noise applied (seeded, the same for one seed), every value kept in
    /// `[0.25, max_disp - 1]` so that the result still passes [`SparseHints::validate`].
    pub fn apply(
        &self,
        hints: &SparseHints,
        range: (f32, f32),
        max_disp: usize,
        seed: u64,
    ) -> Result<SparseHints> {
        self.validate()?;
        let mut out = hints.clone();
        let mut rng = SplitMix64(seed ^ 0x0a15_e000_0001);
        let hi = (max_disp as f32 - 1.0).max(0.25);
        for d in out.data.iter_mut().filter(|d| **d > 0.0) {
            // Two draws for every hint whatever happens, so hints do not shift each other.
            let (u, n) = (unit(&mut rng), normal(&mut rng));
            let v = if u < self.outliers {
                range.0 as f64 + unit(&mut rng) * (range.1 - range.0) as f64
            } else {
                *d as f64 + self.sigma * n
            };
            *d = (v as f32).clamp(0.25, hi);
        }
        Ok(out)
    }
}

/// The range `(min, max)` of the valid values of `gt` (for outliers), `(0.25, 1)` if none.
pub fn valid_range(gt: &Disparity) -> (f32, f32) {
    let (lo, hi) = gt
        .data
        .iter()
        .filter(|&&g| Disparity::is_valid(g))
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &g| {
            (a.min(g), b.max(g))
        });
    if lo.is_finite() {
        (lo, hi)
    } else {
        (0.25, 1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_hint_region_keeps_only_the_hints_it_covers() {
        let r: HintRegion = "rows:0.4:1".parse().unwrap();
        assert_eq!(r, HintRegion::Rows { from: 0.4, to: 1.0 });
        assert_eq!(r.to_string(), "rows:0.4:1");
        let mut hints = SparseHints::empty(10, 10);
        hints.data.iter_mut().for_each(|d| *d = 5.0);
        let kept = r.apply(&hints);
        // Rows 4..10 (centres 0.45 .. 0.95) stay, rows 0..4 go.
        assert_eq!(kept.count(), 60);
        assert!(kept.data[..40].iter().all(|&d| d == 0.0));
        assert_eq!(
            r.mask(10, 10),
            (0..100).map(|i| i >= 40).collect::<Vec<_>>()
        );
        let b: HintRegion = "box:0.2:0.2:0.6:0.5".parse().unwrap();
        assert_eq!(b.apply(&hints).count(), 4 * 3);
        assert!(b.contains(2, 2, 10, 10) && !b.contains(6, 2, 10, 10));
        let c: HintRegion = "cols:0:0.5".parse().unwrap();
        assert_eq!(c.apply(&hints).count(), 50);
        for (bad, why) in [
            ("rows:0.6:0.4", "FROM < TO"),
            ("rows:0.2", "number of bounds"),
            ("rows:a:1", "not a number"),
            ("disc:0:1", "unknown kind"),
            ("rows:0:1.5", "within [0, 1]"),
            ("rows", "no ':'"),
        ] {
            let err = bad.parse::<HintRegion>().unwrap_err().to_string();
            assert!(err.contains(why) && err.contains(bad), "{bad}: {err}");
        }
    }

    #[test]
    fn holes_drop_the_hints_in_random_discs() {
        let r: HintRegion = "holes:12:0.08:3".parse().unwrap();
        assert_eq!(
            r,
            HintRegion::Holes {
                count: 12,
                radius: 0.08,
                seed: 3
            }
        );
        assert_eq!(r.to_string(), "holes:12:0.08:3");
        let seed0 = HintRegion::Holes {
            count: 12,
            radius: 0.08,
            seed: 0,
        };
        assert_eq!("holes:12:0.08".parse::<HintRegion>().unwrap(), seed0);
        let (w, h) = (400, 300);
        let mask = r.mask(w, h);
        assert_eq!(mask, r.mask(w, h), "deterministic");
        assert_ne!(mask, seed0.mask(w, h), "the seed moves the discs");
        assert!((0..w * h)
            .step_by(97)
            .all(|i| r.contains(i % w, i / w, w, h) == mask[i]));
        // 12 discs of 24 px drop at most 12 π 24² px (18.1 % of the image; less where they
        // overlap or cross the border).
        let dropped = mask.iter().filter(|m| !**m).count() as f64 / (w * h) as f64;
        assert!(dropped > 0.05 && dropped <= 0.181, "{dropped}");
        let mut hints = SparseHints::empty(w, h);
        hints.data.iter_mut().for_each(|d| *d = 5.0);
        let kept = r.apply(&hints);
        assert_eq!(kept.count(), mask.iter().filter(|m| **m).count());
        assert!(kept.data.iter().zip(&mask).all(|(&d, &m)| (d > 0.0) == m));
        // One hole away from the border is one disc of radius 30 px: its pixels span 60 px
        // each way and number π 30².
        for seed in 0..20 {
            let one = HintRegion::Holes {
                count: 1,
                radius: 0.1,
                seed,
            }
            .mask(w, h);
            let out: Vec<(usize, usize)> = (0..w * h)
                .filter(|&i| !one[i])
                .map(|i| (i % w, i / w))
                .collect();
            let span = |v: &dyn Fn(&(usize, usize)) -> usize| {
                out.iter().map(v).max().unwrap() - out.iter().map(v).min().unwrap() + 1
            };
            let (sx, sy) = (span(&|p| p.0), span(&|p| p.1));
            assert!(sx <= 61 && sy <= 61, "seed {seed}: {sx} x {sy}");
            if sx >= 59 && sy >= 59 {
                let area = std::f64::consts::PI * 900.0;
                assert!(
                    (out.len() as f64 - area).abs() < 0.03 * area,
                    "seed {seed}: {} px",
                    out.len()
                );
            }
        }
        for (bad, why) in [
            ("holes:0:0.1", "COUNT"),
            ("holes:1001:0.1", "COUNT"),
            ("holes:2.5:0.1", "COUNT"),
            ("holes:3:0", "RADIUS"),
            ("holes:3:1.5", "RADIUS"),
            ("holes:3:0.1:x", "SEED"),
            ("holes:3", "number of values"),
        ] {
            let err = bad.parse::<HintRegion>().unwrap_err().to_string();
            assert!(err.contains(why) && err.contains(bad), "{bad}: {err}");
        }
    }

    /// 200 x 120 ground truth: a background at 20 px with a foreground block at 60 px, the
    /// top rows invalid.
    fn scene() -> Disparity {
        let (w, h) = (200, 120);
        let data = (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                if y < 5 {
                    f32::NAN
                } else if (80..140).contains(&x) && (30..90).contains(&y) {
                    60.0
                } else {
                    20.0 + x as f32 * 0.01
                }
            })
            .collect();
        Disparity::new(w, h, data).unwrap()
    }

    #[test]
    fn patterns_parse_and_print() {
        for s in ["uniform", "lidar:16", "grid:8x6"] {
            assert_eq!(s.parse::<HintPattern>().unwrap().to_string(), s);
        }
        for bad in ["lidar:", "lidar:0", "grid:8", "grid:0x3", "poisson"] {
            let e = bad.parse::<HintPattern>().unwrap_err().to_string();
            assert!(e.contains(bad) && e.contains("expected"), "{e}");
        }
    }

    #[test]
    fn lidar_lines_hit_the_density_and_put_outliers_only_at_edges() {
        let gt = scene();
        let p = HintPattern::Lidar { beams: 10 };
        let hints = p.sample(&gt, 0.02, 3).unwrap();
        let valid = gt.data.iter().filter(|v| !v.is_nan()).count();
        let n = hints.count() as f64;
        assert!((n / valid as f64 - 0.02).abs() < 0.006, "{n} hints");
        // On at most ~10 beams x 3 rows of wander.
        let rows: std::collections::BTreeSet<usize> = hints.list().iter().map(|h| h.y).collect();
        assert!(rows.len() <= 10 * 40, "{} rows", rows.len());
        let mut wrong = 0;
        for hint in hints.list() {
            let g = gt.get(hint.x, hint.y);
            if (hint.d - g).abs() > 1e-6 {
                wrong += 1;
                // Only next to the block's vertical edges, and the background value.
                assert!(
                    (76..=84).contains(&hint.x) || (135..=144).contains(&hint.x),
                    "outlier away from an edge at {:?}",
                    hint
                );
                assert!(hint.d < g, "parallax shows the background");
            }
        }
        assert!(
            wrong > 0,
            "some points near the edges are parallax outliers"
        );
        assert_eq!(
            hints,
            p.sample(&gt, 0.02, 3).unwrap(),
            "deterministic per seed"
        );
        assert_ne!(hints, p.sample(&gt, 0.02, 4).unwrap(), "the seed matters");
    }

    #[test]
    fn grid_has_one_point_per_cell_on_valid_pixels() {
        let gt = scene();
        let hints = HintPattern::Grid { cols: 10, rows: 6 }
            .sample(&gt, 0.05, 1)
            .unwrap();
        // 60 points, of which the row that can fall into the invalid top rows may be lost.
        assert!((50..=60).contains(&hints.count()), "{}", hints.count());
        let rows: std::collections::BTreeSet<usize> = hints.list().iter().map(|h| h.y).collect();
        assert!((5..=6).contains(&rows.len()), "{} rows", rows.len());
        for hint in hints.list() {
            assert_eq!(hint.d, gt.get(hint.x, hint.y));
        }
    }

    #[test]
    fn noise_has_the_asked_spread_and_outlier_share() {
        let gt = scene();
        let clean = SparseHints::sample_from_gt(&gt, 0.5, 0).unwrap();
        let noise = HintNoise {
            sigma: 0.5,
            outliers: 0.1,
        };
        let noisy = noise.apply(&clean, valid_range(&gt), 192, 9).unwrap();
        assert_eq!(noisy.count(), clean.count(), "no hint lost");
        let diffs: Vec<f64> = clean
            .data
            .iter()
            .zip(&noisy.data)
            .filter(|(c, _)| **c > 0.0)
            .map(|(c, n)| (*n - *c) as f64)
            .collect();
        let gross = diffs.iter().filter(|d| d.abs() > 2.5).count() as f64 / diffs.len() as f64;
        // Outliers are uniform over 20..62: most of them land more than 2.5 px away.
        assert!((0.06..0.11).contains(&gross), "gross share {gross}");
        let small: Vec<f64> = diffs.iter().copied().filter(|d| d.abs() <= 2.5).collect();
        let sd = (small.iter().map(|d| d * d).sum::<f64>() / small.len() as f64).sqrt();
        assert!((0.45..0.55).contains(&sd), "sd {sd}");
        assert_eq!(
            noisy,
            noise.apply(&clean, valid_range(&gt), 192, 9).unwrap()
        );
        assert!(noisy.validate(192).is_ok());
        let bad = HintNoise {
            sigma: 0.0,
            outliers: 1.5,
        };
        assert!(bad
            .apply(&clean, (1.0, 2.0), 192, 0)
            .unwrap_err()
            .to_string()
            .contains("1.5"));
    }
}
