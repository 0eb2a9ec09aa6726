//! Residual propagation (beyond the paper): the hints correct the network's own output where
//! the hint prior does not reach.
//!
//! The prior acts only on the pixels its expansions reach (the expanded regions and the wide
//! layer); elsewhere the output is the network's own. At low densities that is much of the
//! image, and most of the error: on Motorcycle with 0.5 % hints the guided output's EPE is
//! 0.56 inside the expanded region and 1.80 outside it. The network's error there is not
//! noise: on one surface it is mostly a smooth offset, and the hints measure it where they
//! are. Hint `i` at `p_i` gives the residual `r_i = h_i - u(p_i)` against the network's
//! disparity `u` *without* the prior (the same cost regressed twice:
//! [`crate::net::psmnet::PsmNet::forward_confidence`]); each pixel `p` the prior does
//! not cover gets the residuals of the hints on its surface, by a joint bilateral kernel in
//! position, colour and the network's own disparity:
//!
//! `out(p) = g(p) + Σ_i w_i r_i / (Σ_i w_i + ε)`,
//! `w_i = exp(-|p - p_i|² / (2 σ²) - |I(p) - I(p_i)|² / (2 σ_c²) - (u(p) - u(p_i))² / (2 σ_d²))`
//!
//! over the hints within `3 σ` (`g` is the guided output, `u` where the prior is absent). The
//! disparity term keeps a correction from crossing a depth edge of the network's output that
//! the colours do not show; `ε` ([`ResidualParams::floor`]) shrinks the correction where few hints
//! share the pixel's surface, so that far from every hint the output stays the network's.
//! The hints are the ones that passed the consistency check. A step after the network, so
//! training and validation do not see it (they score the network).
//!
//! **Decision** (the defaults, chosen on generated scenes only: 8 validation scenes of
//! `tune_prior`'s generator, seeds 90000-90007, slants up to 0.2, guided checkpoint, clean
//! uniform hints), first with a numpy prototype of this kernel (no `3 σ` cut-off, the prior's
//! reach read off where the output moved): over `σ ∈ {20, 40, 80}`, `σ_c ∈ {10, 20, 40}`,
//! `σ_d ∈ {1, 2, 4}`, `ε ∈ {1e-3, 1e-2}` every setting lowered the EPE (0.5 %: 0.884
//! without, 0.709-0.821 with; 1 %: 0.641 without, 0.525-0.596 with); `σ = 20`, `σ_c = 30`,
//! `σ_d = 4`, `ε = 1e-3` are within 0.01 px of the best at both densities. Then with this
//! code (other hint draws: 0.977 without, 0.800 with these settings at 0.5 %): larger floors
//! 0.05 / 0.2 / 0.5 gave 0.824 / 0.852 / 0.878, and scaling the correction by `1 - c`, `c`
//! the network's confidence, 0.953 (the network is confidently wrong on weak textures).
//!
//! **Decision**: off by default ([`crate::guidance::GuidanceConfig::residual_params`]). With
//! these settings the generated scenes gain at every density and noise level
//! (`benches/generated_scenes.py`, `docs/results/residual/generated.txt`: EPE 0.80x at 0.5 %
//! clean, 0.96x at 5 %), but the held-out real pair does not (`docs/results/residual/
//! motorcycle.txt`): Motorcycle's EPE is 0.96-0.97x at 1-10 % clean hints and 1.01x at 0.5 %,
//! its bad-3 is higher at every density (0.5 %: 5.48 % against 4.84 %), 0.5 % hints with
//! N(0, 1) + 10 % outliers give 1.561 against 1.369, and the rows without hints are
//! 1.02-1.04x unguided. The generated scenes' errors are smooth offsets over surfaces; a real
//! scene's are not, and a residual measured at one hint spreads to pixels the network had
//! right.

use rayon::prelude::*;
use serde::Serialize;

use crate::error::{check_number, Bound, Error, Result};
use crate::guidance::SparseHints;
use crate::io::image::RgbImage;

/// Resolved parameters of the residual propagation (full-resolution px; colours on 0..255).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ResidualParams {
    /// Spatial scale `σ` in px; 0 turns the propagation off. Hints beyond `3 σ` are ignored.
    pub sigma: f64,
    /// Colour scale `σ_c` (RGB distance on 0..255).
    pub colour: f64,
    /// Disparity scale `σ_d` in px (of the network's own output).
    pub disp: f64,
    /// `ε` of the normalisation: the kernel weight a pixel needs from hints of its surface
    /// before it takes their whole residual.
    pub floor: f64,
}

