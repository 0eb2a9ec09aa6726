//! Calibrations of stereo rigs whose images are not rectified yet: what `stereoCalibrate`,
//! Kalibr and ROS `camera_info` write. [`RigFile::read`] reads one or several files as one
//! (OpenCV's `intrinsics.yml` + `extrinsics.yml`, ROS `left.yaml` + `right.yaml`), the
//! format detected by content:
//!
//! - OpenCV `cv::FileStorage`, YAML or XML: `K1 D1 K2 D2 R T` (or the sample's `M1 D1 M2 D2`),
//!   `R` a 3x3 matrix or a rotation vector, `T` in the unit depth comes out in; the image size
//!   from `image_width`/`image_height` or `image_size`/`imageSize` when present. `R1 R2 P1 P2`
//!   saved beside them are not used: the rectification is computed again (`--alpha`).
//! - Kalibr `camchain.yaml`: `cam0`/`cam1` with `camera_model: pinhole`, `intrinsics: [fu fv pu
//!   pv]`, `distortion_model: radtan | equidistant | none`, `distortion_coeffs`, `resolution`,
//!   and `cam1`'s `T_cn_cnm1` (cam0 -> cam1, metres).
//! - ROS `camera_info` (`camera_calibration_parsers` YAML): each camera's `camera_matrix`,
//!   `distortion_model` (`plumb_bob`, `rational_polynomial`, `equidistant`),
//!   `distortion_coefficients`, `rectification_matrix`, `projection_matrix`: the rectification
//!   is already solved, it is used as it is.
//! - Anything [`Calibration::parse`] reads (Middlebury, KITTI, OpenCV `P1 P2`, JSON): the
//!   images are rectified already and pass through unchanged.
//!
//! Conventions are OpenCV's: `K` maps normalised camera coordinates to pixels (its skew is
//! not used, as in OpenCV's undistortion), a point `X` in the left camera's frame is
//! `R X + T` in the right camera's (Kalibr's `T_cn_cnm1` is the same transform).

use std::path::PathBuf;

use crate::error::{Error, Result};
use crate::io::calib::{matrices, matrix, Calibration};

/// A 3x3 matrix, row-major.
pub type Mat3 = [[f64; 3]; 3];

/// A camera's lens distortion, in the model its calibration tool fitted.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub enum Distortion {
    /// OpenCV's pinhole model (Brown-Conrady; ROS `plumb_bob` and `rational_polynomial`,
    /// Kalibr `radtan`): `k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4`, zeros where the file has
    /// fewer coefficients.
    Radial([f64; 12]),
    /// The equidistant fisheye model (Kannala-Brandt; OpenCV `cv::fisheye`, Kalibr and ROS
    /// `equidistant`): `theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4
    /// theta^8)`.
    Equidistant([f64; 4]),
}

impl Distortion {
    /// OpenCV's coefficient list (4, 5, 8, 12 or 14 numbers) as the pinhole model. A tilted
    /// sensor (14 numbers with a non-zero `tau`) is refused: no tool our users have writes it.
    pub fn opencv(coeffs: &[f64]) -> std::result::Result<Self, String> {
        if !matches!(coeffs.len(), 0 | 4 | 5 | 8 | 12 | 14) {
            return Err(format!(
                "{} distortion coefficients (OpenCV writes 4, 5, 8, 12 or 14)",
                coeffs.len()
            ));
        }
        if coeffs.len() == 14 && (coeffs[12] != 0.0 || coeffs[13] != 0.0) {
            return Err("tilted-sensor distortion (tau_x, tau_y) is not supported".into());
        }
        let mut k = [0.0; 12];
        for (d, s) in k.iter_mut().zip(coeffs) {
            *d = *s;
        }
        Ok(Self::Radial(k))
    }

    /// No distortion.
    pub fn none() -> Self {
        Self::Radial([0.0; 12])
    }
}

