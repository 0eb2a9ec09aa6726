//! Options shared by several subcommands: the model, the outputs, the camera, the hints.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;

use crate::eval::Metrics;
use crate::guidance::{GuidanceConfig, GuidanceMode, SparseHints};
use crate::io::calib::Calibration;
use crate::io::colormap::{ColorRange, Colormap};
use crate::io::rig::{file_names, read_rectified, RigFile};
use crate::rectify::{check_alignment, rectified_calibration, Rectifier};
use crate::{
    Backend, Isa, Precision, PsmNetConfig, RgbImage, StereoModel, Tiling, Variant, WeightsSource,
    Workload,
};

/// Options that choose the network and its weights.
#[derive(Args, Clone)]
pub(crate) struct ModelArgs {
    /// Weights: `kitti2015` (bundled official weights, the default), `guided` (the bundled
    /// guided checkpoint with the recommended guidance: use it with --hints), `guided-fs`
    /// (the same network with only the f^s guidance it was trained with), a burn `.safetensors`, a training checkpoint's
    /// `model.bpk`, or an official PyTorch checkpoint (`.tar`/`.pth`/`.pt`).
    #[arg(long)]
    pub(crate) weights: Option<PathBuf>,
    /// Network variant: stacked or basic.
    #[arg(long, default_value = "stacked")]
    pub(crate) variant: Variant,
    /// Disparity levels (multiple of 4).
    #[arg(long, default_value_t = 192)]
    pub(crate) max_disp: usize,
    /// Upsampling convention: true for the 2018 official weights, false for torch >= 1.x ones.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub(crate) align_corners: bool,
    /// Compute backend: flex (CPU, default), ndarray (feature `ndarray`), wgpu (feature `wgpu`).
    #[arg(long, default_value = "flex")]
    pub(crate) device: Backend,
    /// Run in horizontal strips of this many output rows: the memory of a strip instead of
    /// the whole image (results close to, not equal to, whole-image ones; README "Tiled
    /// inference").
    #[arg(long)]
    pub(crate) tile_rows: Option<usize>,
    /// Rows of context above and below each strip (with --tile-rows).
    #[arg(long, default_value_t = 64, requires = "tile_rows")]
    pub(crate) tile_overlap: usize,
    /// Disparity search band: `auto` (the default: from the hints that pass the consistency
    /// check, their 1-99 % quantiles widened by max(64 px, a quarter of their span); without
    /// hints the same from sparse patch matches; every level on a pair without texture),
    /// `full` (every level: the official search) or `MIN:MAX` in px.
    /// Pixels piled up at a band edge widen it and the frame runs again (README "Disparity
    /// band").
    #[arg(long, default_value = "auto")]
    pub(crate) disp_range: crate::BandChoice,
    /// Colour-weighted median filter of the output (moves the disparity's edges onto the
    /// left image's colour edges): `off` (the default), `on` (radius 3, stride 2, colour 20)
    /// or RADIUS:STRIDE:COLOUR (samples a side, px between them, RGB scale on 0..255).
    #[arg(long, default_value = "off")]
    pub(crate) median: MedianChoice,
    /// Whether clean hints (noise estimate below 0.25 px) pin the pixels of their expansion
    /// region within 6 px of them to the expanded hint's disparity: `on` (the default) or
    /// `off` (the network's output with the hint prior everywhere). README "Guidance".
    #[arg(long, default_value = "on", action = clap::ArgAction::Set, value_parser = parse_on_off, overrides_with = "pin")]
    pub(crate) pin: bool,
    #[command(flatten)]
    pub(crate) precision: PrecisionArgs,
}

/// `on` or `off`, as `--pin` takes it.
fn parse_on_off(s: &str) -> std::result::Result<bool, String> {
    match s {
        "on" => Ok(true),
        "off" => Ok(false),
        _ => Err(format!("'{s}' (expected on or off)")),
    }
}

/// What `--median` asks for: no filter, or the filter with these settings.
#[derive(Clone, Copy, Debug)]
pub(crate) struct MedianChoice(pub(crate) Option<crate::WeightedMedian>);

impl std::str::FromStr for MedianChoice {
    type Err = crate::Error;
    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        crate::WeightedMedian::from_setting(s).map(Self)
    }
}

