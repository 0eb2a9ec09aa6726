//! The colour-weighted median filter of the output disparity (beyond the paper): each pixel
//! takes the weighted median of the disparities around it, each weighted by how close its
//! colour in the left image is to the pixel's own.
//!
//! Why: on a held-out real pair most of the error that guidance leaves is at depth edges
//! and occlusions (`benches/error_anatomy.py`, `docs/results/error_anatomy/`: on Motorcycle
//! with 0.5 % hints, pixels within 7 px of a depth edge are 32 % of the image and carry 67 %
//! of the error; occluded pixels are 7 % and carry 32 %), where the network spreads the
//! foreground's disparity over the background beside it. A median weighted by colour moves
//! an edge of the disparity to the colour edge next to it, where a mean would blur it. It is
//! the classical last step of stereo pipelines (Ma et al., "Constant Time Weighted Median
//! Filtering for Stereo Matching and Beyond", ICCV 2013, use it to fill occlusions and mend
//! edges).
//!
//! Decision: the window is sampled, not dense: `(2 radius + 1)²` pixels `stride` px apart
//! (the default 7x7 samples over 13x13 px), so the cost per pixel stays that of a 49-value
//! sort while the footprint reaches across the few pixels an edge is misplaced by. The
//! weight of a sample q for pixel p is `exp(-|I(q) - I(p)| / colour)`, the Euclidean RGB
//! distance on 0..255; borders replicate the edge pixel. The weighted median is the smallest
//! sample value whose cumulative weight (samples in ascending order) reaches half the total.
//! The default (radius 3, stride 2, colour 20) was chosen on generated scenes only
//! (`SyntheticConfig::VALIDATION`, slant 0.2, 8 scenes, the guided checkpoint at 0.5 % and
//! 5 % hints): of radius 2-6, stride 2-3 and colour 5-40 it was the one setting among the
//! best at both densities (larger windows won at 0.5 % and lost at 5 %).
//!
//! Decision: the filter leaves the expansion region of clean hints as it is
//! ([`super::pin::clean_region`]: the kept hints' region, when the consistency check's noise
//! estimate is below [`super::pin::CLEAN_NOISE_PX`]; pinned within
//! [`super::pin::PIN_RADIUS_PX`] of a hint, the prior's output beyond). On the same generated
//! scenes with clean hints the filter made those pixels worse (EPE inside the region 0.343
//! -> 0.437 at 0.5 % hints, 0.143 -> 0.153 at 5 %) while it mended the rest (2.26 -> 1.82,
//! 0.60 -> 0.52); with N(0, 0.5 px) noise and 5 % outliers it mended both (inside 0.409 ->
//! 0.278 at 5 %), since there it removes the hints' own noise that the prior copies.

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::io::disparity::Disparity;
use crate::io::image::RgbImage;

/// The settings of the colour-weighted median filter: how many samples, how far apart, and
/// how fast a sample's weight falls with its colour difference.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WeightedMedian {
    /// Samples on each side of the pixel, along each axis.
    pub radius: usize,
    /// Pixels between two samples.
    pub stride: usize,
    /// Colour scale on 0..255: a sample this far in RGB from the pixel weighs `1/e`.
    pub colour: f32,
}

impl Default for WeightedMedian {
    /// Radius 3, stride 2, colour 20: the setting chosen on generated scenes (module docs).
    fn default() -> Self {
        Self {
            radius: 3,
            stride: 2,
            colour: 20.0,
        }
    }
}

impl WeightedMedian {
    /// A setting as the command line's `--median` and the Python package take it: `off`
    /// (no filter), `on` (the default filter) or `RADIUS:STRIDE:COLOUR`.
    pub fn from_setting(s: &str) -> Result<Option<Self>> {
        match s.trim() {
            "off" => Ok(None),
            "on" => Ok(Some(Self::default())),
            other => other.parse().map(Some),
        }
    }

    /// Refuses settings that filter nothing or weigh nothing: a radius or stride of 0, a
    /// window over 31 samples a side, a colour scale that is not positive and finite.
    pub fn validate(&self) -> Result<()> {
        let bad = |what: String| Err(Error::invalid("median filter", what));
        if self.radius == 0 || self.radius > 15 {
            return bad(format!("radius {} (expected 1 to 15 samples)", self.radius));
        }
        if self.stride == 0 || self.stride > 16 {
            return bad(format!("stride {} (expected 1 to 16 px)", self.stride));
        }
        if !(self.colour.is_finite() && self.colour > 0.0) {
            return bad(format!("colour scale {} (expected > 0)", self.colour));
        }
        Ok(())
    }

