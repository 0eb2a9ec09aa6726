//! Stereo calibration from the files users already have, detected by content:
//!
//! - Middlebury `calib.txt`: `cam0=[f 0 cx; 0 f cy; 0 0 1]`, `cam1=[...]`, `doffs=`,
//!   `baseline=` (millimetres);
//! - KITTI `calib_cam_to_cam.txt`: `P_rect_02:` and `P_rect_03:` (3x4, row-major); the
//!   baseline is `(P02[3] - P03[3]) / f` in metres, `doffs` the difference of the principal
//!   points;
//! - OpenCV `FileStorage` YAML or XML of `stereoRectify` (`P1` / `P2`) or ROS
//!   `camera_info` style YAML with a left and a right `projection_matrix` (the right one's
//!   `Tx = -f B`);
//! - JSON: stereodemo's (`fx`, `cx0`, `cx1`, `cy`, `baseline_meters`) and this repository's
//!   `data/*/calib.json` (`focal_px`, `cx_left_px`, `cy_px`, `doffs_px`, `baseline_mm`, or
//!   `baseline` with `unit` as `rectify --out-calib` writes it).
//!
//! Units: focal length and principal point in pixels, the baseline in the file's unit
//! (depth and points come out in it), `doffs` in pixels: `Z = f B / (d + doffs)`.

use std::path::Path;

use crate::error::{Error, Result};

/// The geometry of a rectified stereo pair, what depth and point clouds need.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Calibration {
    /// Focal length in pixels (rectified, both cameras).
    pub focal: f64,
    /// Principal point of the left camera, pixels.
    pub cx: f64,
    /// Principal point row, pixels.
    pub cy: f64,
    /// Distance between the camera centres, in the unit depth is wanted in.
    pub baseline: f64,
    /// `cx_right - cx_left` in pixels (Middlebury `doffs`): `Z = f B / (d + doffs)`.
    pub doffs: f64,
    /// The unit of `baseline` as the file states it (`mm`, `m`), when it says.
    pub unit: Option<&'static str>,
    /// Which format the file was read as.
    pub format: &'static str,
}

impl Calibration {
    /// Reads a calibration file, the format detected by its content; errors name the file
    /// and the missing or bad field.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Self::parse(&text).map_err(|m| Error::bad_file(path, m))
    }

    /// [`Calibration::read`] on the text of a file.
    pub fn parse(text: &str) -> std::result::Result<Self, String> {
        let t = text.trim_start();
        let cal = if t.starts_with('{') {
            json(t)?
        } else if text.contains("cam0=") || text.contains("cam0 =") {
            middlebury(text)?
        } else if text.contains("P_rect_02") {
            kitti(text)?
        } else if text.contains("projection_matrix") || matrix(text, "P1").is_some() {
            yaml(text)?
        } else {
            return Err(
                "not a calibration this tool reads (Middlebury calib.txt, KITTI \
                 calib_cam_to_cam.txt, OpenCV / ROS YAML with two projection matrices, \
                 stereodemo or guided-stereo JSON)"
                    .into(),
            );
        };
        cal.validate()?;
        Ok(cal)
    }

    /// Checks the values: focal length and baseline finite and > 0, the others finite.
    pub fn validate(&self) -> std::result::Result<(), String> {
        for (name, v, positive) in [
            ("focal length", self.focal, true),
            ("cx", self.cx, false),
            ("cy", self.cy, false),
            ("baseline", self.baseline, true),
            ("doffs", self.doffs, false),
        ] {
            if !v.is_finite() || (positive && v <= 0.0) {
                return Err(format!(
                    "{} calibration: {name} is {v} (must be finite{})",
                    self.format,
                    if positive { " and > 0" } else { "" }
                ));
            }
        }
        Ok(())
    }
}

/// The numbers of `s`, split at whitespace, commas, semicolons and brackets.
fn numbers(s: &str) -> std::result::Result<Vec<f64>, String> {
    s.split(|c: char| c.is_whitespace() || matches!(c, ',' | ';' | '[' | ']'))
        .filter(|t| !t.is_empty())
        .map(|t| {
            t.parse::<f64>()
                .map_err(|_| format!("'{t}' is not a number"))
        })
        .collect()
}

/// The value after `key=` (Middlebury) or `key:` (KITTI) at the start of a line.
fn field<'a>(text: &'a str, key: &str, sep: char) -> Option<&'a str> {
    text.lines().find_map(|l| {
        let (k, v) = l.split_once(sep)?;
        (k.trim() == key).then_some(v.trim())
    })
}

