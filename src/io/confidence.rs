//! Confidence maps: one value in [0, 1] per pixel of a disparity map (how much of the
//! network's probability lies near its estimate, see [`crate::inference::confidence`]), and
//! their files: PFM (the values as they are) or 16-bit grey PNG (`round(c * 65535)`).

use std::path::Path;

use crate::error::{Error, Result};
use crate::io::disparity::{read_pfm_raw, write_pfm_values};
use crate::io::image::{read_u16_png, write_u16_png};

/// A confidence map for the left view, row-major `H x W`, values in [0, 1].
#[derive(Debug, Clone, PartialEq)]
pub struct Confidence {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// One value per pixel.
    pub data: Vec<f32>,
}

/// The scale of the 16-bit PNG: 1.0 is stored as 65535.
const PNG_SCALE: f32 = 65535.0;

impl Confidence {
    /// Wraps `data` (length `width * height`, every value in [0, 1]).
    pub fn new(width: usize, height: usize, data: Vec<f32>) -> Result<Self> {
        if data.len() != width * height {
            return Err(Error::invalid(
                "confidence",
                format!("{} values for {width}x{height}", data.len()),
            ));
        }
        if let Some(v) = data.iter().find(|v| !(0.0..=1.0).contains(*v)) {
            return Err(Error::invalid(
                "confidence",
                format!("{v} is outside [0, 1]"),
            ));
        }
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// Writes the map by the extension of `path`: `.pfm` (values as they are), otherwise a
    /// 16-bit grey PNG of `round(c * 65535)`.
    pub fn write(&self, path: &Path) -> Result<()> {
        if is_pfm(path) {
            return write_pfm_values(path, self.width, self.height, &self.data, |c| c);
        }
        let raw: Vec<u16> = self
            .data
            .iter()
            .map(|&c| (c * PNG_SCALE).round() as u16)
            .collect();
        write_u16_png(path, self.width, self.height, raw)
    }

    /// Reads a map written by [`Confidence::write`] (PFM, or 16-bit PNG scaled by 65535); a
    /// value outside [0, 1] is an error naming the file.
    pub fn read(path: &Path) -> Result<Self> {
        let (w, h, data) = if is_pfm(path) {
            let d = read_pfm_raw(path)?;
            (d.width, d.height, d.data)
        } else {
            let (w, h, raw) = read_u16_png(path, "a confidence PNG (value = c * 65535)")?;
            (
                w,
                h,
                raw.into_iter().map(|v| v as f32 / PNG_SCALE).collect(),
            )
        };
        Self::new(w, h, data).map_err(|e| Error::bad_file(path, e.to_string()))
    }
}

fn is_pfm(path: &Path) -> bool {
    path.extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("pfm"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn confidence_round_trips_through_pfm_and_png_and_rejects_bad_values() {
        let dir = tempfile::tempdir().unwrap();
        let c = Confidence::new(3, 2, vec![0.0, 0.25, 0.5, 0.75, 1.0, 0.123456]).unwrap();
        let pfm = dir.path().join("c.pfm");
        c.write(&pfm).unwrap();
        assert_eq!(Confidence::read(&pfm).unwrap(), c);
        let png = dir.path().join("c.png");
        c.write(&png).unwrap();
        let back = Confidence::read(&png).unwrap();
        for (a, b) in back.data.iter().zip(&c.data) {
            assert!((a - b).abs() <= 0.5 / 65535.0, "{a} vs {b}");
        }
        assert_eq!(back.data[4], 1.0);
        let e = Confidence::new(2, 1, vec![0.5, 1.5])
            .unwrap_err()
            .to_string();
        assert!(e.contains("1.5") && e.contains("outside [0, 1]"), "{e}");
        let e = Confidence::new(2, 2, vec![0.5]).unwrap_err().to_string();
        assert!(e.contains("1 values for 2x2"), "{e}");
        // A PFM of a disparity map (values > 1) is not a confidence map.
        let d = crate::io::disparity::Disparity::new(1, 1, vec![12.0]).unwrap();
        let bad = dir.path().join("d.pfm");
        d.write_pfm(&bad).unwrap();
        let e = Confidence::read(&bad).unwrap_err().to_string();
        assert!(e.contains("d.pfm") && e.contains("12"), "{e}");
    }
}