    /// The filtered disparity of `disp`, weighted by the colours of `left` (same size).
    pub fn apply(&self, left: &RgbImage, disp: &Disparity) -> Result<Disparity> {
        self.apply_keeping(left, disp, None)
    }

    /// [`WeightedMedian::apply`], except that the pixels `keep` marks (row-major, one per
    /// pixel) keep their value; they are still samples of the pixels around them.
    pub fn apply_keeping(
        &self,
        left: &RgbImage,
        disp: &Disparity,
        keep: Option<&[bool]>,
    ) -> Result<Disparity> {
        self.validate()?;
        let (w, h) = (disp.width, disp.height);
        if left.width != w || left.height != h {
            return Err(Error::invalid(
                "median filter",
                format!(
                    "disparity {w}x{h} against a left image of {}x{}",
                    left.width, left.height
                ),
            ));
        }
        if keep.is_some_and(|k| k.len() != w * h) {
            return Err(Error::invalid(
                "median filter",
                format!(
                    "a mask of {} pixels for {w}x{h}",
                    keep.map_or(0, <[bool]>::len)
                ),
            ));
        }
        let r = self.radius as isize;
        let s = self.stride as isize;
        let offsets: Vec<(isize, isize)> = (-r..=r)
            .flat_map(|dy| (-r..=r).map(move |dx| (dy * s, dx * s)))
            .collect();
        let inv = 255.0 / self.colour;
        let clamp = |v: isize, n: usize| v.clamp(0, n as isize - 1) as usize;
        let mut out = vec![0.0f32; w * h];
        out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            let mut samples: Vec<(f32, f32)> = Vec::with_capacity(offsets.len());
            for (x, o) in row.iter_mut().enumerate() {
                if keep.is_some_and(|k| k[y * w + x]) {
                    *o = disp.data[y * w + x];
                    continue;
                }
                let p = &left.data[(y * w + x) * 3..(y * w + x) * 3 + 3];
                samples.clear();
                let mut total = 0.0f32;
                for &(dy, dx) in &offsets {
                    let q = clamp(y as isize + dy, h) * w + clamp(x as isize + dx, w);
                    let c = &left.data[q * 3..q * 3 + 3];
                    let dist =
                        ((c[0] - p[0]).powi(2) + (c[1] - p[1]).powi(2) + (c[2] - p[2]).powi(2))
                            .sqrt();
                    let weight = (-dist * inv).exp();
                    total += weight;
                    samples.push((disp.data[q], weight));
                }
                samples.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
                let half = 0.5 * total;
                let mut acc = 0.0f32;
                *o = samples
                    .iter()
                    .find(|(_, wt)| {
                        acc += wt;
                        acc >= half
                    })
                    .map_or(samples[samples.len() - 1].0, |v| v.0);
            }
        });
        Disparity::new(w, h, out)
    }
}

impl std::fmt::Display for WeightedMedian {
    /// `RADIUS:STRIDE:COLOUR`, the form [`WeightedMedian::from_setting`] reads back.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}:{}:{}", self.radius, self.stride, self.colour)
    }
}