/// What `--precision` asks for: a precision, or `auto`, which [`Precision::auto_for`]
/// resolves for the command's workload.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum PrecisionChoice {
    /// fp32 everywhere.
    Fp32,
    /// bf16 operands, fp32 sums (AMX or AVX512-BF16).
    Bf16,
    /// bf16 where it was measured faster for the workload, else fp32.
    Auto,
}

/// The convolutions' arithmetic, for every command that runs the network.
#[derive(Args, Clone)]
pub(crate) struct PrecisionArgs {
    /// Convolution arithmetic: fp32 (the default: the same results on every CPU, parity with
    /// the official code; `train --resume`: the precision the run recorded), bf16 (CPUs with
    /// AMX or AVX512-BF16: inputs and weights rounded to bf16, sums in fp32; README
    /// "Precision"), or auto (bf16 where the CPU has AMX, or AVX512-BF16 on AMD except for
    /// training, else fp32: AVX512-BF16 alone was slower than fp32 on Intel, 1.6-1.9x faster
    /// on AMD Zen 4 for inference, no faster for training).
    #[arg(long, value_enum)]
    pub(crate) precision: Option<PrecisionChoice>,
    /// The fp32 stride-1 3x3x3 convolutions (most of the aggregation): auto (the default:
    /// Winograd, F(4, 3) or F(2, 3) tiles, where it was measured faster: AVX2 CPUs and AVX-512 ones without AMX), direct (the direct
    /// kernel: bit-identical to the figures measured before Winograd, parity with the
    /// official code to rounding) or winograd (wherever it runs). README "Speed".
    #[arg(long, default_value = "auto")]
    pub(crate) conv3d: crate::Conv3dAlgorithm,
}

impl PrecisionArgs {
    /// Sets the process's precision ([`Precision::set`]) for inference, fp32 unless
    /// `--precision` says otherwise; `auto` says on stderr what it picked.
    pub(crate) fn apply(&self) -> Result<Precision> {
        self.apply_for(Workload::Inference)
    }

    /// [`PrecisionArgs::apply`] for `work` (`auto` is [`Precision::auto_for`]).
    pub(crate) fn apply_for(&self, work: Workload) -> Result<Precision> {
        let p = match self.precision {
            Some(PrecisionChoice::Auto) => Precision::auto_for(work),
            Some(PrecisionChoice::Bf16) => Precision::Bf16,
            Some(PrecisionChoice::Fp32) | None => Precision::Fp32,
        };
        p.set()?;
        self.conv3d.set();
        if self.precision == Some(PrecisionChoice::Auto) {
            eprintln!(
                "precision: {p} (auto: the kernels run {}, {})",
                Isa::current().name(),
                Precision::auto_reason(work)
            );
        }
        Ok(p)
    }

    /// Whether `--precision` was given.
    pub(crate) fn given(&self) -> bool {
        self.precision.is_some()
    }
}

impl ModelArgs {
    pub(crate) fn config(&self) -> PsmNetConfig {
        PsmNetConfig::new()
            .with_variant(self.variant)
            .with_max_disp(self.max_disp)
            .with_align_corners(self.align_corners)
    }

    pub(crate) fn load(&self) -> Result<StereoModel> {
        self.precision.apply()?;
        let device = self.device.device()?;
        let source = self
            .weights
            .as_deref()
            .map_or(WeightsSource::Kitti2015, WeightsSource::from_name);
        if self.variant == Variant::Basic && !matches!(source, WeightsSource::File(_)) {
            bail!("the bundled weights are for the stacked variant; pass --weights for basic")
        }
        let mut model = StereoModel::load(&self.config(), source, &device)?;
        model.tiling = self.tile_rows.map(|rows| Tiling {
            rows,
            overlap: self.tile_overlap,
        });
        model.band = self.disp_range;
        model.median = self.median.0;
        model.pin = self.pin;
        Ok(model)
    }
}