/// One camera as calibrated: its matrix and its lens distortion.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Intrinsics {
    /// The camera matrix `[fx s cx; 0 fy cy; 0 0 1]`.
    pub k: Mat3,
    /// The lens distortion.
    pub distortion: Distortion,
}

/// An unrectified stereo rig: both cameras and the right camera's pose in the left one's
/// frame, what [`crate::rectify::stereo_rectify`] turns into a rectification.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct StereoRig {
    /// The left (first) camera.
    pub left: Intrinsics,
    /// The right (second) camera.
    pub right: Intrinsics,
    /// `R` of `X_right = R X_left + T`.
    pub rotation: Mat3,
    /// `T` of `X_right = R X_left + T`, in the unit depth comes out in.
    pub translation: [f64; 3],
    /// `(width, height)` the calibration was made at, when the file says.
    pub size: Option<(usize, usize)>,
    /// The unit of `translation`, when the format fixes it (Kalibr: metres).
    pub unit: Option<&'static str>,
    /// The format the files were read as.
    pub format: &'static str,
}

/// One camera of a solved rectification: how its raw image becomes the rectified one.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct RectifiedCamera {
    /// The raw camera.
    pub intrinsics: Intrinsics,
    /// The rotation from the raw camera's frame to the rectified one (`R1`, `R2`).
    pub rotation: Mat3,
    /// The rectified projection matrix, 3x4 row-major (`P1`, `P2`).
    pub projection: [[f64; 4]; 3],
}

/// A rig with its rectification solved: both cameras' rotations and projections, and the
/// image size they apply to.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct RectifiedRig {
    /// The left camera.
    pub left: RectifiedCamera,
    /// The right camera.
    pub right: RectifiedCamera,
    /// `(width, height)` of the raw and the rectified images, when known.
    pub size: Option<(usize, usize)>,
    /// The unit of the baseline, when the format fixes it.
    pub unit: Option<&'static str>,
    /// The format the files were read as.
    pub format: &'static str,
}

impl RectifiedRig {
    /// The rectified geometry depth and point clouds need: focal length, principal point,
    /// baseline `-P2[0][3] / P2[0][0]` and `doffs = cx2 - cx1`.
    pub fn calibration(&self) -> std::result::Result<Calibration, String> {
        let (p1, p2) = (&self.left.projection, &self.right.projection);
        let cal = Calibration {
            focal: p1[0][0],
            cx: p1[0][2],
            cy: p1[1][2],
            baseline: -p2[0][3] / p2[0][0],
            doffs: p2[0][2] - p1[0][2],
            unit: self.unit,
            format: self.format,
        };
        if (p1[1][2] - p2[1][2]).abs() > 1e-6 * p1[1][1].abs().max(1.0) || p2[1][3] != 0.0 {
            return Err(format!(
                "{}: the rectified cameras' rows differ (P1 cy {}, P2 cy {}, P2 Ty {}): not a \
                 horizontal rectification",
                self.format, p1[1][2], p2[1][2], p2[1][3]
            ));
        }
        cal.validate()?;
        Ok(cal)
    }
}

/// What one or several calibration files describe.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
// One value per run, read once: boxing the large variants would buy nothing.
#[allow(clippy::large_enum_variant)]
pub enum RigFile {
    /// The images are rectified already: nothing to warp.
    Rectified(Calibration),
    /// Intrinsics, distortion and relative pose: the rectification is to be computed.
    Raw(StereoRig),
    /// Intrinsics, distortion and each camera's rectification (ROS `camera_info`).
    Solved(RectifiedRig),
}

impl RigFile {
    /// Reads the files as one text (in order: left before right), the format detected by
    /// content; errors name the files and the missing or bad field.
    pub fn read(paths: &[PathBuf]) -> Result<Self> {
        let (text, named) = read_texts(paths)?;
        Self::parse(&text).map_err(|m| Error::bad_file(named, m))
    }

