//! Reading stereo images into RGB float arrays, with clear errors for unusable files.

use std::path::Path;

use crate::error::{Error, Result};
use crate::io::atomic::save_image;

/// A `[0, 1]` channel value as the 8-bit value it was read from (rounded; out-of-range
/// values saturate, NaN gives 0). Branch-free so that loops over it vectorise: `max` and
/// `min` map NaN to 0 and bound the value, so the integer conversion needs no saturation
/// checks (with `clamp` and `as`, each value took NaN and range tests: scalar code).
#[inline(always)]
#[allow(clippy::manual_clamp)] // `clamp` keeps NaN, which is what this avoids
pub(crate) fn unit_to_u8(v: f32) -> u8 {
    let x = (v * 255.0 + 0.5).max(0.0).min(255.0);
    // SAFETY: `x` is finite and within 0..=255 (`max` returns 0 for NaN), so it fits i32.
    unsafe { x.to_int_unchecked::<i32>() as u8 }
}

/// An RGB image with channel values in `[0, 1]`, row-major `H x W x 3`.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Interleaved RGB values in `[0, 1]`, `height * width * 3` of them.
    pub data: Vec<f32>,
}

impl RgbImage {
    /// Builds an image from interleaved 8-bit RGB bytes (as the official code sees a PNG).
    pub fn from_rgb8(width: usize, height: usize, bytes: &[u8]) -> Result<Self> {
        if bytes.len() != width * height * 3 {
            return Err(Error::invalid(
                "image",
                format!(
                    "{} bytes for a {width}x{height} RGB image (expected {})",
                    bytes.len(),
                    width * height * 3
                ),
            ));
        }
        Ok(Self {
            width,
            height,
            data: bytes.iter().map(|&b| b as f32 / 255.0).collect(),
        })
    }

    /// The 8-bit values (rounded), as used by the colour tests of sparsity expansion.
    pub fn to_rgb8(&self) -> Vec<u8> {
        // `as u8` saturates (negative -> 0, > 255 -> 255); + 0.5 rounds the non-negative rest.
        use rayon::prelude::*;
        self.data.par_iter().map(|&v| unit_to_u8(v)).collect()
    }

    /// Writes the image as an 8-bit RGB PNG (values rounded), atomically.
    pub fn write_png(&self, path: &Path) -> Result<()> {
        let img = image::RgbImage::from_raw(self.width as u32, self.height as u32, self.to_rgb8())
            .ok_or_else(|| Error::invalid("image", "data length does not match its size"))?;
        save_image(&image::DynamicImage::ImageRgb8(img), path)
    }

    /// The image mirrored left to right (column `x` becomes `W - 1 - x`).
    pub fn mirrored(&self) -> Self {
        let mut data = Vec::with_capacity(self.data.len());
        for row in self.data.chunks_exact(3 * self.width) {
            for px in row.chunks_exact(3).rev() {
                data.extend_from_slice(px);
            }
        }
        Self { data, ..*self }
    }

    /// Crops the rectangle at (`x`, `y`) of size `w x h`.
    pub fn crop(&self, x: usize, y: usize, w: usize, h: usize) -> Result<Self> {
        if x + w > self.width || y + h > self.height {
            return Err(Error::invalid(
                "crop",
                format!(
                    "{w}x{h} at ({x}, {y}) does not fit in a {}x{} image",
                    self.width, self.height
                ),
            ));
        }
        let mut data = Vec::with_capacity(w * h * 3);
        for row in y..y + h {
            let start = (row * self.width + x) * 3;
            data.extend_from_slice(&self.data[start..start + w * 3]);
        }
        Ok(Self {
            width: w,
            height: h,
            data,
        })
    }
}

/// Reads a PNG/any format `image` decodes as RGB in `[0, 1]`.
///
/// 8-bit images are divided by 255 (the official preprocessing). Grey images become three
/// equal channels; 16-bit images are scaled by 1/65535 (so a 16-bit copy of an 8-bit image,
/// `v * 257`, gives the same input); an alpha channel is dropped.
pub fn read_rgb(path: &Path) -> Result<RgbImage> {
    rgb_from(open_image(path)?, path)
}

/// Decodes an encoded image (e.g. PNG bytes) as RGB in `[0, 1]`, like [`read_rgb`];
/// `origin` names it in errors.
pub fn decode_rgb(bytes: Vec<u8>, origin: &Path) -> Result<RgbImage> {
    rgb_from(decode_image(bytes, origin)?, origin)
}