fn middlebury(text: &str) -> std::result::Result<Calibration, String> {
    let get = |key: &str| field(text, key, '=').ok_or(format!("Middlebury calib.txt: no '{key}='"));
    let cam0 = numbers(get("cam0")?).map_err(|e| format!("Middlebury cam0: {e}"))?;
    if cam0.len() != 9 {
        return Err(format!(
            "Middlebury cam0: {} numbers, expected 9 (a 3x3 matrix)",
            cam0.len()
        ));
    }
    let one = |key: &str| -> std::result::Result<f64, String> {
        get(key)?
            .parse()
            .map_err(|_| format!("Middlebury {key}: not a number"))
    };
    // doffs = cx1 - cx0; the file states it (and cam1) itself.
    Ok(Calibration {
        focal: cam0[0],
        cx: cam0[2],
        cy: cam0[5],
        baseline: one("baseline")?,
        doffs: one("doffs")?,
        unit: Some("mm"),
        format: "Middlebury",
    })
}

fn kitti(text: &str) -> std::result::Result<Calibration, String> {
    let p = |key: &str| -> std::result::Result<Vec<f64>, String> {
        let v = field(text, key, ':').ok_or(format!("KITTI calibration: no '{key}:'"))?;
        let v = numbers(v).map_err(|e| format!("KITTI {key}: {e}"))?;
        if v.len() != 12 {
            return Err(format!(
                "KITTI {key}: {} numbers, expected 12 (3x4)",
                v.len()
            ));
        }
        Ok(v)
    };
    let (l, r) = (p("P_rect_02")?, p("P_rect_03")?);
    from_projections(&l, &r, "KITTI", Some("m"))
}

/// Focal length, principal point, baseline and `doffs` of two rectified 3x4 projection
/// matrices (row-major): `P[3] = -f B_x` of each camera relative to the rectified origin.
fn from_projections(
    l: &[f64],
    r: &[f64],
    format: &'static str,
    unit: Option<&'static str>,
) -> std::result::Result<Calibration, String> {
    let f = l[0];
    if f == 0.0 || !f.is_finite() {
        return Err(format!(
            "{format}: the left projection matrix has focal length {f}"
        ));
    }
    Ok(Calibration {
        focal: f,
        cx: l[2],
        cy: l[6],
        baseline: (l[3] - r[3]) / f,
        doffs: r[2] - l[2],
        unit,
        format,
    })
}

/// The numbers of matrix `key`: OpenCV YAML (`key: !!opencv-matrix` ... `data: [...]`) or a
/// ROS field (`key:` ... `data: [...]`), a YAML list on the key's line (`key: [...]`), or
/// OpenCV XML (`<key type_id="opencv-matrix">` ... `<data>...</data>`).
pub(crate) fn matrix(text: &str, key: &str) -> Option<Vec<f64>> {
    matrices(text, key).into_iter().next()
}

/// Every occurrence of matrix `key`, in order (two ROS `camera_info` files read as one).
pub(crate) fn matrices(text: &str, key: &str) -> Vec<Vec<f64>> {
    let mut out = Vec::new();
    // XML
    let open = format!("<{key}");
    let mut rest = text;
    while let Some(i) = rest.find(&open) {
        let after = &rest[i + open.len()..];
        rest = after;
        if !after.starts_with([' ', '>', '\t', '\n']) {
            continue;
        }
        let end = after.find(&format!("</{key}>")).unwrap_or(after.len());
        let body = &after[..end];
        if let (Some(a), Some(b)) = (body.find("<data>"), body.find("</data>")) {
            if let Ok(v) = numbers(&body[a + 6..b]) {
                out.push(v);
            }
        } else if let Some(gt) = body.find('>') {
            // A plain sequence: <T>1 2 3</T>
            if let Ok(v) = numbers(&body[gt + 1..]) {
                out.push(v);
            }
        }
    }
    if !out.is_empty() {
        return out;
    }
    // YAML: lines `key:` at any indentation.
    let mut pos = 0;
    for line in text.split_inclusive('\n') {
        let at = pos;
        pos += line.len();
        let t = line.trim_start();
        let Some(r) = t.strip_prefix(key) else {
            continue;
        };
        let r = r.trim_start();
        let Some(value) = r.strip_prefix(':') else {
            continue;
        };
        let value = value.trim();
        if !value.is_empty() && !value.starts_with('[') {
            if let Ok(v) = numbers(value) {
                out.push(v);
                continue;
            }
        }
        if value.starts_with('[') {
            if let Some(v) = bracketed(&text[at..]) {
                out.push(v);
            }
            continue;
        }
        // The block under the key: `data: [...]` (OpenCV, ROS) or `- [...]` rows (Kalibr).
        let indent = line.len() - t.len();
        let mut block = String::new();
        for next in text[pos..].lines() {
            let ni = next.len() - next.trim_start().len();
            if !next.trim().is_empty() && ni <= indent && !next.trim_start().starts_with('-') {
                break;
            }
            block.push_str(next);
            block.push('\n');
        }
        if let Some(d) = block.find("data") {
            if let Some(v) = bracketed(&block[d..]) {
                out.push(v);
            }
        } else if block.trim_start().starts_with('-') {
            let rows: String = block
                .lines()
                .map(|l| l.trim_start().strip_prefix('-').unwrap_or(l))
                .collect::<Vec<_>>()
                .join("\n");
            if let Ok(v) = numbers(&rows) {
                out.push(v);
            }
        }
    }
    out
}