    /// [`RigFile::read`] on the text of the files.
    pub fn parse(text: &str) -> std::result::Result<Self, String> {
        if text.contains("T_cn_cnm1") || text.contains("camera_model") {
            return kalibr(text).map(Self::Raw);
        }
        if text.contains("camera_matrix") && text.contains("rectification_matrix") {
            return ros(text).map(Self::Solved);
        }
        let has = |k: &str| matrix(text, k).is_some();
        if (has("K1") || has("M1")) && has("R") && has("T") {
            return opencv(text).map(Self::Raw);
        }
        Calibration::parse(text).map(Self::Rectified)
    }
}

/// The files' texts one after the other, and their names joined by `+` (for errors).
fn read_texts(paths: &[PathBuf]) -> Result<(String, PathBuf)> {
    if paths.is_empty() {
        return Err(Error::invalid("calibration", "no file given"));
    }
    let mut text = String::new();
    for p in paths {
        text.push_str(&std::fs::read_to_string(p).map_err(|e| Error::io(p, e))?);
        text.push('\n');
    }
    Ok((text, PathBuf::from(file_names(paths))))
}

/// Calibration files as errors name them: their paths joined by ` + `.
pub fn file_names(paths: &[PathBuf]) -> String {
    paths
        .iter()
        .map(|p| p.display().to_string())
        .collect::<Vec<_>>()
        .join(" + ")
}

/// The rectified geometry the files give without rectifying anything ([`Calibration::parse`]
/// on their text); a file of an unrectified rig (`K1 D1 K2 D2 R T`, Kalibr) is refused with
/// the fix: rectify the pair.
pub fn read_rectified(paths: &[PathBuf]) -> Result<Calibration> {
    let (text, named) = read_texts(paths)?;
    match Calibration::parse(&text) {
        Ok(c) => Ok(c),
        Err(e) => Err(Error::bad_file(
            named,
            match RigFile::parse(&text) {
                Ok(RigFile::Raw(rig)) => format!(
                    "{} calibration of an unrectified rig (intrinsics, distortion, R, T): \
                     rectify the pair with it (--rectify)",
                    rig.format
                ),
                _ => e,
            },
        )),
    }
}

/// Matrix `key` with `n` numbers, or an error naming it.
fn need(text: &str, key: &str, n: usize, format: &str) -> std::result::Result<Vec<f64>, String> {
    let v = matrix(text, key).ok_or(format!("{format}: no {key}"))?;
    if v.len() != n {
        return Err(format!(
            "{format}: {key} has {} numbers, expected {n}",
            v.len()
        ));
    }
    Ok(v)
}

/// The scalar after `key:` (YAML) or inside `<key>` (XML).
fn scalar(text: &str, key: &str) -> Option<f64> {
    matrix(text, key)
        .and_then(|v| (v.len() == 1).then(|| v[0]))
        .or_else(|| {
            text.lines().find_map(|l| {
                let r = l
                    .trim_start()
                    .strip_prefix(key)?
                    .trim_start()
                    .strip_prefix(':')?;
                r.trim().parse().ok()
            })
        })
}

fn mat3(v: &[f64]) -> Mat3 {
    [[v[0], v[1], v[2]], [v[3], v[4], v[5]], [v[6], v[7], v[8]]]
}

fn size_of(text: &str) -> std::result::Result<Option<(usize, usize)>, String> {
    let pair = match (scalar(text, "image_width"), scalar(text, "image_height")) {
        (Some(w), Some(h)) => Some((w, h)),
        _ => ["image_size", "imageSize"]
            .iter()
            .find_map(|k| matrix(text, k))
            .filter(|v| v.len() == 2)
            .map(|v| (v[0], v[1])),
    };
    match pair {
        None => Ok(None),
        Some((w, h)) if w >= 1.0 && h >= 1.0 && w.fract() == 0.0 && h.fract() == 0.0 => {
            Ok(Some((w as usize, h as usize)))
        }
        Some((w, h)) => Err(format!("image size {w}x{h} is not a size in pixels")),
    }
}

