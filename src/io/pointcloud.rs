//! Coloured point clouds from a disparity map and the calibration: binary little-endian PLY
//! (x y z in the baseline's unit, red green blue), what point-cloud viewers, Open3D and PCL
//! read.
//!
//! Each pixel `(x, y)` with a valid disparity `d` gives `Z = f B / (d + doffs)`,
//! `X = (x - cx) Z / f`, `Y = (y - cy) Z / f` (pixel centres at integer coordinates, the
//! left camera's frame: X right, Y down, Z forward).

use std::path::Path;

use super::atomic::write_atomic;
use super::calib::Calibration;
use super::confidence::Confidence;
use super::disparity::Disparity;
use super::image::{unit_to_u8, RgbImage};
use crate::error::{Error, Result};

/// One point of a cloud.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point {
    /// Position in the left camera's frame (X right, Y down, Z forward), baseline units.
    pub xyz: [f32; 3],
    /// Colour of the left image at the pixel.
    pub rgb: [u8; 3],
    /// The network's confidence at the pixel, when it was computed (every point of a cloud
    /// has one or none has).
    pub confidence: Option<f32>,
}

/// The points of every pixel with a valid disparity (finite, `d + doffs > 0`) whose depth is
/// at most `max_depth` (when given), in row-major pixel order, with the confidence of each
/// when `confidence` is given.
pub fn point_cloud(
    disp: &Disparity,
    confidence: Option<&Confidence>,
    left: &RgbImage,
    cal: &Calibration,
    max_depth: Option<f64>,
) -> Result<Vec<Point>> {
    if (disp.width, disp.height) != (left.width, left.height) {
        return Err(Error::sizes(
            "point cloud",
            ("disparity", disp.width, disp.height),
            ("the image", left.width, left.height),
        ));
    }
    if let Some(c) = confidence {
        if (c.width, c.height) != (disp.width, disp.height) {
            return Err(Error::sizes(
                "point cloud",
                ("disparity", disp.width, disp.height),
                ("confidence", c.width, c.height),
            ));
        }
    }
    let limit = max_depth.unwrap_or(f64::INFINITY);
    let mut points = Vec::new();
    for (i, &d) in disp.data.iter().enumerate() {
        let den = d as f64 + cal.doffs;
        if !d.is_finite() || den <= 0.0 {
            continue;
        }
        let z = cal.focal * cal.baseline / den;
        if !(z.is_finite() && z <= limit) {
            continue;
        }
        let (x, y) = ((i % disp.width) as f64, (i / disp.width) as f64);
        let c = &left.data[3 * i..3 * i + 3];
        points.push(Point {
            xyz: [
                ((x - cal.cx) * z / cal.focal) as f32,
                ((y - cal.cy) * z / cal.focal) as f32,
                z as f32,
            ],
            rgb: [unit_to_u8(c[0]), unit_to_u8(c[1]), unit_to_u8(c[2])],
            confidence: confidence.map(|c| c.data[i]),
        });
    }
    Ok(points)
}

/// Writes `points` as a binary little-endian PLY (`float x y z`, `uchar red green blue`,
/// and `float confidence` when the points carry it), atomically. Points that disagree on
/// carrying a confidence are an error.
pub fn write_ply(path: &Path, points: &[Point]) -> Result<()> {
    let with_conf = points.first().is_some_and(|p| p.confidence.is_some());
    if points.iter().any(|p| p.confidence.is_some() != with_conf) {
        return Err(Error::invalid(
            "point cloud",
            format!(
                "{}: some points carry a confidence and some do not",
                path.display()
            ),
        ));
    }
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment guided-stereo point cloud\n\
         element vertex {}\nproperty float x\nproperty float y\nproperty float z\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\n{}end_header\n",
        points.len(),
        if with_conf {
            "property float confidence\n"
        } else {
            ""
        }
    );
    let stride = if with_conf { 19 } else { 15 };
    let mut bytes = Vec::with_capacity(header.len() + points.len() * stride);
    bytes.extend_from_slice(header.as_bytes());
    for p in points {
        for v in p.xyz {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        bytes.extend_from_slice(&p.rgb);
        if let Some(c) = p.confidence {
            bytes.extend_from_slice(&c.to_le_bytes());
        }
    }
    write_atomic(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_follow_the_pinhole_model_and_skip_invalid_or_far_pixels() {
        let cal = Calibration {
            focal: 100.0,
            cx: 1.0,
            cy: 0.5,
            baseline: 0.5,
            doffs: 2.0,
            unit: Some("m"),
            format: "test",
        };
        // 3x2: d = 8 at (0, 0), NaN, d = -2 (d + doffs = 0), d = 23 at (0, 1), 3 at (1, 1)
        // (Z = 10 > max depth 6), 48 at (2, 1).
        let disp = Disparity::new(3, 2, vec![8.0, f32::NAN, -2.0, 23.0, 3.0, 48.0]).unwrap();
        let px: Vec<f32> = (0..18).map(|i| i as f32 / 17.0).collect();
        let left = RgbImage::from_rgb8(
            3,
            2,
            &px.iter()
                .map(|v| (v * 255.0).round() as u8)
                .collect::<Vec<_>>(),
        )
        .unwrap();
        let pts = point_cloud(&disp, None, &left, &cal, Some(6.0)).unwrap();
        // Z = 100 * 0.5 / (d + 2): 5 m, 2 m, 1 m.
        let want = [
            (
                [(0.0 - 1.0) * 5.0 / 100.0, (0.0 - 0.5) * 5.0 / 100.0, 5.0],
                0,
            ),
            (
                [(0.0 - 1.0) * 2.0 / 100.0, (1.0 - 0.5) * 2.0 / 100.0, 2.0],
                3,
            ),
            (
                [(2.0 - 1.0) * 1.0 / 100.0, (1.0 - 0.5) * 1.0 / 100.0, 1.0],
                5,
            ),
        ];
        assert_eq!(pts.len(), want.len());
        for (p, (xyz, i)) in pts.iter().zip(want) {
            for k in 0..3 {
                assert!((p.xyz[k] - xyz[k] as f32).abs() < 1e-6, "{p:?} vs {xyz:?}");
            }
            assert_eq!(p.rgb, left.to_rgb8()[3 * i..3 * i + 3]);
        }
        let all = point_cloud(&disp, None, &left, &cal, None).unwrap();
        assert_eq!(all.len(), 4, "without a limit the far pixel is kept");
        assert!(all.iter().all(|p| p.confidence.is_none()));
        let conf = Confidence::new(3, 2, vec![0.1, 0.2, 0.3, 0.4, 0.5, 0.6]).unwrap();
        let with = point_cloud(&disp, Some(&conf), &left, &cal, None).unwrap();
        let got: Vec<_> = with.iter().map(|p| p.confidence).collect();
        assert_eq!(got, [Some(0.1), Some(0.4), Some(0.5), Some(0.6)]);
        let mut mixed = with.clone();
        mixed[1].confidence = None;
        let dir = tempfile::tempdir().unwrap();
        let e = write_ply(&dir.path().join("m.ply"), &mixed)
            .unwrap_err()
            .to_string();
        assert!(e.contains("m.ply") && e.contains("some points"), "{e}");
        let small = Disparity::new(2, 2, vec![1.0; 4]).unwrap();
        let e = point_cloud(&small, None, &left, &cal, None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("2x2") && e.contains("3x2"), "{e}");
    }
}
