//! The inference library: load a model, feed it a stereo pair, get a disparity map.
//!
//! Preprocessing is the official `Test_img.py`: RGB in [0, 1], ImageNet normalisation,
//! zero padding (after normalisation) on top and on the right to a multiple of 16, and the
//! prediction cropped back. Unlike the official script, an image that needs only top padding
//! is cropped correctly (its `[top:, :-right]` slice is empty when right = 0).

use std::path::Path;
use std::sync::Arc;

use burn::prelude::*;

use crate::disparity::Disparity;
use crate::error::{Error, Result};
use crate::guidance::{hint_prior, quarter_fields, GuidanceConfig, GuidanceLayer, SparseHints};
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
    /// The recommended guided model, embedded: the guided checkpoint fine-tuned with the hint
    /// prior before the soft-argmin (see `checkpoints/README.md`); it records its guidance.
    Guided,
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
    /// Inference in strips of rows (less memory, see [`Tiling`]); `None`: the whole image.
    pub tiling: Option<Tiling>,
}

/// `cfg` with every parameter it leaves unset taken from `from` (the mode, tau, L and the
/// flags stay `cfg`'s).
fn merge_unset(cfg: GuidanceConfig, from: &GuidanceConfig) -> GuidanceConfig {
    GuidanceConfig {
        k: cfg.k.or(from.k),
        c: cfg.c.or(from.c),
        h: cfg.h.or(from.h),
        w: cfg.w.or(from.w),
        v: cfg.v.or(from.v),
        b: cfg.b.or(from.b),
        downsample: cfg.downsample.or(from.downsample),
        prior_logit: cfg.prior_logit.or(from.prior_logit),
        prior_width: cfg.prior_width.or(from.prior_width),
        prior_dist: cfg.prior_dist.or(from.prior_dist),
        prior_temp: cfg.prior_temp.or(from.prior_temp),
        prior_wide_logit: cfg.prior_wide_logit.or(from.prior_wide_logit),
        prior_wide_tau: cfg.prior_wide_tau.or(from.prior_wide_tau),
        prior_wide_length: cfg.prior_wide_length.or(from.prior_wide_length),
        reject: cfg.reject.or(from.reject),
        reject_radius: cfg.reject_radius.or(from.reject_radius),
        ..cfg
    }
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
            WeightsSource::Guided => safetensors(
                net,
                weights::GUIDED_SAFETENSORS.to_vec(),
                Path::new("<embedded psmnet_guided.safetensors>"),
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
            tiling: None,
        })
    }

    /// `cfg` with the parameters it leaves unset (k, c, h, w, v, b, downsampling) taken from
    /// the guidance these weights were trained with, when the mode is the same: a guided
    /// checkpoint then runs with its trained values by default, and explicit values still win.
    pub fn resolve_guidance(&self, cfg: GuidanceConfig) -> GuidanceConfig {
        match &self.trained_guidance {
            Some(t) if t.mode == cfg.mode => merge_unset(cfg, t),
            _ => cfg,
        }
    }

    /// The guidance to use with hints when the caller names no mode: the one these weights
    /// recorded (mode and every parameter, the hint prior included), else f^s with the
    /// paper's parameters; values set in `cfg` win.
    pub fn default_guidance(&self, cfg: GuidanceConfig) -> GuidanceConfig {
        let mode = self
            .trained_guidance
            .as_ref()
            .map_or(crate::guidance::GuidanceMode::Fs, |t| t.mode);
        self.resolve_guidance(cfg.with_mode(mode))
    }

    /// Whether these weights come with a guidance of their own (a guided checkpoint).
    pub fn has_guidance(&self) -> bool {
        self.trained_guidance.is_some()
    }

    /// Plans memory for an `h x w` pair before the forward ([`crate::memory`]): when the
    /// whole image would not fit the memory this process may use and no tiling is set, sets
    /// [`StereoModel::tiling`] to strips that fit (64 rows of overlap) and returns them; an
    /// input that fits in no strip is an error that says what it needs and what fits. With a
    /// tiling already set, or the available memory unknown, nothing changes.
    pub fn fit_memory(&mut self, h: usize, w: usize) -> Result<Option<Tiling>> {
        if self.tiling.is_some() {
            return Ok(None);
        }
        let Some(available) = crate::memory::available_mib() else {
            return Ok(None);
        };
        let plan = crate::memory::plan((h, w), self.net.max_disp, 64, self.min_size(), available)?;
        if plan.is_some() {
            self.tiling = plan;
        }
        Ok(plan)
    }

    /// The official KITTI 2015 model (stacked hourglass, max_disp 192, align_corners true).
    pub fn kitti2015(device: &Device) -> Result<Self> {
        Self::load(&PsmNetConfig::new(), WeightsSource::Kitti2015, device)
    }

    /// The smallest width and height the network takes: its largest SPP pool at 1/4.
    pub fn min_size(&self) -> usize {
        4 * self.net.spp_pools.iter().copied().max().unwrap_or(1)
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
                Error::invalid(
                    "stereo pair",
                    format!(
                        "{}x{} is too small: this network needs at least {}x{} pixels",
                        left.width,
                        left.height,
                        self.min_size(),
                        self.min_size()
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
        self.run(left, right, pad, volume_hook, None)
    }

    /// The forward on a checked pair: padding, the network with the volume hook and the hint
    /// prior, crop back.
    fn run(
        &self,
        left: &RgbImage,
        right: &RgbImage,
        pad: Padding,
        volume_hook: impl FnOnce(Tensor<5>) -> Tensor<5>,
        prior: Option<Arc<crate::guidance::HintPrior>>,
    ) -> Result<Disparity> {
        let l = image_tensor(left, pad, &self.device);
        let r = image_tensor(right, pad, &self.device);
        let disp = self
            .net
            .forward_guided(l, r, false, volume_hook, prior)
            .pop()
            .expect("one head");
        crop_prediction(disp, pad, left.height, left.width)
    }

    /// Dense disparity of the left view (official preprocessing, padding and crop), in strips
    /// when [`StereoModel::tiling`] is set.
    pub fn predict(&self, left: &RgbImage, right: &RgbImage) -> Result<Disparity> {
        match self.tiling {
            Some(t) => self.predict_tiled(left, right, None, t),
            None => self.predict_with(left, right, |v| v),
        }
    }

    /// Dense disparity guided by sparse hints: the guidance fields (expanded or hint-only,
    /// per `config.mode`) modulate the cost volume through `layer` before `dres0`; in strips
    /// when [`StereoModel::tiling`] is set.
    pub fn predict_guided(
        &self,
        left: &RgbImage,
        right: &RgbImage,
        hints: &SparseHints,
        layer: &GuidanceLayer,
        config: &GuidanceConfig,
    ) -> Result<Disparity> {
        hints.check_size(left.width, left.height)?;
        // The consistency check sees the whole image's hints, also when tiled.
        let hints = config.consistent_hints(left, hints)?;
        let hints = hints.as_ref();
        match self.tiling {
            Some(t) => {
                let guidance = HintGuidance {
                    hints,
                    layer,
                    config,
                };
                self.predict_tiled(left, right, Some(guidance), t)
            }
            None => self.predict_guided_whole(left, right, hints, layer, config),
        }
    }

    /// [`StereoModel::predict_guided`] on the whole image.
    fn predict_guided_whole(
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
        let prior = hint_prior(left, hints, config, pad)?.map(Arc::new);
        let hook = |v: Tensor<5>| match weights {
            Some(w) => v * w,
            None => v,
        };
        self.run(left, right, pad, hook, prior)
    }

    /// The prediction (guided when `guidance` is given) in horizontal strips of `tiling.rows`
    /// output rows, each run with `tiling.overlap` rows of context above and below and only its own rows kept: the memory of a strip instead of
    /// the whole image's cost volume (see [`Tiling`] for what it costs in accuracy). An image
    /// that fits one strip is predicted whole (the same result as without tiling).
    pub fn predict_tiled(
        &self,
        left: &RgbImage,
        right: &RgbImage,
        guidance: Option<HintGuidance<'_>>,
        tiling: Tiling,
    ) -> Result<Disparity> {
        self.check_pair(left, right)?;
        if let Some(g) = &guidance {
            g.hints.check_size(left.width, left.height)?;
            g.hints.validate(self.net.max_disp)?;
        }
        let pad = Padding::to_multiple(left.height, left.width, 16);
        let strips = tiling.strips(left.height, self.min_size(), pad.top)?;
        let (w, h) = (left.width, left.height);
        let mut out = vec![0.0f32; w * h];
        for strip in &strips {
            let rows = strip.input.end - strip.input.start;
            let crop = |img: &RgbImage| img.crop(0, strip.input.start, w, rows);
            let (l, r) = (crop(left)?, crop(right)?);
            let disp = match &guidance {
                Some(g) => {
                    let hints = SparseHints {
                        width: w,
                        height: rows,
                        data: g.hints.data[strip.input.start * w..strip.input.end * w].to_vec(),
                    };
                    self.predict_guided_whole(&l, &r, &hints, g.layer, g.config)?
                }
                None => self.predict_with(&l, &r, |v| v)?,
            };
            let skip = strip.output.start - strip.input.start;
            let keep = (strip.output.end - strip.output.start) * w;
            out[strip.output.start * w..strip.output.end * w]
                .copy_from_slice(&disp.data[skip * w..skip * w + keep]);
        }
        Disparity::new(w, h, out)
    }
}

/// Hints and how they guide the cost volume, for [`StereoModel::predict_tiled`].
#[derive(Clone, Copy)]
pub struct HintGuidance<'a> {
    /// The sparse hints (full image).
    pub hints: &'a SparseHints,
    /// The enhancement layer built from `config`.
    pub layer: &'a GuidanceLayer,
    /// Guidance mode and parameters.
    pub config: &'a GuidanceConfig,
}

