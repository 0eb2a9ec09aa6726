//! Rectification of raw stereo pairs from the calibrations users have, and the check that
//! catches pairs whose rows do not line up.
//!
//! - [`stereo_rectify`] (`stereo.rs`): Bouguet's rectification as OpenCV's `stereoRectify`;
//! - `camera.rs`: the lens models (OpenCV's pinhole distortion, the equidistant fisheye);
//! - [`RemapTable`] (`remap.rs`): `initUndistortRectifyMap` and bilinear `remap`;
//! - [`Rectifier`]: a calibration file's rectification for one image size, applied to pairs;
//! - [`check_alignment`] (`check.rs`): the vertical misalignment of a pair from sparse matches.
//!
//! The files are read in `io/rig.rs` ([`RigFile`]).

mod camera;
mod check;
mod remap;
mod stereo;

pub use check::{check_alignment, Alignment, MISALIGNED_PX};
pub use remap::RemapTable;
pub use stereo::{disparity_to_depth, stereo_rectify};

use crate::error::{Error, Result};
use crate::io::calib::Calibration;
use crate::io::image::RgbImage;
use crate::io::rig::{RectifiedRig, RigFile};

/// A calibration's rectification for one image size, ready to apply to pairs of that size:
/// the two maps (none for a calibration of rectified images) and the rectified geometry.
#[derive(Debug, Clone)]
pub struct Rectifier {
    /// `(width, height)` of the raw and the rectified images.
    pub size: (usize, usize),
    /// The solved rectification (`None`: the images are rectified already).
    pub rig: Option<RectifiedRig>,
    /// The rectified camera: focal length, principal point, baseline, `doffs`.
    pub calibration: Calibration,
    /// Where the rectification comes from: `"stereoRectify"` (computed from `K D R T`),
    /// `"file"` (ROS `R P`) or `"none"` (already rectified).
    pub source: &'static str,
    /// The `alpha` it was computed with (`stereoRectify` only).
    pub alpha: Option<f64>,
    maps: Option<(RemapTable, RemapTable)>,
}

impl Rectifier {
    /// The rectification of `file` for `width x height` pairs (a size the file states must
    /// be this one), `alpha` as OpenCV's (0: no black borders, 1: every raw pixel kept).
    pub fn new(file: &RigFile, width: usize, height: usize, alpha: f64) -> Result<Self, String> {
        let (rig, source, alpha, calibration) = solve(file, width, height, alpha)?;
        let maps = match &rig {
            Some(rig) => {
                let map = |cam| {
                    RemapTable::new(cam, width, height).ok_or_else(|| {
                        format!("{}: a rectified camera's P R is singular", rig.format)
                    })
                };
                Some((map(&rig.left)?, map(&rig.right)?))
            }
            None => None,
        };
        Ok(Self {
            size: (width, height),
            rig,
            calibration,
            source,
            alpha,
            maps,
        })
    }

    /// The rectified pair (the same pair for a calibration of rectified images). Errors when
    /// the images are not the size this rectification is for.
    pub fn rectify(&self, left: &RgbImage, right: &RgbImage) -> Result<(RgbImage, RgbImage)> {
        for (name, im) in [("left image", left), ("right image", right)] {
            if (im.width, im.height) != self.size {
                return Err(Error::sizes(
                    "rectification",
                    (name, im.width, im.height),
                    ("the calibration's image", self.size.0, self.size.1),
                ));
            }
        }
        Ok(match &self.maps {
            Some((l, r)) => (l.apply(left), r.apply(right)),
            None => (left.clone(), right.clone()),
        })
    }

    /// What `--json` reports: the source, `alpha`, `R1 R2 P1 P2 Q` and the rectified camera.
    pub fn summary(&self) -> serde_json::Value {
        let rig = self.rig.as_ref();
        serde_json::json!({
            "source": self.source,
            "alpha": self.alpha,
            "size": [self.size.0, self.size.1],
            "R1": rig.map(|r| r.left.rotation),
            "R2": rig.map(|r| r.right.rotation),
            "P1": rig.map(|r| r.left.projection),
            "P2": rig.map(|r| r.right.projection),
            "Q": rig.map(disparity_to_depth),
            "calibration": self.calibration,
        })
    }
}

/// The rectification of `file` for `width x height` images without its maps: the solved
/// rig (`None` for rectified images), its source, `alpha`, and the rectified camera.
type Solved = (Option<RectifiedRig>, &'static str, Option<f64>, Calibration);

fn solve(file: &RigFile, width: usize, height: usize, alpha: f64) -> Result<Solved, String> {
    if !alpha.is_finite() {
        return Err(format!("alpha is {alpha}"));
    }
    let sizes = |file_size: Option<(usize, usize)>| {
        if width < 2 || height < 2 {
            return Err(format!("a {width}x{height} image cannot be rectified"));
        }
        size_matches(file_size, (width, height))
    };
    let (rig, source, alpha) = match file {
        // Rectified images pass through at any size.
        RigFile::Rectified(cal) => return Ok((None, "none", None, *cal)),
        RigFile::Raw(raw) => {
            sizes(raw.size)?;
            (
                stereo_rectify(raw, width, height, alpha)?,
                "stereoRectify",
                Some(alpha),
            )
        }
        RigFile::Solved(solved) => {
            sizes(solved.size)?;
            (*solved, "file", None)
        }
    };
    let calibration = rig.calibration()?;
    Ok((Some(rig), source, alpha, calibration))
}

/// The rectified camera (focal length, principal point, baseline, `doffs`) of `file` for
/// `width x height` images: what depth and point clouds of the rectified pair use.
pub fn rectified_calibration(
    file: &RigFile,
    width: usize,
    height: usize,
    alpha: f64,
) -> Result<Calibration, String> {
    solve(file, width, height, alpha).map(|s| s.3)
}

fn size_matches(file: Option<(usize, usize)>, images: (usize, usize)) -> Result<(), String> {
    match file {
        Some(s) if s != images => Err(format!(
            "the calibration is for {}x{} images but the pair is {}x{}: calibrate at the size \
             you run at",
            s.0, s.1, images.0, images.1
        )),
        _ => Ok(()),
    }
}