fn camera_matrix(v: &[f64], what: &str) -> std::result::Result<Mat3, String> {
    let k = mat3(v);
    let ok = k[0][0].is_finite()
        && k[0][0] > 0.0
        && k[1][1].is_finite()
        && k[1][1] > 0.0
        && k[1][0] == 0.0
        && k[2] == [0.0, 0.0, 1.0]
        && k.iter().flatten().all(|x| x.is_finite());
    if !ok {
        return Err(format!(
            "{what} is not a camera matrix [fx s cx; 0 fy cy; 0 0 1] with fx, fy > 0: {v:?}"
        ));
    }
    Ok(k)
}

/// `R` as written: 9 numbers (a matrix, checked to be a rotation) or 3 (a rotation vector).
fn rotation(v: &[f64], what: &str) -> std::result::Result<Mat3, String> {
    let r = match v.len() {
        9 => mat3(v),
        3 => rodrigues([v[0], v[1], v[2]]),
        n => {
            return Err(format!(
                "{what} has {n} numbers (a 3x3 matrix or a 3-vector)"
            ))
        }
    };
    // Rotation matrices are written with 6 to 17 digits: 1e-4 leaves room for that.
    let mut worst: f64 = 0.0;
    for i in 0..3 {
        for j in 0..3 {
            let dot: f64 = (0..3).map(|k| r[k][i] * r[k][j]).sum();
            worst = worst.max((dot - if i == j { 1.0 } else { 0.0 }).abs());
        }
    }
    let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
        - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
        + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
    if !(worst < 1e-4 && det > 0.0) {
        return Err(format!(
            "{what} is not a rotation (|R^T R - I| = {worst:.2e}, det {det:.4})"
        ));
    }
    Ok(r)
}

/// The rotation of a rotation vector (Rodrigues' formula, as OpenCV's `Rodrigues`).
pub fn rodrigues(r: [f64; 3]) -> Mat3 {
    let theta = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
    if theta < f64::EPSILON {
        return [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    }
    let (s, c) = theta.sin_cos();
    let c1 = 1.0 - c;
    let u = [r[0] / theta, r[1] / theta, r[2] / theta];
    let cross = [[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]];
    let mut m = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = c1 * u[i] * u[j] + s * cross[i][j] + if i == j { c } else { 0.0 };
        }
    }
    m
}

fn opencv(text: &str) -> std::result::Result<StereoRig, String> {
    let format = if text.contains("<opencv_storage") {
        "OpenCV XML"
    } else {
        "OpenCV YAML"
    };
    let k = |a: &str, b: &str| -> std::result::Result<Mat3, String> {
        let key = if matrix(text, a).is_some() { a } else { b };
        let v = need(text, key, 9, format).map_err(|e| match matrix(text, key) {
            None => format!("{format}: no {a} (or {b})"),
            Some(_) => e,
        })?;
        camera_matrix(&v, &format!("{format} {key}"))
    };
    let d = |key: &str| -> std::result::Result<Distortion, String> {
        let v = matrix(text, key).unwrap_or_default();
        Distortion::opencv(&v).map_err(|e| format!("{format} {key}: {e}"))
    };
    let r = matrix(text, "R").ok_or(format!("{format}: no R"))?;
    let t = need(text, "T", 3, format)?;
    Ok(StereoRig {
        left: Intrinsics {
            k: k("K1", "M1")?,
            distortion: d("D1")?,
        },
        right: Intrinsics {
            k: k("K2", "M2")?,
            distortion: d("D2")?,
        },
        rotation: rotation(&r, &format!("{format} R"))?,
        translation: finite3(&t, &format!("{format} T"))?,
        size: size_of(text).map_err(|e| format!("{format}: {e}"))?,
        unit: None,
        format,
    })
}

fn finite3(t: &[f64], what: &str) -> std::result::Result<[f64; 3], String> {
    if t.iter().any(|x| !x.is_finite()) || t.iter().all(|&x| x == 0.0) {
        return Err(format!("{what} must be finite and non-zero: {t:?}"));
    }
    Ok([t[0], t[1], t[2]])
}

