//! A colour bar under a disparity picture, so that a reader can tell what a colour means:
//! ticks labelled in pixels of disparity, or in depth (metres when the calibration's
//! baseline is in millimetres or metres) when the camera is known. The labels are drawn with
//! a built-in 5x7 pixel font, so no font library is needed.

use super::colormap::{ColorRange, Colormap};

/// What the legend's ticks are labelled in.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LegendScale {
    /// Disparity in pixels.
    Disparity,
    /// Depth `Z = f B / (d + doffs)`, multiplied by `factor` (1e-3 for a baseline in mm, to
    /// metres) and labelled `unit`.
    Depth {
        /// Focal length in pixels.
        focal: f64,
        /// Baseline, in the calibration's unit.
        baseline: f64,
        /// Disparity offset (px).
        doffs: f64,
        /// From the baseline's unit to the label's.
        factor: f64,
        /// The label's unit ("m", or "" when the calibration does not say).
        unit: &'static str,
    },
}

impl LegendScale {
    /// Depth labels for a calibration: metres when its baseline is in mm or m, else its own
    /// unknown unit without a suffix.
    pub fn depth(cal: &super::calib::Calibration) -> Self {
        let (factor, unit) = match cal.unit {
            Some("mm") => (1e-3, "m"),
            Some("m") => (1.0, "m"),
            _ => (1.0, ""),
        };
        Self::Depth {
            focal: cal.focal,
            baseline: cal.baseline,
            doffs: cal.doffs,
            factor,
            unit,
        }
    }
}

/// Rows of each glyph, 5 bits per row (bit 4 the leftmost column).
fn glyph(c: char) -> [u8; 7] {
    match c {
        '0' => [0x0e, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0e],
        '1' => [0x04, 0x0c, 0x04, 0x04, 0x04, 0x04, 0x0e],
        '2' => [0x0e, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1f],
        '3' => [0x1f, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0e],
        '4' => [0x02, 0x06, 0x0a, 0x12, 0x1f, 0x02, 0x02],
        '5' => [0x1f, 0x10, 0x1e, 0x01, 0x01, 0x11, 0x0e],
        '6' => [0x06, 0x08, 0x10, 0x1e, 0x11, 0x11, 0x0e],
        '7' => [0x1f, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0e, 0x11, 0x11, 0x0e, 0x11, 0x11, 0x0e],
        '9' => [0x0e, 0x11, 0x11, 0x0f, 0x01, 0x02, 0x0c],
        '.' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x0c, 0x0c],
        '-' => [0x00, 0x00, 0x00, 0x1f, 0x00, 0x00, 0x00],
        'p' => [0x00, 0x00, 0x1e, 0x11, 0x1e, 0x10, 0x10],
        'x' => [0x00, 0x00, 0x11, 0x0a, 0x04, 0x0a, 0x11],
        'm' => [0x00, 0x00, 0x1a, 0x15, 0x15, 0x11, 0x11],
        _ => [0; 7],
    }
}

/// An RGB8 canvas being drawn on.
struct Canvas<'a> {
    rgb: &'a mut [u8],
    width: usize,
    height: usize,
}

impl Canvas<'_> {
    fn fill(&mut self, x0: usize, y0: usize, w: usize, h: usize, c: [u8; 3]) {
        for y in y0..(y0 + h).min(self.height) {
            for x in x0..(x0 + w).min(self.width) {
                self.rgb[3 * (y * self.width + x)..][..3].copy_from_slice(&c);
            }
        }
    }

    /// `text` with its top-left corner at (`x`, `y`), each font pixel `s x s`.
    fn text(&mut self, x: usize, y: usize, text: &str, s: usize, c: [u8; 3]) {
        for (k, ch) in text.chars().enumerate() {
            for (row, bits) in glyph(ch).iter().enumerate() {
                for col in 0..5 {
                    if bits & (0x10 >> col) != 0 {
                        self.fill(x + (6 * k + col) * s, y + row * s, s, s, c);
                    }
                }
            }
        }
    }
}

