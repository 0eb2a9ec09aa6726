//! Dense disparity maps: the type, the file formats (KITTI 16-bit PNG, PFM), the colour map
//! and the conversion to depth. Every writer is atomic (temporary file, then rename).

use std::path::Path;

use crate::error::{Error, Result};
use crate::io::atomic::{save_image, write_atomic};
use crate::io::colormap::{ColorRange, Colormap};
use crate::io::image::write_u16_png;
use crate::io::legend::{add_legend, LegendScale};

/// A disparity map for the left view, in pixels, row-major `H x W`.
/// Invalid pixels (in ground truth) are `NaN`; predictions are always finite.
#[derive(Debug, Clone, PartialEq)]
pub struct Disparity {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// One value per pixel.
    pub data: Vec<f32>,
}

impl Disparity {
    /// Wraps `data` (length `width * height`).
    pub fn new(width: usize, height: usize, data: Vec<f32>) -> Result<Self> {
        if data.len() != width * height {
            return Err(Error::invalid(
                "disparity",
                format!("{} values for {width}x{height}", data.len()),
            ));
        }
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// Value at (`x`, `y`).
    pub fn get(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }

    /// Whether a ground-truth value counts (finite and > 0).
    pub fn is_valid(v: f32) -> bool {
        v.is_finite() && v > 0.0
    }

    /// The map mirrored left to right (column `x` becomes `W - 1 - x`).
    pub fn mirrored(&self) -> Self {
        let mut data = Vec::with_capacity(self.data.len());
        for row in self.data.chunks_exact(self.width) {
            data.extend(row.iter().rev());
        }
        Self { data, ..*self }
    }

    /// Crops the rectangle at (`x`, `y`) of size `w x h`.
    pub fn crop(&self, x: usize, y: usize, w: usize, h: usize) -> Result<Self> {
        if x + w > self.width || y + h > self.height {
            return Err(Error::invalid(
                "crop",
                format!(
                    "{w}x{h} at ({x}, {y}) outside {}x{}",
                    self.width, self.height
                ),
            ));
        }
        let mut data = Vec::with_capacity(w * h);
        for row in y..y + h {
            data.extend_from_slice(&self.data[row * self.width + x..row * self.width + x + w]);
        }
        Self::new(w, h, data)
    }

    /// Reads ground truth or hints: a 16-bit PNG with `d = value / 256` (0 = invalid), or a
    /// PFM (0, NaN and inf invalid). Invalid pixels become NaN.
    pub fn read(path: &Path) -> Result<Self> {
        let is_pfm = path
            .extension()
            .map(|e| e.eq_ignore_ascii_case("pfm"))
            .unwrap_or(false);
        if is_pfm {
            read_pfm(path)
        } else {
            read_kitti_png(path)
        }
    }

    /// Writes a KITTI disparity PNG: uint16 `round(d * 256)`, 0 = invalid.
    pub fn write_kitti_png(&self, path: &Path) -> Result<()> {
        let raw: Vec<u16> = self
            .data
            .iter()
            .map(|&d| {
                if Self::is_valid(d) {
                    (d as f64 * 256.0).round().clamp(1.0, 65535.0) as u16
                } else {
                    0
                }
            })
            .collect();
        write_u16_png(path, self.width, self.height, raw)
    }

    /// Writes a little-endian grey PFM (`Pf`, scale -1, rows bottom-to-top). Invalid = inf.
    pub fn write_pfm(&self, path: &Path) -> Result<()> {
        let invalid_as_inf = |v: f32| if v.is_nan() { f32::INFINITY } else { v };
        write_pfm_values(path, self.width, self.height, &self.data, invalid_as_inf)
    }

    /// Writes a colour-mapped PNG with `map`, scaled to `range` (by default the map's own
    /// range of these values, [`ColorRange::of`]); invalid pixels are black. With a
    /// `legend`, a colour bar labelled in its scale is added below the picture.
    pub fn write_color(
        &self,
        path: &Path,
        map: Colormap,
        range: Option<ColorRange>,
        legend: Option<LegendScale>,
    ) -> Result<()> {
        let range = range
            .or_else(|| ColorRange::of(&self.data, map))
            .unwrap_or(ColorRange { min: 0.0, max: 1.0 });
        let rgb = map.paint(&self.data, range);
        let (rgb, height) = match legend {
            Some(scale) => add_legend(rgb, self.width, self.height, map, range, scale),
            None => (rgb, self.height),
        };
        let img = image::RgbImage::from_raw(self.width as u32, height as u32, rgb).expect("size");
        save_image(&image::DynamicImage::ImageRgb8(img), path)
    }

    /// Depth `Z = focal * baseline / (d + doffs)` (same unit as `baseline`); invalid or
    /// non-positive disparities give NaN.
    pub fn to_depth(&self, focal_px: f32, baseline: f32, doffs: f32) -> Disparity {
        let data = self
            .data
            .iter()
            .map(|&d| {
                let den = d + doffs;
                if d.is_finite() && den > 0.0 {
                    focal_px * baseline / den
                } else {
                    f32::NAN
                }
            })
            .collect();
        Disparity {
            width: self.width,
            height: self.height,
            data,
        }
    }
}

fn read_kitti_png(path: &Path) -> Result<Disparity> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    Disparity::decode_kitti_png(bytes, path)
}

