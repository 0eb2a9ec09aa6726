//! Pictures of disparity maps that people can read: a perceptual colour map (Turbo) by
//! default, the KITTI devkit map for KITTI comparisons, grey; and a colour scale from a
//! robust range of the values, so that one outlier does not turn the rest of the picture
//! one colour.

use crate::error::{Error, Result};

/// A colour map for disparity pictures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Colormap {
    /// Google's Turbo (perceptually ordered rainbow; near disparities warm, far ones cold).
    #[default]
    Turbo,
    /// The KITTI devkit's `disp_to_color` map (the field's habit in papers).
    Kitti,
    /// Black (small disparity, far) to white (large, near).
    Gray,
}

impl std::str::FromStr for Colormap {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "turbo" => Ok(Self::Turbo),
            "kitti" => Ok(Self::Kitti),
            "gray" | "grey" => Ok(Self::Gray),
            o => Err(Error::invalid(
                "colormap",
                format!("'{o}' (expected turbo, kitti or gray)"),
            )),
        }
    }
}

/// The disparities mapped to the ends of a colour map (values outside are clamped).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColorRange {
    /// Disparity at the map's start.
    pub min: f32,
    /// Disparity at the map's end (> `min`).
    pub max: f32,
}

impl std::str::FromStr for ColorRange {
    type Err = Error;
    /// `MIN:MAX`, e.g. `0:192`.
    fn from_str(s: &str) -> Result<Self> {
        let bad = || {
            Error::invalid(
                "color range",
                format!("'{s}' (expected MIN:MAX with MIN < MAX, e.g. 0:192)"),
            )
        };
        let (a, b) = s.split_once(':').ok_or_else(bad)?;
        let (min, max): (f32, f32) = (
            a.trim().parse().map_err(|_| bad())?,
            b.trim().parse().map_err(|_| bad())?,
        );
        if !(min.is_finite() && max.is_finite() && min < max) {
            return Err(bad());
        }
        Ok(Self { min, max })
    }
}

impl ColorRange {
    /// The default range of `map` for `values` (invalid ones ignored): for Turbo and grey the
    /// 1st to 99th percentile, robust to a few wild pixels; for the KITTI map 0 to the largest
    /// value, as the devkit scales it. `None` without a valid value.
    pub fn of(values: &[f32], map: Colormap) -> Option<Self> {
        let mut v: Vec<f32> = values
            .iter()
            .copied()
            .filter(|d| d.is_finite() && *d > 0.0)
            .collect();
        if v.is_empty() {
            return None;
        }
        v.sort_by(f32::total_cmp);
        let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
        let (min, max) = match map {
            Colormap::Kitti => (0.0, at(1.0)),
            Colormap::Turbo | Colormap::Gray => (at(0.01), at(0.99)),
        };
        Some(Self {
            min,
            max: if max > min { max } else { min + 1.0 },
        })
    }

    /// `d` as a position in `[0, 1]` along the map.
    pub fn unit(&self, d: f32) -> f32 {
        ((d - self.min) / (self.max - self.min)).clamp(0.0, 1.0)
    }
}

impl Colormap {
    /// The colour at `t` in `[0, 1]` (clamped).
    pub fn color(self, t: f32) -> [u8; 3] {
        let t = t.clamp(0.0, 1.0);
        match self {
            Self::Turbo => turbo(t),
            Self::Kitti => kitti_color(t),
            Self::Gray => {
                let g = (t * 255.0).round() as u8;
                [g, g, g]
            }
        }
    }

    /// RGB8 pixels of `values` (`NaN`, infinite or non-positive: black).
    pub fn paint(self, values: &[f32], range: ColorRange) -> Vec<u8> {
        let mut rgb = Vec::with_capacity(values.len() * 3);
        for &d in values {
            rgb.extend_from_slice(&if d.is_finite() && d > 0.0 {
                self.color(range.unit(d))
            } else {
                [0, 0, 0]
            });
        }
        rgb
    }
}

/// KITTI devkit `disp_to_color` for a value in `[0, 1]` (clamped).
pub(crate) fn kitti_color(v: f32) -> [u8; 3] {
    const MAP: [[f32; 4]; 8] = [
        [0., 0., 0., 114.],
        [0., 0., 1., 185.],
        [1., 0., 0., 114.],
        [1., 0., 1., 174.],
        [0., 1., 0., 114.],
        [0., 1., 1., 185.],
        [1., 1., 0., 114.],
        [1., 1., 1., 0.],
    ];
    let total: f32 = MAP[..7].iter().map(|m| m[3]).sum();
    let v = v.clamp(0.0, 1.0);
    let mut start = 0.0;
    let mut i = 0;
    while i < 6 {
        let end = start + MAP[i][3] / total;
        if v <= end {
            break;
        }
        start = end;
        i += 1;
    }
    let t = ((v - start) * total / MAP[i][3]).clamp(0.0, 1.0);
    let mut c = [0u8; 3];
    for k in 0..3 {
        let x = MAP[i][k] * (1.0 - t) + MAP[i + 1][k] * t;
        c[k] = (x.clamp(0.0, 1.0) * 255.0).round() as u8;
    }
    c
}