/// Where to write a prediction.
#[derive(Args, Clone, Default)]
pub(crate) struct OutputArgs {
    /// Disparity as KITTI 16-bit PNG (d * 256). With a directory input: an output directory.
    #[arg(long)]
    pub(crate) out: Option<PathBuf>,
    /// Disparity as PFM (float). With a directory input: an output directory.
    #[arg(long)]
    pub(crate) pfm: Option<PathBuf>,
    /// Colour-mapped disparity PNG. With a directory input: an output directory.
    #[arg(long)]
    pub(crate) color: Option<PathBuf>,
    /// Colour map of --color: turbo (perceptual, the default), kitti (the KITTI devkit's, for
    /// KITTI comparisons) or gray.
    #[arg(long, default_value = "turbo")]
    pub(crate) colormap: Colormap,
    /// Disparities at the ends of the colour map, MIN:MAX (default: turbo and gray the 1st to
    /// 99th percentile of the picture's values, kitti 0 to the largest).
    #[arg(long, requires = "color")]
    pub(crate) color_range: Option<ColorRange>,
    /// Add a colour bar under the --color picture, labelled in depth (metres when the
    /// calibration's baseline is in mm or m) with --calib or --focal and --baseline, else in
    /// pixels of disparity.
    #[arg(long, requires = "color")]
    pub(crate) legend: bool,
    /// Depth map (PFM float in the unit of the baseline, or 16-bit PNG in --depth-scale
    /// units); needs --calib, or --focal and --baseline.
    #[arg(long)]
    pub(crate) depth: Option<PathBuf>,
    /// Depth PNG value per unit of depth (1000 = millimetres when the baseline is in metres).
    #[arg(long, default_value_t = 1000.0)]
    pub(crate) depth_scale: f32,
    /// Coloured point cloud as binary little-endian PLY (x y z in the baseline's unit, red
    /// green blue), pixels with a valid disparity; needs --calib, or --focal and --baseline
    /// (principal point: --cx / --cy, else the image centre). With a directory input: an
    /// output directory.
    #[arg(long)]
    pub(crate) ply: Option<PathBuf>,
    /// Leave out of the point cloud the points deeper than this (baseline units).
    #[arg(long, requires = "ply")]
    pub(crate) max_depth: Option<f64>,
    /// The network's confidence in each pixel (the softmax mass within 4 px of its
    /// estimate, 0..1) as PFM, or as 16-bit PNG (c * 65535) for a .png name. With a directory
    /// input: an output directory (PNG files).
    #[arg(long)]
    pub(crate) confidence: Option<PathBuf>,
}

impl OutputArgs {
    /// Whether no output was asked for (each output flag is listed here once).
    pub(crate) fn none_given(&self) -> bool {
        [
            &self.out,
            &self.pfm,
            &self.color,
            &self.depth,
            &self.ply,
            &self.confidence,
        ]
        .iter()
        .all(|o| o.is_none())
    }
}

/// Camera geometry, for depth and point-cloud output and depth-map hints: a calibration
/// file, each value of which a flag may override.
#[derive(Args, Clone, Default)]
pub(crate) struct CameraArgs {
    /// Calibration file, its format detected by content: Middlebury calib.txt, KITTI
    /// calib_cam_to_cam.txt, OpenCV / ROS stereo YAML, stereodemo or guided-stereo JSON; with
    /// --rectify also OpenCV stereoCalibrate YAML/XML (K1 D1 K2 D2 R T), Kalibr camchain.yaml,
    /// ROS camera_info. Repeat it for a calibration in two files (intrinsics.yml
    /// extrinsics.yml; left.yaml right.yaml): they are read as one, in order.
    #[arg(long)]
    pub(crate) calib: Vec<PathBuf>,
    /// Rectify each pair with --calib first (OpenCV's stereoRectify and remap): for pairs
    /// straight from the cameras. Hints and every output are then in the rectified left
    /// image, depth and points with the rectified camera.
    #[arg(long, requires = "calib")]
    pub(crate) rectify: bool,
    /// --rectify's free scaling, as OpenCV's alpha: 0 keeps only pixels seen by both raw
    /// images (no black borders), 1 keeps every raw pixel; a negative value keeps the
    /// cameras' mean focal length.
    #[arg(
        long,
        default_value_t = 0.0,
        requires = "rectify",
        allow_hyphen_values = true
    )]
    pub(crate) alpha: f64,
    /// Skip the check that the pair's rows line up (sparse matches, a few ms; it warns when
    /// the pair does not look rectified).
    #[arg(long)]
    pub(crate) no_rectification_check: bool,
    /// Focal length in pixels (overrides --calib).
    #[arg(long)]
    pub(crate) focal: Option<f64>,
    /// Stereo baseline; depth is in this unit (overrides --calib).
    #[arg(long)]
    pub(crate) baseline: Option<f64>,
    /// Disparity offset of the principal points (Middlebury `doffs`): Z = f B / (d + doffs)
    /// (overrides --calib; default 0).
    #[arg(long)]
    pub(crate) doffs: Option<f64>,
    /// Principal point column of the left camera in px (overrides --calib; default: the
    /// image centre).
    #[arg(long)]
    pub(crate) cx: Option<f64>,
    /// Principal point row in px (overrides --calib; default: the image centre).
    #[arg(long)]
    pub(crate) cy: Option<f64>,
}