/// The lines of Kalibr's top-level block `name:` (`cam0:`, `cam1:`).
fn block<'a>(text: &'a str, name: &str) -> Option<&'a str> {
    let mut start = None;
    let mut pos = 0;
    for line in text.split_inclusive('\n') {
        let top = !line.starts_with([' ', '\t']) && !line.trim().is_empty();
        if let Some(s) = start {
            if top {
                return Some(&text[s..pos]);
            }
        } else if top && line.trim_end().strip_suffix(':') == Some(name) {
            start = Some(pos + line.len());
        }
        pos += line.len();
    }
    start.map(|s| &text[s..])
}

fn kalibr_camera(
    b: &str,
    name: &str,
) -> std::result::Result<(Intrinsics, Option<(usize, usize)>), String> {
    let word = |key: &str| {
        b.lines().find_map(|l| {
            let r = l
                .trim_start()
                .strip_prefix(key)?
                .trim_start()
                .strip_prefix(':')?;
            Some(r.trim().trim_matches(['"', '\'']).to_string())
        })
    };
    let model = word("camera_model").unwrap_or_else(|| "pinhole".into());
    if model != "pinhole" {
        return Err(format!(
            "Kalibr {name}: camera_model {model} is not supported (pinhole only)"
        ));
    }
    let i = matrix(b, "intrinsics").ok_or(format!("Kalibr {name}: no intrinsics"))?;
    if i.len() != 4 {
        return Err(format!(
            "Kalibr {name}: intrinsics has {} numbers, expected 4 (fu fv pu pv)",
            i.len()
        ));
    }
    let k = camera_matrix(
        &[i[0], 0.0, i[2], 0.0, i[1], i[3], 0.0, 0.0, 1.0],
        &format!("Kalibr {name} intrinsics"),
    )?;
    let coeffs = matrix(b, "distortion_coeffs").unwrap_or_default();
    let dist_model = word("distortion_model").unwrap_or_else(|| "none".into());
    let distortion = match (dist_model.as_str(), coeffs.len()) {
        ("radtan", 4) => Distortion::opencv(&coeffs)?,
        ("equidistant", 4) => Distortion::Equidistant([coeffs[0], coeffs[1], coeffs[2], coeffs[3]]),
        ("none", _) => Distortion::none(),
        ("radtan" | "equidistant", n) => {
            return Err(format!(
                "Kalibr {name}: {dist_model} with {n} distortion_coeffs, expected 4"
            ))
        }
        (m, _) => {
            return Err(format!(
                "Kalibr {name}: distortion_model {m} is not supported (radtan, equidistant, none)"
            ))
        }
    };
    let size = match matrix(b, "resolution") {
        Some(v) if v.len() == 2 && v[0] >= 1.0 && v[1] >= 1.0 => {
            Some((v[0] as usize, v[1] as usize))
        }
        Some(v) => {
            return Err(format!(
                "Kalibr {name}: resolution {v:?} is not [width, height]"
            ))
        }
        None => None,
    };
    Ok((Intrinsics { k, distortion }, size))
}

fn kalibr(text: &str) -> std::result::Result<StereoRig, String> {
    let cam0 = block(text, "cam0").ok_or("Kalibr camchain: no cam0")?;
    let cam1 =
        block(text, "cam1").ok_or("Kalibr camchain: no cam1 (a stereo rig needs two cameras)")?;
    let (left, s0) = kalibr_camera(cam0, "cam0")?;
    let (right, s1) = kalibr_camera(cam1, "cam1")?;
    if s0 != s1 {
        return Err(format!(
            "Kalibr camchain: cam0 resolution {s0:?} differs from cam1's {s1:?}"
        ));
    }
    let t = matrix(cam1, "T_cn_cnm1").ok_or("Kalibr cam1: no T_cn_cnm1")?;
    if t.len() != 16 {
        return Err(format!(
            "Kalibr cam1: T_cn_cnm1 has {} numbers, expected 16 (4x4)",
            t.len()
        ));
    }
    Ok(StereoRig {
        left,
        right,
        rotation: rotation(
            &[t[0], t[1], t[2], t[4], t[5], t[6], t[8], t[9], t[10]],
            "Kalibr cam1 T_cn_cnm1",
        )?,
        translation: finite3(&[t[3], t[7], t[11]], "Kalibr cam1 T_cn_cnm1 translation")?,
        size: s0,
        unit: Some("m"),
        format: "Kalibr camchain",
    })
}

