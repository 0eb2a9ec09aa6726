//! The inference library: load a model, feed it a stereo pair, get a disparity map.
//!
//! Preprocessing is the official `Test_img.py`: RGB in [0, 1], ImageNet normalisation,
//! zero padding (after normalisation) on top and on the right to a multiple of 16, and the
//! prediction cropped back. Unlike the official script, an image that needs only top padding
//! is cropped correctly (its `[top:, :-right]` slice is empty when right = 0).

use std::path::Path;

use burn::prelude::*;

use crate::disparity::Disparity;
use crate::error::{Error, Result};
use crate::guidance::{quarter_fields, GuidanceConfig, GuidanceLayer, SparseHints};
use crate::image_io::RgbImage;
use crate::model::{PsmNet, PsmNetConfig};
use crate::weights;

/// ImageNet mean of the official preprocessing.
pub const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet standard deviation of the official preprocessing.
pub const STD: [f32; 3] = [0.229, 0.224, 0.225];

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

/// Where the weights of a [`StereoModel`] come from.
#[derive(Debug, Clone)]
pub enum WeightsSource<'a> {
    /// The official KITTI 2015 weights embedded in the binary (converted, see `checkpoints/`).
    Kitti2015,
    /// This project's guided checkpoint, embedded in the binary: the official weights
    /// fine-tuned with f^s guidance in the cost volume (see `checkpoints/README.md`).
    GuidedFs,
    /// A file: burn-native `.safetensors`, a training checkpoint's `model.bpk` (its network
    /// part), or an official PyTorch checkpoint (`.tar`, `.pth`, `.pt`), imported on the fly.
    File(&'a Path),
}

/// A PSMNet ready for inference on one device.
#[derive(Debug)]
pub struct StereoModel {
    /// The network.
    pub net: PsmNet,
    /// Where it runs.
    pub device: Device,
    /// The guidance the weights were trained with (guided checkpoints record it); `None` for
    /// weights trained without guidance, such as the official ones.
    pub trained_guidance: Option<GuidanceConfig>,
}

/// Whether a path looks like a PyTorch checkpoint rather than safetensors.
pub fn is_pytorch_checkpoint(path: &Path) -> bool {
    !path
        .extension()
        .map(|e| e.eq_ignore_ascii_case("safetensors"))
        .unwrap_or(false)
}

impl StereoModel {
    /// Builds the network described by `config` and loads weights into it.
    pub fn load(config: &PsmNetConfig, weights: WeightsSource, device: &Device) -> Result<Self> {
        let net = config.init(device)?;
        // Safetensors (embedded or on disk) may record the guidance they were trained with.
        let safetensors = |net, bytes: Vec<u8>, origin: &Path| -> Result<_> {
            let trained = weights::read_trained_guidance(&bytes, origin)?;
            Ok((
                weights::load_safetensors_bytes(net, bytes, origin)?,
                trained,
            ))
        };
        let (net, trained_guidance) = match weights {
            WeightsSource::Kitti2015 => safetensors(
                net,
                weights::KITTI2015_SAFETENSORS.to_vec(),
                Path::new("<embedded psmnet_kitti2015.safetensors>"),
            )?,
            WeightsSource::GuidedFs => safetensors(
                net,
                weights::GUIDED_FS_SAFETENSORS.to_vec(),
                Path::new("<embedded psmnet_guided_fs.safetensors>"),
            )?,
            WeightsSource::File(p) if p.extension().is_some_and(|e| e == "bpk") => {
                (weights::load_training_checkpoint(net, p, device)?, None)
            }
            WeightsSource::File(p) if is_pytorch_checkpoint(p) => {
                (weights::import_pytorch(net, p)?.0, None)
            }
            WeightsSource::File(p) => {
                safetensors(net, std::fs::read(p).map_err(|e| Error::io(p, e))?, p)?
            }
        };
        Ok(Self {
            net,
            device: device.clone(),
            trained_guidance,
        })
    }

    /// `cfg` with the parameters it leaves unset (k, c, h, w, v, b, downsampling) taken from
    /// the guidance these weights were trained with, when the mode is the same: a guided
    /// checkpoint then runs with its trained values by default, and explicit values still win.
    pub fn resolve_guidance(&self, cfg: GuidanceConfig) -> GuidanceConfig {
        match &self.trained_guidance {
            Some(t) if t.mode == cfg.mode => GuidanceConfig {
                k: cfg.k.or(t.k),
                c: cfg.c.or(t.c),
                h: cfg.h.or(t.h),
                w: cfg.w.or(t.w),
                v: cfg.v.or(t.v),
                b: cfg.b.or(t.b),
                downsample: cfg.downsample.or(t.downsample),
                ..cfg
            },
            _ => cfg,
        }
    }

    /// The official KITTI 2015 model (stacked hourglass, max_disp 192, align_corners true).
    pub fn kitti2015(device: &Device) -> Result<Self> {
        Self::load(&PsmNetConfig::new(), WeightsSource::Kitti2015, device)
    }

    /// Checks a pair before running: same size, large enough for the network.
    pub fn check_pair(&self, left: &RgbImage, right: &RgbImage) -> Result<Padding> {
        if (left.width, left.height) != (right.width, right.height) {
            return Err(Error::invalid(
                "stereo pair",
                format!(
                    "left is {}x{} but right is {}x{}",
                    left.width, left.height, right.width, right.height
                ),
            ));
        }
        let pad = Padding::to_multiple(left.height, left.width, 16);
        self.net
            .check_input_size(left.height + pad.top, left.width + pad.right)
            .map_err(|_| {
                let pool = self.net.spp_pools.iter().copied().max().unwrap_or(1);
                Error::invalid(
                    "stereo pair",
                    format!(
                        "{}x{} is too small: this network needs at least {}x{} pixels",
                        left.width,
                        left.height,
                        4 * pool,
                        4 * pool
                    ),
                )
            })?;
        Ok(pad)
    }

    /// Dense disparity of the left view, with a hook on the cost volume (where guidance acts).
    pub fn predict_with(
        &self,
        left: &RgbImage,
        right: &RgbImage,
        volume_hook: impl FnOnce(Tensor<5>) -> Tensor<5>,
    ) -> Result<Disparity> {
        let pad = self.check_pair(left, right)?;
        let l = image_tensor(left, pad, &self.device);
        let r = image_tensor(right, pad, &self.device);
        let disp = self
            .net
            .forward_with(l, r, false, volume_hook)
            .pop()
            .expect("one head");
        crop_prediction(disp, pad, left.height, left.width)
    }

    /// Dense disparity of the left view (official preprocessing, padding and crop).
    pub fn predict(&self, left: &RgbImage, right: &RgbImage) -> Result<Disparity> {
        self.predict_with(left, right, |v| v)
    }

    /// Dense disparity guided by sparse hints: the guidance fields (expanded or hint-only,
    /// per `config.mode`) modulate the cost volume through `layer` before `dres0`.
    pub fn predict_guided(
        &self,
        left: &RgbImage,
        right: &RgbImage,
        hints: &SparseHints,
        layer: &GuidanceLayer,
        config: &GuidanceConfig,
    ) -> Result<Disparity> {
        let pad = self.check_pair(left, right)?;
        hints.validate(self.net.max_disp)?;
        let q = quarter_fields(left, hints, config, pad)?;
        let weights = layer.weights(&[q], self.net.levels(), &self.device);
        self.predict_with(left, right, |v| match weights {
            Some(w) => v * w,
            None => v,
        })
    }
}