/// The numbers between the first `[` of `text` and its `]` (nested brackets flattened).
fn bracketed(text: &str) -> Option<Vec<f64>> {
    let open = text.find('[')?;
    let mut depth = 0;
    for (i, c) in text[open..].char_indices() {
        match c {
            '[' => depth += 1,
            ']' => {
                depth -= 1;
                if depth == 0 {
                    return numbers(&text[open..open + i]).ok();
                }
            }
            _ => {}
        }
    }
    None
}

fn yaml(text: &str) -> std::result::Result<Calibration, String> {
    let check = |v: Vec<f64>, what: &str| {
        if v.len() == 12 {
            Ok(v)
        } else {
            Err(format!(
                "YAML {what}: {} numbers, expected 12 (3x4)",
                v.len()
            ))
        }
    };
    let format = if text.contains("<opencv_storage") {
        "OpenCV XML"
    } else {
        "OpenCV YAML"
    };
    if let Some(p1) = matrix(text, "P1") {
        let p2 = matrix(text, "P2").ok_or(format!(
            "{format}: P1 but no P2 (the right camera's projection matrix)"
        ))?;
        return from_projections(&check(p1, "P1")?, &check(p2, "P2")?, format, None);
    }
    // ROS camera_info style: the left camera's projection_matrix first, then the right's.
    let mut lists = matrices(text, "projection_matrix");
    match lists.len() {
        2 => {
            let r = check(lists.pop().expect("two"), "right projection_matrix")?;
            let l = check(lists.pop().expect("one"), "left projection_matrix")?;
            from_projections(&l, &r, "ROS YAML", None)
        }
        n => Err(format!(
            "ROS YAML: {n} projection_matrix entries, expected 2 (left, then right)"
        )),
    }
}