impl Disparity {
    /// Decodes a KITTI disparity PNG from bytes (`d = value / 256`, 0 = invalid -> NaN);
    /// `origin` names them in errors.
    pub fn decode_kitti_png(bytes: Vec<u8>, origin: &Path) -> Result<Disparity> {
        let (w, h, raw) =
            crate::io::image::decode_u16_png(bytes, origin, "a disparity PNG (value = d * 256)")?;
        let data = raw
            .into_iter()
            .map(|v| if v == 0 { f32::NAN } else { v as f32 / 256.0 })
            .collect();
        Disparity::new(w, h, data)
    }
}

/// Writes `map(v)` of each value of `data` (`h x w`, row-major) as a little-endian grey PFM
/// (`Pf`, scale -1, rows bottom-to-top), atomically: the one PFM writer (disparity, depth,
/// confidence).
pub(crate) fn write_pfm_values(
    path: &Path,
    w: usize,
    h: usize,
    data: &[f32],
    map: impl Fn(f32) -> f32,
) -> Result<()> {
    let mut out = format!("Pf\n{w} {h}\n-1.0\n").into_bytes();
    out.reserve(4 * data.len());
    for row in (0..h).rev() {
        for &v in &data[row * w..(row + 1) * w] {
            out.extend_from_slice(&map(v).to_le_bytes());
        }
    }
    write_atomic(path, &out)
}

/// Reads a PFM file (`Pf` grey; `PF` colour is rejected), either endianness, rows stored
/// bottom-to-top. 0, NaN, inf and negative values become NaN (invalid).
pub fn read_pfm(path: &Path) -> Result<Disparity> {
    let mut d = read_pfm_raw(path)?;
    for v in &mut d.data {
        if !Disparity::is_valid(*v) {
            *v = f32::NAN;
        }
    }
    Ok(d)
}

/// Reads a PFM file as stored (rows put top-to-bottom), without marking invalid values.
pub(crate) fn read_pfm_raw(path: &Path) -> Result<Disparity> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let bad = |m: &str| Error::bad_file(path, format!("not a valid PFM file: {m}"));
    let mut fields = Vec::new();
    let mut pos = 0;
    // Three whitespace-separated header tokens after the magic, then one whitespace byte.
    while fields.len() < 4 {
        while pos < bytes.len() && bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        let start = pos;
        while pos < bytes.len() && !bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        if start == pos || pos - start > 32 {
            return Err(bad("truncated header"));
        }
        fields.push(String::from_utf8_lossy(&bytes[start..pos]).into_owned());
    }
    pos += 1; // the single whitespace after the scale
    match fields[0].as_str() {
        "Pf" => {}
        "PF" => {
            return Err(Error::bad_file(
                path,
                "colour PFM (PF) is not a disparity map; expected grey 'Pf'",
            ))
        }
        _ => return Err(bad("missing 'Pf' magic")),
    }
    let w: usize = fields[1].parse().map_err(|_| bad("bad width"))?;
    let h: usize = fields[2].parse().map_err(|_| bad("bad height"))?;
    let scale: f32 = fields[3].parse().map_err(|_| bad("bad scale"))?;
    let need = w
        .checked_mul(h)
        .and_then(|n| n.checked_mul(4))
        .ok_or_else(|| bad("size overflow"))?;
    if w == 0 || h == 0 || pos > bytes.len() || bytes.len() - pos < need {
        return Err(bad(&format!(
            "expected {need} bytes of data for {w}x{h}, found {}",
            bytes.len().saturating_sub(pos)
        )));
    }
    let little = scale < 0.0;
    let mut data = vec![0f32; w * h];
    for (i, chunk) in bytes[pos..pos + need].chunks_exact(4).enumerate() {
        let b = [chunk[0], chunk[1], chunk[2], chunk[3]];
        let v = if little {
            f32::from_le_bytes(b)
        } else {
            f32::from_be_bytes(b)
        };
        let (row, col) = (h - 1 - i / w, i % w);
        data[row * w + col] = v;
    }
    Disparity::new(w, h, data)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pfm_and_png_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let d = Disparity::new(3, 2, vec![1.5, f32::NAN, 3.25, 10.0, 0.5, 191.0]).unwrap();
        let pfm = dir.path().join("d.pfm");
        d.write_pfm(&pfm).unwrap();
        let back = Disparity::read(&pfm).unwrap();
        assert_eq!(back.data[0], 1.5);
        assert!(back.data[1].is_nan());
        assert_eq!(back.data[5], 191.0);
        let png = dir.path().join("d.png");
        d.write_kitti_png(&png).unwrap();
        let back = Disparity::read(&png).unwrap();
        assert_eq!(back.data[2], 3.25);
        assert!(back.data[1].is_nan());
        assert_eq!(back.data[4], 0.5);
    }

    #[test]
    fn truncated_pfm_is_an_error_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.pfm");
        std::fs::write(&p, b"Pf\n10 10\n-1.0\n\0\0\0\0").unwrap();
        let e = Disparity::read(&p).unwrap_err().to_string();
        assert!(
            e.contains("t.pfm") && e.contains("expected 400 bytes"),
            "{e}"
        );
    }
}