impl CameraArgs {
    /// The camera of this run: `--calib` read and checked once, the flags on top of it.
    pub(crate) fn camera(&self) -> Result<Camera<'_>> {
        let (file, rig) = match (self.calib.is_empty(), self.rectify) {
            (true, _) => (None, None),
            (false, false) => (Some(read_rectified(&self.calib)?), None),
            (false, true) => (None, Some(RigFile::read(&self.calib)?)),
        };
        Ok(Camera {
            args: self,
            file,
            rig,
        })
    }
}

/// The rectification check of a pair (none with --no-rectification-check): a warning on
/// stderr, naming `name`, when its rows do not line up; the `"rectification"` value of
/// `--json`, with the rectification applied (`rectifier`) when there was one.
pub(crate) fn rectification_report(
    args: &CameraArgs,
    left: &RgbImage,
    right: &RgbImage,
    max_disp: usize,
    rectifier: Option<&Rectifier>,
    name: &Path,
) -> serde_json::Value {
    let applied = rectifier.map(Rectifier::summary);
    if args.no_rectification_check {
        return serde_json::json!({"checked": false, "applied": applied});
    }
    let al = check_alignment(left, right, max_disp);
    if let Some(w) = al.warning() {
        eprintln!("warning: {}: {w}", name.display());
    }
    serde_json::json!({"checked": true, "vertical_px": al.vertical_px,
                       "median_offset_px": al.median_offset_px, "matches": al.matches,
                       "corners": al.corners, "ms": al.millis, "misaligned": al.misaligned(),
                       "applied": applied})
}

/// What a subcommand says when it needs a camera and has none.
pub(crate) fn needs_camera(what: &str) -> String {
    format!("{what} needs the camera: --calib FILE, or --focal and --baseline")
}

/// [`CameraArgs`] with its calibration file read: the calibration of each image follows
/// without reading the file again.
pub(crate) struct Camera<'a> {
    args: &'a CameraArgs,
    /// The file's rectified camera (without --rectify).
    file: Option<Calibration>,
    /// The files' rig (with --rectify): the rectified camera depends on the image size.
    rig: Option<RigFile>,
}

impl Camera<'_> {
    /// The calibration of a `width x height` image: the file's values, then the flags on
    /// top, the principal point by default the image centre; `None` when neither gives a
    /// focal length and a baseline.
    pub(crate) fn calibration(&self, width: usize, height: usize) -> Result<Option<Calibration>> {
        let a = self.args;
        let file = match &self.rig {
            Some(rig) => Some(self.rectified(rig, width, height)?),
            None => self.file,
        };
        let (Some(focal), Some(baseline)) = (
            a.focal.or(file.map(|c| c.focal)),
            a.baseline.or(file.map(|c| c.baseline)),
        ) else {
            return Ok(None);
        };
        let cal = Calibration {
            focal,
            baseline,
            cx: a
                .cx
                .or(file.map(|c| c.cx))
                .unwrap_or((width as f64 - 1.0) / 2.0),
            cy: a
                .cy
                .or(file.map(|c| c.cy))
                .unwrap_or((height as f64 - 1.0) / 2.0),
            doffs: a.doffs.or(file.map(|c| c.doffs)).unwrap_or(0.0),
            unit: file.and_then(|c| c.unit),
            format: match file {
                Some(c)
                    if [a.focal, a.baseline, a.doffs, a.cx, a.cy]
                        .iter()
                        .all(Option::is_none) =>
                {
                    c.format
                }
                Some(_) => "--calib with flag overrides",
                None => "command line",
            },
        };
        // The flags go through the same checks as a file's values.
        cal.validate().map_err(anyhow::Error::msg)?;
        Ok(Some(cal))
    }

    /// The rectified camera of `rig` for `width x height` pairs; a size of 0 (asked before
    /// any image is read) takes the size the calibration states.
    fn rectified(&self, rig: &RigFile, width: usize, height: usize) -> Result<Calibration> {
        let size = match (width, rig) {
            (0, RigFile::Raw(r)) => r.size,
            (0, RigFile::Solved(r)) => r.size,
            _ => Some((width, height)),
        };
        let (w, h) = match size {
            Some(s) => s,
            None => bail!(
                "{}: the calibration states no image size, which the rectified camera needs \
                 before the pair is read (--hints-depth-scale with --rectify)",
                self.calib_names()
            ),
        };
        rectified_calibration(rig, w, h, self.args.alpha)
            .map_err(|m| anyhow::anyhow!("{}: {m}", self.calib_names()))
    }

    /// The rectification of `width x height` pairs with --rectify, `None` without.
    pub(crate) fn rectifier(&self, width: usize, height: usize) -> Result<Option<Rectifier>> {
        let Some(rig) = &self.rig else {
            return Ok(None);
        };
        Rectifier::new(rig, width, height, self.args.alpha)
            .map(Some)
            .map_err(|m| anyhow::anyhow!("{}: {m}", self.calib_names()))
    }

    fn calib_names(&self) -> String {
        file_names(&self.args.calib)
    }

    /// Whether a camera is given (before any image is read): errors as [`Camera::required`].
    pub(crate) fn check_given(&self, what: &str) -> Result<()> {
        if self.rig.is_some() {
            return Ok(());
        }
        self.required(1, 1, what).map(|_| ())
    }

    /// [`Camera::calibration`], required by `what`.
    pub(crate) fn required(&self, width: usize, height: usize, what: &str) -> Result<Calibration> {
        self.calibration(width, height)?
            .with_context(|| needs_camera(what))
    }
}

