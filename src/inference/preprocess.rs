//! Preprocessing as the official `Test_img.py`: RGB in [0, 1], ImageNet normalisation, zero
//! padding (after normalisation) on top and on the right to a multiple of 16, and the
//! prediction cropped back.

use burn::prelude::*;

use crate::error::{Error, Result};
use crate::io::disparity::Disparity;
use crate::io::image::{Padding, RgbImage};

/// ImageNet mean of the official preprocessing.
pub const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet standard deviation of the official preprocessing.
pub const STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Normalises an image and pads it to `[1, 3, H + top, W + right]`.
pub fn image_tensor(img: &RgbImage, pad: Padding, device: &Device) -> Tensor<4> {
    let (h, w) = (img.height + pad.top, img.width + pad.right);
    let mut data = vec![0f32; 3 * h * w];
    for y in 0..img.height {
        for x in 0..img.width {
            for c in 0..3 {
                let v = img.data[(y * img.width + x) * 3 + c];
                data[(c * h + y + pad.top) * w + x] = (v - MEAN[c]) / STD[c];
            }
        }
    }
    Tensor::from_data(TensorData::new(data, [1, 3, h, w]), device)
}

/// An image as `[1, 3, H, W]` with values in [0, 1] (not normalised), as the
/// self-supervised photometric loss compares them.
pub fn raw_tensor(img: &RgbImage, device: &Device) -> Tensor<4> {
    let (h, w) = (img.height, img.width);
    let mut v = vec![0f32; 3 * h * w];
    for (i, px) in img.data.chunks_exact(3).enumerate() {
        for c in 0..3 {
            v[c * h * w + i] = px[c];
        }
    }
    Tensor::from_data(TensorData::new(v, [1, 3, h, w]), device)
}

/// A disparity tensor `[1, Hp, Wp]` cropped back to the image (`[top:, :W]`).
pub fn crop_prediction(disp: Tensor<3>, pad: Padding, h: usize, w: usize) -> Result<Disparity> {
    let d = disp.slice(s![0..1, pad.top..pad.top + h, 0..w]);
    let data = d
        .into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .map_err(|e| Error::invalid("prediction", format!("{e:?}")))?;
    Disparity::new(w, h, data)
}

/// Values of a padded `[Hp, Wp]` map (row length `wp`, row-major) cropped back to the image
/// (`[top:, :W]`), as [`crop_prediction`] does for a tensor.
pub fn crop_values(values: &[f32], wp: usize, pad: Padding, h: usize, w: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(h * w);
    for row in values.chunks_exact(wp).skip(pad.top).take(h) {
        out.extend_from_slice(&row[..w]);
    }
    out
}