impl ResidualParams {
    /// Whether the propagation does anything.
    pub fn active(&self) -> bool {
        self.sigma > 0.0
    }

    /// Checks the parameters: the spatial scale finite and >= 0, the others finite and > 0.
    pub fn validate(&self) -> Result<()> {
        check_number(
            "guidance parameter residual_sigma",
            self.sigma,
            Bound::NonNegative,
        )?;
        for (name, v) in [
            ("residual_colour", self.colour),
            ("residual_disp", self.disp),
            ("residual_floor", self.floor),
        ] {
            check_number(&format!("guidance parameter {name}"), v, Bound::Positive)?;
        }
        Ok(())
    }
}

/// One hint as the kernel reads it.
#[derive(Clone, Copy)]
struct Anchor {
    x: f32,
    y: f32,
    rgb: [f32; 3],
    plain: f32,
    residual: f32,
}

/// Adds the propagated residual of `hints` to `out` (the guided output, `[H, W]` row-major,
/// the hints' size) at every pixel where `covered` is false (the prior's reach; `None`:
/// nowhere), with `plain` the network's disparity without the prior. Returns how many
/// pixels changed. Hints whose pixel has no finite `plain` give no residual.
pub fn propagate(
    left: &RgbImage,
    hints: &SparseHints,
    plain: &[f32],
    out: &mut [f32],
    covered: Option<&[bool]>,
    params: &ResidualParams,
) -> Result<usize> {
    params.validate()?;
    let (w, h) = (hints.width, hints.height);
    hints.check_size(left.width, left.height)?;
    for (what, len) in [("plain output", plain.len()), ("output", out.len())]
        .into_iter()
        .chain(covered.map(|c| ("prior coverage", c.len())))
    {
        if len != w * h {
            return Err(Error::invalid(
                format!("residual propagation's {what}"),
                format!("{len} values for a {w}x{h} image"),
            ));
        }
    }
    if !params.active() {
        return Ok(0);
    }
    let rgb = left.to_rgb8();
    let colour_of = |i: usize| -> [f32; 3] {
        let c = &rgb[3 * i..3 * i + 3];
        [c[0] as f32, c[1] as f32, c[2] as f32]
    };
    // Hints bucketed on a grid of cells of the kernel's radius: a pixel reads its cell and
    // the eight around it.
    let radius = (3.0 * params.sigma).ceil().max(1.0);
    let cell = radius as usize;
    let (cw, ch) = (w.div_ceil(cell), h.div_ceil(cell));
    let mut cells: Vec<Vec<Anchor>> = vec![Vec::new(); cw * ch];
    for (i, &d) in hints.data.iter().enumerate() {
        let u = plain[i];
        if !(d > 0.0 && d.is_finite() && u.is_finite()) {
            continue;
        }
        let (x, y) = (i % w, i / w);
        cells[(y / cell) * cw + x / cell].push(Anchor {
            x: x as f32,
            y: y as f32,
            rgb: colour_of(i),
            plain: u,
            residual: d - u,
        });
    }
    let a = 1.0 / (2.0 * params.sigma * params.sigma) as f32;
    let b = 1.0 / (2.0 * params.colour * params.colour) as f32;
    let c = 1.0 / (2.0 * params.disp * params.disp) as f32;
    let floor = params.floor as f32;
    let r2 = radius as f32 * radius as f32;
    let changed = out
        .par_chunks_mut(w)
        .enumerate()
        .map(|(y, row)| {
            let (cy, fy) = (y / cell, y as f32);
            let mut n = 0usize;
            for (x, o) in row.iter_mut().enumerate() {
                let i = y * w + x;
                let u = plain[i];
                if covered.is_some_and(|c| c[i]) || !u.is_finite() {
                    continue;
                }
                let (cx, fx, col) = (x / cell, x as f32, colour_of(i));
                let (mut num, mut den) = (0f32, 0f32);
                for gy in cy.saturating_sub(1)..(cy + 2).min(ch) {
                    for gx in cx.saturating_sub(1)..(cx + 2).min(cw) {
                        for p in &cells[gy * cw + gx] {
                            let d2 = (p.x - fx).powi(2) + (p.y - fy).powi(2);
                            if d2 > r2 {
                                continue;
                            }
                            let c2 = (p.rgb[0] - col[0]).powi(2)
                                + (p.rgb[1] - col[1]).powi(2)
                                + (p.rgb[2] - col[2]).powi(2);
                            let wt = (-(d2 * a + c2 * b + (p.plain - u).powi(2) * c)).exp();
                            num += wt * p.residual;
                            den += wt;
                        }
                    }
                }
                if den > 0.0 {
                    *o += num / (den + floor);
                    n += 1;
                }
            }
            n
        })
        .sum();
    Ok(changed)
}