/// Turbo (Google, 2019; colour map design by Anton Mikhailov) by its published degree-5
/// polynomial approximation (Ruofei Du, Google LLC, Apache-2.0), per channel. At its start
/// it is darker than the look-up table: (35, 23, 27) where the table has (48, 18, 59).
fn turbo(t: f32) -> [u8; 3] {
    const R: [f32; 6] = [
        0.135_721_4,
        4.615_393,
        -42.660_32,
        132.131_1,
        -152.942_4,
        59.286_38,
    ];
    const G: [f32; 6] = [
        0.091_402_6,
        2.194_188,
        4.842_967,
        -14.185_03,
        4.277_299,
        2.829_566,
    ];
    const B: [f32; 6] = [
        0.106_673_3,
        12.641_95,
        -60.582_05,
        110.362_8,
        -89.903_11,
        27.348_25,
    ];
    let p = |c: &[f32; 6]| {
        let v = c.iter().rev().fold(0.0f32, |acc, k| acc * t + k);
        (v.clamp(0.0, 1.0) * 255.0).round() as u8
    };
    [p(&R), p(&G), p(&B)]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn turbo_runs_from_dark_blue_through_green_to_dark_red() {
        let [r0, g0, b0] = Colormap::Turbo.color(0.0);
        assert!(r0.max(g0).max(b0) < 64, "start {r0} {g0} {b0}");
        let [r, g, b] = Colormap::Turbo.color(0.15);
        assert!(b > 200 && b > r && b > g, "blue {r} {g} {b}");
        let [r, g, b] = Colormap::Turbo.color(0.5);
        assert!(g > 200 && g > r && g > b, "middle {r} {g} {b}");
        let [r1, g1, b1] = Colormap::Turbo.color(1.0);
        assert!(r1 > 100 && g1 < 30 && b1 < 30, "end {r1} {g1} {b1}");
        // Continuous: neighbouring values (1/1000 apart) differ by a few levels at most.
        for i in 0..1000 {
            let (a, b) = (
                Colormap::Turbo.color(i as f32 / 1000.0),
                Colormap::Turbo.color((i + 1) as f32 / 1000.0),
            );
            assert!(
                a.iter().zip(b).all(|(x, y)| x.abs_diff(y) <= 5),
                "{i}: {a:?} {b:?}"
            );
        }
        assert_eq!(Colormap::Gray.color(1.0), [255; 3]);
        assert_eq!(Colormap::Kitti.color(0.0), [0, 0, 0]);
    }

    #[test]
    fn one_wild_pixel_does_not_set_the_scale() {
        // 1,000 disparities between 10 and 20 and one of 5,000: the KITTI scale goes to the
        // outlier (its devkit's habit), the robust one stays on the data.
        let mut v: Vec<f32> = (0..1000).map(|i| 10.0 + i as f32 / 100.0).collect();
        v.push(5000.0);
        v.push(f32::NAN);
        let robust = ColorRange::of(&v, Colormap::Turbo).unwrap();
        assert!(
            robust.min >= 10.0 && robust.min < 10.2 && robust.max > 19.8 && robust.max < 20.0,
            "{robust:?}"
        );
        assert_eq!(
            ColorRange::of(&v, Colormap::Kitti).unwrap(),
            ColorRange {
                min: 0.0,
                max: 5000.0
            }
        );
        let px = Colormap::Gray.paint(&[10.0, 15.0, 20.0, f32::NAN], robust);
        assert!(
            px[0] < 5 && px[3] > 120 && px[3] < 135 && px[6] == 255 && px[9..] == [0, 0, 0],
            "{px:?}"
        );
        assert!(ColorRange::of(&[f32::NAN, 0.0], Colormap::Turbo).is_none());
    }

    #[test]
    fn ranges_and_maps_parse_with_errors_that_name_the_value() {
        assert_eq!(
            "0:192".parse::<ColorRange>().unwrap(),
            ColorRange {
                min: 0.0,
                max: 192.0
            }
        );
        for bad in ["192:0", "5", "a:b", "1:inf"] {
            let e = bad.parse::<ColorRange>().unwrap_err().to_string();
            assert!(e.contains(bad), "{e}");
        }
        assert_eq!("Grey".parse::<Colormap>().unwrap(), Colormap::Gray);
        assert!("jet"
            .parse::<Colormap>()
            .unwrap_err()
            .to_string()
            .contains("jet"));
    }

    #[test]
    fn kitti_map_ends() {
        assert_eq!(kitti_color(0.0), [0, 0, 0]);
        assert_eq!(kitti_color(1.0), [255, 255, 255]);
    }
}