/// Width in pixels of `text` at scale `s` (6 columns per character, the last one blank).
fn text_width(text: &str, s: usize) -> usize {
    (6 * text.chars().count()).saturating_sub(1) * s
}

/// A tick value as text: no more decimals than the step between ticks needs.
fn label(v: f64, step: f64) -> String {
    let decimals = if step >= 1.0 {
        0
    } else {
        (-step.log10()).ceil() as usize
    };
    format!("{v:.decimals$}")
}

/// The step of "nice" ticks (1, 2 or 5 times a power of ten) that gives about `n` ticks over
/// `span`.
fn nice_step(span: f64, n: usize) -> f64 {
    let raw = span / n.max(1) as f64;
    let p = 10f64.powf(raw.log10().floor());
    [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|m| m * p)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * p)
}

/// The multiples of a nice step (see [`nice_step`], about `n` of them) within `lo ..= hi`,
/// and the step.
fn nice_ticks(lo: f64, hi: f64, n: usize) -> (f64, Vec<f64>) {
    let step = nice_step(hi - lo, n);
    let (first, last) = ((lo / step).ceil() as i64, (hi / step).floor() as i64);
    (step, (first..=last).map(|k| k as f64 * step).collect())
}

/// `rgb` (a `width x height` RGB8 picture painted with `map` on `range`) with a legend strip
/// added below it: the colour bar over the range and ticks labelled by `scale`, the unit at
/// the right end. Returns the taller picture and its height.
pub fn add_legend(
    mut rgb: Vec<u8>,
    width: usize,
    height: usize,
    map: Colormap,
    range: ColorRange,
    scale: LegendScale,
) -> (Vec<u8>, usize) {
    let s = (width / 400).max(1);
    let (margin, bar_h, tick_h, gap) = (4 * s, 10 * s, 3 * s, 2 * s);
    let strip = margin + bar_h + tick_h + gap + 7 * s + margin;
    let total = height + strip;
    rgb.resize(3 * width * total, 0);
    let mut cv = Canvas {
        rgb: &mut rgb,
        width,
        height: total,
    };
    let white = [255, 255, 255];
    let unit = match scale {
        LegendScale::Disparity => "px",
        LegendScale::Depth { unit, .. } => unit,
    };
    // Room for the unit at the right end.
    let unit_w = if unit.is_empty() {
        0
    } else {
        text_width(unit, s) + 2 * margin
    };
    let (x0, x1) = (
        margin,
        width.saturating_sub(margin + unit_w).max(margin + 1),
    );
    let bar_w = x1 - x0;
    let top = height + margin;
    for x in 0..bar_w {
        let t = x as f32 / (bar_w.max(2) - 1) as f32;
        cv.fill(x0 + x, top, 1, bar_h, map.color(t));
    }
    if !unit.is_empty() {
        cv.text(x1 + margin, top + (bar_h - 7 * s) / 2, unit, s, white);
    }
    // Candidate ticks as (value, disparity) at one nice step, then the ones whose labels do
    // not overlap.
    let (lo, hi) = (range.min as f64, range.max as f64);
    let (step, candidates): (f64, Vec<(f64, f64)>) = match scale {
        LegendScale::Disparity => {
            let (step, values) = nice_ticks(lo, hi, 8);
            (step, values.into_iter().map(|d| (d, d)).collect())
        }
        LegendScale::Depth {
            focal,
            baseline,
            doffs,
            factor,
            ..
        } => {
            let fb = focal * baseline * factor;
            let z = |d: f64| fb / (d + doffs);
            // Depth is infinite where d + doffs <= 0: label from a tenth along the bar.
            let d_far = if lo + doffs > 0.0 {
                lo
            } else {
                lo + 0.1 * (hi - lo)
            };
            let (z_near, z_far) = (z(hi), z(d_far));
            if !(z_near.is_finite() && z_far.is_finite() && z_far > z_near && z_near > 0.0) {
                (1.0, Vec::new())
            } else {
                let (step, values) = nice_ticks(z_near, z_far, 8);
                let ticks = values.into_iter().filter(|zv| *zv > 0.0);
                (step, ticks.map(|zv| (zv, fb / zv - doffs)).collect())
            }
        }
    };
    let mut placed_until = 0usize;
    let mut ticks: Vec<(usize, String)> = candidates
        .into_iter()
        .filter(|(_, d)| (lo..=hi).contains(d))
        .map(|(v, d)| {
            let t = (d - lo) / (hi - lo);
            let x = (x0 as f64 + t * (bar_w - 1) as f64).round() as usize;
            (x, label(v, step))
        })
        .collect();
    ticks.sort_by_key(|t| t.0);
    for (x, text) in ticks {
        let w = text_width(&text, s);
        let left = x.saturating_sub(w / 2).min(width.saturating_sub(w));
        if left < placed_until {
            continue;
        }
        cv.fill(x, top + bar_h, s, tick_h, white);
        cv.text(left, top + bar_h + tick_h + gap, &text, s, white);
        placed_until = left + w + 3 * s;
    }
    (rgb, total)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The columns of row `y` whose pixel is white.
    fn white_columns(rgb: &[u8], width: usize, y: usize) -> Vec<usize> {
        (0..width)
            .filter(|&x| rgb[3 * (y * width + x)..][..3] == [255, 255, 255])
            .collect()
    }

    #[test]
    fn the_legend_adds_a_bar_of_the_map_and_ticks_at_the_labelled_values() {
        let (w, h) = (400, 10);
        let range = ColorRange {
            min: 10.0,
            max: 50.0,
        };
        let picture = vec![7u8; 3 * w * h];
        let (rgb, total) = add_legend(
            picture.clone(),
            w,
            h,
            Colormap::Gray,
            range,
            LegendScale::Disparity,
        );
        assert_eq!(total, h + 30);
        assert_eq!(rgb.len(), 3 * w * total);
        assert_eq!(
            rgb[..picture.len()],
            picture[..],
            "the picture is unchanged"
        );
        // The bar: grey from black to white, left to right, in the bar's middle row.
        let bar_row = h + 4 + 5;
        let grey = |x: usize| rgb[3 * (bar_row * w + x)];
        assert_eq!(grey(4), 0);
        assert!(grey(100) < grey(200) && grey(200) < grey(300));
        // Ticks every 5 px of disparity (nice step of 40 / 8) at their positions along
        // the bar, which ends where the "px" label begins.
        let (x0, bar_w) = (4.0, (w - 4 - (11 + 8)) as f64 - 4.0);
        let tick_row = h + 4 + 10 + 1;
        let ticks = white_columns(&rgb, w, tick_row);
        let want: Vec<usize> = (0..=8)
            .map(|k| (x0 + k as f64 * 5.0 / 40.0 * (bar_w - 1.0)).round() as usize)
            .collect();
        assert_eq!(ticks, want);
        // Depth: a baseline in mm labelled in metres; nearer is further right.
        let cal = crate::io::calib::Calibration {
            focal: 1000.0,
            cx: 0.0,
            cy: 0.0,
            baseline: 100.0,
            doffs: 0.0,
            unit: Some("mm"),
            format: "test",
        };
        let scale = LegendScale::depth(&cal);
        assert!(matches!(scale, LegendScale::Depth { factor, unit: "m", .. } if factor == 1e-3));
        let (rgb, _) = add_legend(picture, w, h, Colormap::Turbo, range, scale);
        // Z = 100 m px / d: 10 m at d = 10 down to 2 m at d = 50; ticks at 2, 3, .. m
        // (the nice step of 8 m / 8), as many as fit.
        let bar_w = (w - 4 - (5 + 8)) as f64 - 4.0;
        let ticks = white_columns(&rgb, w, tick_row);
        assert!(ticks.len() >= 4, "{ticks:?}");
        for x in &ticks {
            let t = (*x as f64 - 4.0) / (bar_w - 1.0);
            let z = 100.0 / (10.0 + t * 40.0);
            assert!((z - z.round()).abs() < 0.08, "tick at {x}: {z} m");
        }
    }
}