/// Horizontal strips for [`StereoModel::predict_tiled`]: `rows` output rows per strip, run
/// with `overlap` rows of the image above and below as context.
///
/// Why strips of rows: the disparity search runs along rows, so a strip keeps every match
/// candidate; only vertical context is cut. What it costs: the 3-D hourglasses see at most
/// `overlap` rows across a strip border, and the SPP branch pools the strip rather than the
/// whole image (its largest pool covers 256x256 px), so the result is close to, not equal to,
/// the whole-image one (measured in the README). Peak memory grows with `rows + 2 * overlap`
/// instead of the image height. For guided inference an overlap of at least the expansion's
/// arm length `L` keeps every region that reaches a strip's own rows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tiling {
    /// Output rows per strip (> 0).
    pub rows: usize,
    /// Rows of context above and below each strip.
    pub overlap: usize,
}

/// One strip of [`Tiling`]: the image rows it runs on and the rows of the result it gives.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Strip {
    /// Image rows fed to the network.
    pub input: std::ops::Range<usize>,
    /// Rows of the result taken from this strip (inside `input`).
    pub output: std::ops::Range<usize>,
}

impl Tiling {
    /// The strips covering an image of `height` rows whose padding adds `pad_top` rows on top
    /// (to a multiple of 16): one strip (the whole image) when it fits `rows + 2 * overlap`;
    /// otherwise consecutive output ranges of about `rows` rows, each with at least `overlap`
    /// rows of context on each side where the image has them, and more where a strip would be
    /// shorter than `min_input` rows (the network's smallest input: first and last strips).
    ///
    /// Every boundary lies on the 16-row grid of the padded whole image, so each strip pads
    /// itself exactly as the whole image is padded (the first one) or not at all, and its 1/4
    /// and 1/16 grids are the whole image's: guidance reaches the same cells as without
    /// tiling.
    pub fn strips(&self, height: usize, min_input: usize, pad_top: usize) -> Result<Vec<Strip>> {
        if self.rows == 0 {
            return Err(Error::invalid(
                "tiling",
                "strips need at least one row (--tile-rows > 0)",
            ));
        }
        if height <= (self.rows + 2 * self.overlap).max(min_input) {
            return Ok(vec![Strip {
                input: 0..height,
                output: 0..height,
            }]);
        }
        // In padded rows, on the 16-row grid.
        let up = |v: usize| v.div_ceil(16) * 16;
        let (total, rows, overlap, min) = (
            height + pad_top,
            up(self.rows),
            up(self.overlap),
            up(min_input),
        );
        let image = |p: usize| p.saturating_sub(pad_top);
        Ok((0..total)
            .step_by(rows)
            .map(|start| {
                let end = (start + rows).min(total);
                let (mut a, mut b) = (start.saturating_sub(overlap), (end + overlap).min(total));
                if b - a < min {
                    // Widen towards whichever side has rows left.
                    b = (a + min).min(total);
                    a = b.saturating_sub(min);
                }
                Strip {
                    input: image(a)..image(b),
                    output: image(start)..image(end),
                }
            })
            .filter(|s| !s.output.is_empty())
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strips_cover_every_row_once_with_context_on_the_16_row_grid() {
        for (height, rows, overlap, min) in [
            (500, 128, 64, 256),
            (1080, 200, 48, 256),
            (300, 64, 32, 256),
            (700, 250, 0, 16),
        ] {
            let pad = Padding::to_multiple(height, 8, 16).top;
            let t = Tiling { rows, overlap };
            let strips = t.strips(height, min, pad).unwrap();
            assert!(strips.len() > 1, "{height} {rows}");
            let mut next = 0;
            for s in &strips {
                assert_eq!(s.output.start, next);
                next = s.output.end;
                assert!(s.input.start <= s.output.start && s.output.end <= s.input.end);
                assert!(s.input.end <= height);
                // The network's minimum, counting the first strip's padding.
                let padded = s.input.len() + if s.input.start == 0 { pad } else { 0 };
                assert!(padded >= min.min(height), "{s:?}");
                // At least `overlap` rows of context where the image has them.
                assert!(s.output.start - s.input.start >= overlap.min(s.output.start));
                assert!(s.input.end - s.output.end >= overlap.min(height - s.output.end));
                // On the padded image's 16-row grid.
                for b in [s.input.start, s.output.start] {
                    assert!(b == 0 || (b + pad).is_multiple_of(16), "{s:?} pad {pad}");
                }
                for b in [s.input.end, s.output.end] {
                    assert!(
                        b == height || (b + pad).is_multiple_of(16),
                        "{s:?} pad {pad}"
                    );
                }
            }
            assert_eq!(next, height);
        }
        // Fits one strip: the whole image.
        let one = Tiling {
            rows: 200,
            overlap: 30,
        }
        .strips(250, 256, 6)
        .unwrap();
        assert_eq!(
            one,
            vec![Strip {
                input: 0..250,
                output: 0..250
            }]
        );
        let e = Tiling {
            rows: 0,
            overlap: 3,
        }
        .strips(500, 256, 12)
        .unwrap_err()
        .to_string();
        assert!(e.contains("--tile-rows"), "{e}");
    }
}