fn json(text: &str) -> std::result::Result<Calibration, String> {
    let v: serde_json::Value = serde_json::from_str(text).map_err(|e| format!("JSON: {e}"))?;
    let num = |key: &str| v.get(key).and_then(|x| x.as_f64());
    if v.get("focal_px").is_some() {
        let need =
            |key: &str| num(key).ok_or(format!("guided-stereo calib.json: no number '{key}'"));
        return Ok(Calibration {
            focal: need("focal_px")?,
            cx: need("cx_left_px")?,
            cy: need("cy_px")?,
            // `baseline_mm`, or (as `rectify --out-calib` writes it) `baseline` in `unit`.
            baseline: match num("baseline_mm") {
                Some(b) => b,
                None => num("baseline")
                    .ok_or("guided-stereo calib.json: no number 'baseline_mm' (or 'baseline')")?,
            },
            doffs: num("doffs_px").unwrap_or(0.0),
            unit: match (v.get("baseline_mm"), v.get("unit").and_then(|u| u.as_str())) {
                (Some(_), _) | (None, Some("mm")) => Some("mm"),
                (None, Some("m")) => Some("m"),
                _ => None,
            },
            format: "guided-stereo JSON",
        });
    }
    let need = |key: &str| num(key).ok_or(format!("stereodemo JSON: no number '{key}'"));
    let cx0 = need("cx0")?;
    Ok(Calibration {
        focal: need("fx")?,
        cx: cx0,
        cy: need("cy")?,
        baseline: need("baseline_meters")?,
        doffs: num("cx1").map_or(0.0, |cx1| cx1 - cx0),
        unit: Some("m"),
        format: "stereodemo JSON",
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_format_gives_the_same_geometry() {
        // One camera (f 700, cx 300, cy 200, doffs 12, baseline 0.1 m = 100 mm) in each format.
        let middlebury = "cam0=[700 0 300; 0 700 200; 0 0 1]\ncam1=[700 0 312; 0 700 200; 0 0 1]\ndoffs=12\nbaseline=100\nwidth=640\nheight=480\nndisp=128\n";
        let kitti = "calib_time: 09-Jan-2012 13:57:47\nP_rect_02: 7.0e+02 0 3.0e+02 0 0 7.0e+02 2.0e+02 0 0 0 1 0\nP_rect_03: 700 0 312 -70 0 700 200 0 0 0 1 0\n";
        let opencv = "%YAML:1.0\nP1: !!opencv-matrix\n   rows: 3\n   cols: 4\n   dt: d\n   data: [ 700., 0., 300., 0., 0., 700., 200., 0., 0., 0., 1., 0. ]\nP2: !!opencv-matrix\n   rows: 3\n   cols: 4\n   dt: d\n   data: [ 700., 0., 312., -70., 0., 700., 200., 0., 0., 0., 1., 0. ]\n";
        let ros = "left:\n  image_width: 640\n  projection_matrix:\n    rows: 3\n    cols: 4\n    data: [700, 0, 300, 0, 0, 700, 200, 0, 0, 0, 1, 0]\nright:\n  projection_matrix:\n    rows: 3\n    cols: 4\n    data: [700, 0, 312, -70, 0, 700, 200, 0, 0, 0, 1, 0]\n";
        let stereodemo = r#"{"width": 640, "height": 480, "baseline_meters": 0.1, "fx": 700, "fy": 700, "cx0": 300, "cx1": 312, "cy": 200}"#;
        let ours = r#"{"focal_px": 700, "cx_left_px": 300, "cy_px": 200, "doffs_px": 12, "baseline_mm": 100}"#;
        for (text, format, baseline) in [
            (middlebury, "Middlebury", 100.0),
            (kitti, "KITTI", 0.1),
            (opencv, "OpenCV YAML", 0.1),
            (ros, "ROS YAML", 0.1),
            (stereodemo, "stereodemo JSON", 0.1),
            (ours, "guided-stereo JSON", 100.0),
        ] {
            let c = Calibration::parse(text).unwrap_or_else(|e| panic!("{format}: {e}"));
            assert_eq!(c.format, format);
            assert_eq!((c.focal, c.cx, c.cy), (700.0, 300.0, 200.0), "{format}");
            assert!(
                (c.baseline - baseline).abs() < 1e-12,
                "{format}: {}",
                c.baseline
            );
            assert!((c.doffs - 12.0).abs() < 1e-12, "{format}: {}", c.doffs);
        }
    }

    #[test]
    fn missing_or_bad_fields_are_named() {
        for (text, want) in [
            (
                "cam0=[700 0 300; 0 700 200; 0 0 1]\ndoffs=1\n",
                "'baseline='",
            ),
            (
                "cam0=[700 0 300; 0 700]\nbaseline=1\ndoffs=0\n",
                "cam0: 5 numbers",
            ),
            (
                "P_rect_02: 700 0 300 0 0 700 200 0 0 0 1 0\n",
                "'P_rect_03:'",
            ),
            (
                "P1: !!opencv-matrix\n data: [700, 0, 300, 0, 0, 700, 200, 0, 0, 0, 1, 0]\n",
                "no P2",
            ),
            (r#"{"fx": 700, "cx0": 300, "baseline_meters": 0.1}"#, "'cy'"),
            (
                r#"{"fx": 700, "cx0": 300, "cy": 200, "baseline_meters": -0.1}"#,
                "baseline is -0.1",
            ),
            ("focal=700\n", "not a calibration"),
        ] {
            let e = Calibration::parse(text).unwrap_err();
            assert!(e.contains(want), "{want}: {e}");
        }
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("calib.txt");
        std::fs::write(&p, "cam0=[1 0 0; 0 1 0; 0 0 1]\n").unwrap();
        let e = Calibration::read(&p).unwrap_err().to_string();
        assert!(e.contains("calib.txt") && e.contains("baseline"), "{e}");
    }

    #[test]
    fn the_bundled_pairs_calibrations_read() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("data");
        let m = Calibration::read(&root.join("motorcycle/calib.json")).unwrap();
        assert_eq!((m.focal, m.doffs, m.baseline), (994.978, 31.086, 193.001));
        let o = Calibration::read(&root.join("oakd_desk/calib.json")).unwrap();
        assert_eq!((o.baseline, o.doffs, o.unit), (0.075, 0.0, Some("m")));
    }
}