fn ros(text: &str) -> std::result::Result<RectifiedRig, String> {
    let f = "ROS camera_info";
    let two = |key: &str, n: usize| -> std::result::Result<Vec<Vec<f64>>, String> {
        let all = matrices(text, key);
        if all.len() != 2 {
            return Err(format!(
                "{f}: {} {key} entries, expected 2 (left, then right; one file or two)",
                all.len()
            ));
        }
        for v in &all {
            if v.len() != n {
                return Err(format!("{f}: {key} has {} numbers, expected {n}", v.len()));
            }
        }
        Ok(all)
    };
    let k = two("camera_matrix", 9)?;
    let r = two("rectification_matrix", 9)?;
    let p = two("projection_matrix", 12)?;
    let d = matrices(text, "distortion_coefficients");
    let models: Vec<String> = text
        .lines()
        .filter_map(|l| {
            let v = l
                .trim_start()
                .strip_prefix("distortion_model")?
                .trim_start()
                .strip_prefix(':')?;
            Some(v.trim().trim_matches(['"', '\'']).to_string())
        })
        .collect();
    if d.len() != 2 || models.len() != 2 {
        return Err(format!(
            "{f}: {} distortion_coefficients and {} distortion_model entries, expected 2 of each",
            d.len(),
            models.len()
        ));
    }
    let mut cams = Vec::new();
    for side in 0..2 {
        let name = ["left", "right"][side];
        let distortion = match models[side].as_str() {
            "plumb_bob" | "rational_polynomial" | "radtan" => Distortion::opencv(&d[side]),
            "equidistant" | "fisheye" if d[side].len() == 4 => {
                let c = &d[side];
                Ok(Distortion::Equidistant([c[0], c[1], c[2], c[3]]))
            }
            m => Err(format!(
                "distortion_model {m} with {} coefficients is not supported",
                d[side].len()
            )),
        }
        .map_err(|e| format!("{f} {name}: {e}"))?;
        let pv = &p[side];
        cams.push(RectifiedCamera {
            intrinsics: Intrinsics {
                k: camera_matrix(&k[side], &format!("{f} {name} camera_matrix"))?,
                distortion,
            },
            rotation: rotation(&r[side], &format!("{f} {name} rectification_matrix"))?,
            projection: [
                [pv[0], pv[1], pv[2], pv[3]],
                [pv[4], pv[5], pv[6], pv[7]],
                [pv[8], pv[9], pv[10], pv[11]],
            ],
        });
    }
    let widths = matrices(text, "image_width");
    let heights = matrices(text, "image_height");
    let size = match (widths.first(), heights.first()) {
        (Some(w), Some(h)) if w.len() == 1 && h.len() == 1 && w[0] >= 1.0 && h[0] >= 1.0 => {
            Some((w[0] as usize, h[0] as usize))
        }
        _ => None,
    };
    if widths.len() == 2
        && heights.len() == 2
        && (widths[0] != widths[1] || heights[0] != heights[1])
    {
        return Err(format!("{f}: the two cameras' image sizes differ"));
    }
    let right = cams.pop().expect("two cameras");
    let left = cams.pop().expect("two cameras");
    let rig = RectifiedRig {
        left,
        right,
        size,
        unit: None,
        format: f,
    };
    rig.calibration()?;
    Ok(rig)
}