/// Sparse hints and the guidance settings: the flags of [`GuidanceConfig`] (the one
/// guidance configuration; unset values take the paper's inference-time defaults for each
/// mode, or what the weights recorded).
#[derive(Args, Clone, Default)]
pub(crate) struct HintArgs {
    /// Sparse hints: KITTI 16-bit PNG (d * 256, 0 = none) or PFM (0 / NaN / inf = none).
    #[arg(id = "hints", long = "hints")]
    pub(crate) path: Option<PathBuf>,
    /// Read --hints as a 16-bit depth PNG with this many units per depth unit (needs
    /// --calib, or --focal and --baseline; disparity = f B / depth - doffs).
    #[arg(long = "hints-depth-scale")]
    pub(crate) depth_scale: Option<f32>,
    #[command(flatten)]
    pub(crate) guidance: GuidanceConfig,
}

impl HintArgs {
    /// The guidance settings with `mode`.
    pub(crate) fn config(&self, mode: GuidanceMode) -> GuidanceConfig {
        self.guidance.clone().with_mode(mode)
    }

    /// Reads the hint file, if any, checked against the image size and `max_disp`.
    pub(crate) fn read(&self, cam: &Camera, max_disp: usize) -> Result<Option<SparseHints>> {
        let Some(path) = &self.path else {
            return Ok(None);
        };
        let hints = match self.depth_scale {
            Some(scale) => {
                // The principal point does not enter the depth -> disparity conversion.
                let c = cam.required(0, 0, "--hints-depth-scale")?;
                SparseHints::read_depth_png(
                    path,
                    scale,
                    c.focal as f32,
                    c.baseline as f32,
                    c.doffs as f32,
                    max_disp,
                )?
            }
            None => SparseHints::read(path, max_disp)?,
        };
        Ok(Some(hints))
    }
}

/// One line of metrics for the terminal.
pub(crate) fn metrics_line(m: &Metrics) -> String {
    format!(
        "EPE {:.4} px  bad-1 {:.2} %  bad-2 {:.2} %  bad-3 {:.2} %  bad-4 {:.2} %  bad-5 {:.2} %  D1 {:.2} %  ({} valid px)",
        m.epe,
        100.0 * m.bad1,
        100.0 * m.bad2,
        100.0 * m.bad3,
        100.0 * m.bad4,
        100.0 * m.bad5,
        100.0 * m.d1,
        m.valid_px
    )
}

/// `HxW` as (height, width).
pub(crate) fn parse_size(s: &str) -> Result<(usize, usize)> {
    let (h, w) = s
        .to_ascii_lowercase()
        .split_once('x')
        .map(|(h, w)| (h.trim().parse(), w.trim().parse()))
        .with_context(|| format!("size '{s}': expected HxW, e.g. 256x512"))?;
    match (h, w) {
        (Ok(h), Ok(w)) => Ok((h, w)),
        _ => bail!("size '{s}': expected HxW, e.g. 256x512"),
    }
}