impl std::str::FromStr for WeightedMedian {
    type Err = Error;
    /// `RADIUS:STRIDE:COLOUR`, e.g. `3:2:20`.
    fn from_str(s: &str) -> Result<Self> {
        let bad = || {
            Error::invalid(
                "median filter",
                format!("'{s}' (expected 'off', 'on' or RADIUS:STRIDE:COLOUR, e.g. 3:2:20)"),
            )
        };
        let parts: Vec<&str> = s.split(':').map(str::trim).collect();
        let [r, st, c] = parts[..] else {
            return Err(bad());
        };
        let m = Self {
            radius: r.parse().map_err(|_| bad())?,
            stride: st.parse().map_err(|_| bad())?,
            colour: c.parse().map_err(|_| bad())?,
        };
        m.validate()?;
        Ok(m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(w: usize, h: usize, colour: impl Fn(usize, usize) -> [f32; 3]) -> RgbImage {
        let colour = &colour;
        let data = (0..h)
            .flat_map(|y| (0..w).flat_map(move |x| colour(x, y)))
            .collect();
        RgbImage {
            width: w,
            height: h,
            data,
        }
    }

    /// A disparity edge two pixels off its colour edge moves onto it; a flat disparity
    /// stays exactly as it was.
    #[test]
    fn a_misplaced_edge_moves_to_the_colour_edge() {
        let (w, h) = (40, 12);
        // Colour edge between x = 19 and x = 20: dark background, bright foreground.
        let left = image(w, h, |x, _| if x < 20 { [0.1; 3] } else { [0.9; 3] });
        // The network's foreground (30 px) spread 2 px over the background (10 px).
        let disp = Disparity::new(
            w,
            h,
            (0..h)
                .flat_map(|_| (0..w).map(|x| if x < 18 { 10.0 } else { 30.0 }))
                .collect(),
        )
        .unwrap();
        let out = WeightedMedian::default().apply(&left, &disp).unwrap();
        for y in 0..h {
            for x in 0..w {
                let want = if x < 20 { 10.0 } else { 30.0 };
                assert_eq!(out.data[y * w + x], want, "({x}, {y})");
            }
        }
        let flat = Disparity::new(w, h, vec![7.25; w * h]).unwrap();
        let same = WeightedMedian::default().apply(&left, &flat).unwrap();
        assert!(same.data.iter().all(|&d| d == 7.25));
    }

    /// Without colour differences the weighted median is the plain median of the samples:
    /// one wrong pixel in a 3x3 sample grid of a ramp is replaced, the ramp's values kept.
    #[test]
    fn on_one_colour_it_is_the_median_of_the_samples() {
        let (w, h) = (9, 9);
        let left = image(w, h, |_, _| [0.5; 3]);
        let mut data: Vec<f32> = (0..w * h).map(|i| (i % w) as f32).collect();
        data[4 * w + 4] = 100.0;
        let disp = Disparity::new(w, h, data).unwrap();
        let m = WeightedMedian {
            radius: 1,
            stride: 1,
            colour: 20.0,
        };
        let out = m.apply(&left, &disp).unwrap();
        assert_eq!(
            out.data[4 * w + 4],
            4.0,
            "the outlier takes its row's value"
        );
        // Interior pixels of the ramp away from the outlier keep their value.
        assert_eq!(out.data[w + 2], 2.0);
        assert_eq!(out.data[7 * w + 6], 6.0);
        // At the left border the replicated column counts twice: median of 0,0,1 is 0.
        assert_eq!(out.data[2 * w], 0.0);
    }

    /// Kept pixels keep their value and still count as samples of their neighbours.
    #[test]
    fn kept_pixels_keep_their_value() {
        let (w, h) = (9, 9);
        let left = image(w, h, |_, _| [0.5; 3]);
        let mut data: Vec<f32> = (0..w * h).map(|i| (i % w) as f32).collect();
        data[4 * w + 4] = 100.0;
        let disp = Disparity::new(w, h, data.clone()).unwrap();
        let m = WeightedMedian {
            radius: 1,
            stride: 1,
            colour: 20.0,
        };
        let mut keep = vec![false; w * h];
        keep[4 * w + 4] = true;
        let out = m.apply_keeping(&left, &disp, Some(&keep)).unwrap();
        assert_eq!(out.data[4 * w + 4], 100.0, "kept");
        assert_eq!(
            out.data[4 * w + 3],
            3.0,
            "one high sample of nine moves no median"
        );
        let all = m.apply(&left, &disp).unwrap();
        assert_eq!(all.data[4 * w + 4], 4.0);
        let e = m
            .apply_keeping(&left, &disp, Some(&keep[1..]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("a mask of 80 pixels for 9x9"), "{e}");
    }

    #[test]
    fn bad_settings_and_sizes_are_named() {
        let e = "3:0:20".parse::<WeightedMedian>().unwrap_err().to_string();
        assert!(e.contains("stride 0"), "{e}");
        let e = "3:2".parse::<WeightedMedian>().unwrap_err().to_string();
        assert!(e.contains("RADIUS:STRIDE:COLOUR"), "{e}");
        let e = "3:2:-1".parse::<WeightedMedian>().unwrap_err().to_string();
        assert!(e.contains("colour scale -1"), "{e}");
        let m = WeightedMedian {
            radius: 2,
            stride: 3,
            colour: 15.0,
        };
        assert_eq!("2:3:15".parse::<WeightedMedian>().unwrap(), m);
        assert_eq!(
            WeightedMedian::from_setting(&m.to_string()).unwrap(),
            Some(m)
        );
        assert_eq!(WeightedMedian::from_setting("off").unwrap(), None);
        assert_eq!(
            WeightedMedian::from_setting("on").unwrap(),
            Some(WeightedMedian::default())
        );
        let e = WeightedMedian::from_setting("yes").unwrap_err().to_string();
        assert!(e.contains("'yes' (expected 'off', 'on' or RADIUS"), "{e}");
        let left = image(4, 4, |_, _| [0.0; 3]);
        let disp = Disparity::new(5, 4, vec![1.0; 20]).unwrap();
        let e = WeightedMedian::default()
            .apply(&left, &disp)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("disparity 5x4 against a left image of 4x4"),
            "{e}"
        );
    }
}