#[cfg(test)]
mod tests {
    use super::*;

    const P: ResidualParams = ResidualParams {
        sigma: 20.0,
        colour: 30.0,
        disp: 4.0,
        floor: 1e-3,
    };

    /// A 60x40 image of two colour halves; the network is 2 px low on the left half and
    /// right on the right half, where the truth is 30 and 10.
    fn scene() -> (RgbImage, Vec<f32>, Vec<f32>) {
        let (w, h) = (60, 40);
        let mut rgb = vec![0u8; w * h * 3];
        let (mut plain, mut truth) = (vec![0f32; w * h], vec![0f32; w * h]);
        for y in 0..h {
            for x in 0..w {
                let left = x < w / 2;
                let v = if left { 50 } else { 200 };
                rgb[(y * w + x) * 3..][..3].copy_from_slice(&[v, v, v]);
                truth[y * w + x] = if left { 30.0 } else { 10.0 };
                plain[y * w + x] = if left { 28.0 } else { 10.0 };
            }
        }
        (RgbImage::from_rgb8(w, h, &rgb).unwrap(), plain, truth)
    }

    #[test]
    fn a_surface_takes_its_hints_offset_and_stops_at_the_colour_edge() {
        let (left, plain, truth) = scene();
        let w = 60;
        let mut hints = SparseHints::empty(w, 40);
        for (x, y) in [(5, 5), (20, 30), (40, 10), (55, 35)] {
            hints.data[y * w + x] = truth[y * w + x];
        }
        let mut out = plain.clone();
        let n = propagate(&left, &hints, &plain, &mut out, None, &P).unwrap();
        // Every pixel within 3 sigma of a hint changed (here all of them).
        assert_eq!(n, w * 40);
        for y in 0..40 {
            for x in 0..w {
                let (o, t) = (out[y * w + x], truth[y * w + x]);
                // The left half is corrected to within the floor's shrinkage; the right half,
                // which the network had right, stays right: the edge is not crossed.
                assert!((o - t).abs() < 0.05, "({x}, {y}): {o} against {t}");
            }
        }
    }

    #[test]
    fn covered_pixels_and_pixels_far_from_every_hint_keep_the_output() {
        let (left, plain, truth) = scene();
        let w = 60;
        let mut hints = SparseHints::empty(w, 40);
        hints.data[2 * w + 2] = truth[2 * w + 2];
        let mut covered = vec![false; w * 40];
        covered[3 * w + 3] = true;
        let mut out = vec![7.0f32; w * 40];
        let small = ResidualParams { sigma: 5.0, ..P };
        let n = propagate(&left, &hints, &plain, &mut out, Some(&covered), &small).unwrap();
        // The hint's residual is +2: pixels within 15 px of it gain up to 2, the covered one
        // and those farther away keep 7.
        assert_eq!(out[3 * w + 3], 7.0);
        assert_eq!(out[30 * w + 25], 7.0);
        assert!((out[2 * w + 2] - 9.0).abs() < 0.01, "{}", out[2 * w + 2]);
        assert!(
            out[6 * w + 6] > 8.9 && out[6 * w + 6] < 9.0,
            "{}",
            out[6 * w + 6]
        );
        // The pixels within 15 px of (2, 2) in the image, less the covered one.
        assert_eq!(n, 256);
        // Off: nothing changes.
        let mut same = vec![7.0f32; w * 40];
        let off = ResidualParams { sigma: 0.0, ..P };
        assert_eq!(
            propagate(&left, &hints, &plain, &mut same, None, &off).unwrap(),
            0
        );
        assert!(same.iter().all(|&v| v == 7.0));
    }

    #[test]
    fn bad_parameters_and_sizes_are_named() {
        let (left, plain, _) = scene();
        let hints = SparseHints::empty(60, 40);
        let mut out = plain.clone();
        let bad = ResidualParams {
            colour: f64::NAN,
            ..P
        };
        let e = propagate(&left, &hints, &plain, &mut out, None, &bad)
            .unwrap_err()
            .to_string();
        assert!(e.contains("residual_colour"), "{e}");
        let e = propagate(&left, &hints, &plain[1..], &mut out, None, &P)
            .unwrap_err()
            .to_string();
        assert!(e.contains("plain output") && e.contains("60x40"), "{e}");
    }
}