fn rgb_from(img: image::DynamicImage, path: &Path) -> Result<RgbImage> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    if w == 0 || h == 0 {
        return Err(Error::bad_file(path, "the image is empty"));
    }
    use image::DynamicImage as D;
    let data: Vec<f32> = match img {
        D::ImageLuma8(_) | D::ImageLumaA8(_) | D::ImageRgb8(_) | D::ImageRgba8(_) => img
            .into_rgb8()
            .into_raw()
            .into_iter()
            .map(|v| v as f32 / 255.0)
            .collect(),
        D::ImageLuma16(_) | D::ImageLumaA16(_) | D::ImageRgb16(_) | D::ImageRgba16(_) => img
            .into_rgb16()
            .into_raw()
            .into_iter()
            .map(|v| v as f32 / 65535.0)
            .collect(),
        other => {
            return Err(Error::bad_file(
                path,
                format!("unsupported pixel format {:?}", other.color()),
            ))
        }
    };
    Ok(RgbImage {
        width: w,
        height: h,
        data,
    })
}

/// Opens and decodes an image file, mapping failures to errors that name the file.
pub(crate) fn open_image(path: &Path) -> Result<image::DynamicImage> {
    decode_image(std::fs::read(path).map_err(|e| Error::io(path, e))?, path)
}

/// Decodes image bytes; `path` names their origin in errors.
pub(crate) fn decode_image(bytes: Vec<u8>, path: &Path) -> Result<image::DynamicImage> {
    let reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| Error::io(path, e))?;
    if reader.format().is_none() {
        return Err(Error::bad_file(
            path,
            "not an image this build can read (supported: PNG)",
        ));
    }
    reader
        .decode()
        .map_err(|e| Error::bad_file(path, format!("cannot decode image: {e}")))
}

/// Reads a stereo pair and checks that both images have the same size.
pub fn read_pair(left: &Path, right: &Path) -> Result<(RgbImage, RgbImage)> {
    let l = read_rgb(left)?;
    let r = read_rgb(right)?;
    if (l.width, l.height) != (r.width, r.height) {
        return Err(Error::bad_file(
            right,
            format!(
                "size {}x{} differs from the left image {} ({}x{})",
                r.width,
                r.height,
                left.display(),
                l.width,
                l.height
            ),
        ));
    }
    Ok((l, r))
}

/// Reads a 16-bit grey PNG (disparity, depth) as `(width, height, values)`; any other pixel
/// format is an error naming the file and saying what `what` must be.
pub(crate) fn read_u16_png(path: &Path, what: &str) -> Result<(usize, usize, Vec<u16>)> {
    u16_from(open_image(path)?, path, what)
}

/// Writes `raw` (`w x h` values, row-major) as a 16-bit grey PNG, atomically: the one
/// 16-bit writer (KITTI disparity and depth PNGs, confidence PNGs).
pub(crate) fn write_u16_png(path: &Path, w: usize, h: usize, raw: Vec<u16>) -> Result<()> {
    let img = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w as u32, h as u32, raw)
        .ok_or_else(|| Error::invalid("16-bit PNG", format!("buffer size for {w}x{h}")))?;
    save_image(&image::DynamicImage::ImageLuma16(img), path)
}

/// [`read_u16_png`] on image bytes; `origin` names them in errors.
pub(crate) fn decode_u16_png(
    bytes: Vec<u8>,
    origin: &Path,
    what: &str,
) -> Result<(usize, usize, Vec<u16>)> {
    u16_from(decode_image(bytes, origin)?, origin, what)
}

fn u16_from(img: image::DynamicImage, path: &Path, what: &str) -> Result<(usize, usize, Vec<u16>)> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    match img {
        image::DynamicImage::ImageLuma16(b) => Ok((w, h, b.into_raw())),
        other => Err(Error::bad_file(
            path,
            format!("{what} must be 16-bit grey, found {:?}", other.color()),
        )),
    }
}

/// Zero padding added to reach a multiple of 16: rows on top, columns on the right.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Padding {
    /// Rows added above the image.
    pub top: usize,
    /// Columns added right of the image.
    pub right: usize,
}

impl Padding {
    /// Padding that brings `h x w` to multiples of `multiple`.
    pub fn to_multiple(h: usize, w: usize, multiple: usize) -> Self {
        Self {
            top: h.div_ceil(multiple) * multiple - h,
            right: w.div_ceil(multiple) * multiple - w,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::unit_to_u8;

    #[test]
    fn unit_to_u8_rounds_saturates_and_maps_nan_to_zero() {
        for v in 0..=255u8 {
            assert_eq!(unit_to_u8(v as f32 / 255.0), v);
        }
        assert_eq!(unit_to_u8(0.5 / 255.0), 1); // halves round up
        assert_eq!(unit_to_u8(0.49 / 255.0), 0);
        assert_eq!(unit_to_u8(-3.0), 0);
        assert_eq!(unit_to_u8(7.0), 255);
        assert_eq!(unit_to_u8(f32::INFINITY), 255);
        assert_eq!(unit_to_u8(f32::NEG_INFINITY), 0);
        assert_eq!(unit_to_u8(f32::NAN), 0);
    }
}
