//! `guided-stereo`: the command-line tool, a thin layer over the library.

/// mimalloc keeps the pages of freed 5-D volumes for the next layer instead of returning them
/// to the OS (glibc's malloc unmaps every block over its mmap threshold, so each layer paid
/// page faults and TLB shootdowns).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use serde_json::json;

use guided_stereo::bench::bench_forward;
use guided_stereo::evaluation::{evaluate_modes, table, EvalMode, ModeRecord};
use guided_stereo::guidance::patterns::{valid_range, HintNoise, HintPattern};
use guided_stereo::guidance::{full_fields, Downsample, GuidanceConfig, GuidanceMode, SparseHints};
use guided_stereo::image_io::decode_rgb;
use guided_stereo::plot::{line_plot, Series};
use guided_stereo::weights::{import_pytorch, save_safetensors};
use guided_stereo::{
    evaluate, read_pair, read_rgb, Backend, Disparity, Metrics, PsmNetConfig, StereoModel, Tiling,
    Variant, WeightsSource,
};

#[derive(Parser)]
#[command(
    name = "guided-stereo",
    version,
    about = "Deep stereo matching (PSMNet) with sparse depth guidance, on CPU or GPU"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Disparity for a stereo pair, or for directories / globs of pairs.
    Infer(InferArgs),
    /// Runs the bundled Motorcycle pair through the bundled weights and scores it.
    Demo(DemoArgs),
    /// Scores the prediction for a pair against ground truth (EPE, bad-1/2/3, D1).
    Eval(EvalArgs),
    /// Converts an official PyTorch checkpoint to burn-native safetensors.
    Convert(ConvertArgs),
    /// Sparsity expansion of hints over the left image (writes the expanded map).
    Expand(ExpandArgs),
    /// Times the evaluation forward pass (time, GFLOP/s, peak memory).
    Bench(BenchArgs),
    /// Trains (supervised or self-supervised, with or without guidance) from a TOML config.
    Train(TrainArgs),
}

/// Options that choose the network and its weights.
#[derive(Args, Clone)]
struct ModelArgs {
    /// Weights: `kitti2015` (bundled official weights, the default), `guided` (the bundled
    /// guided checkpoint with the recommended guidance: use it with --hints), `guided-fs`
    /// (the same network with only the f^s guidance it was trained with), a burn `.safetensors`, a training checkpoint's
    /// `model.bpk`, or an official PyTorch checkpoint (`.tar`/`.pth`/`.pt`).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Network variant: stacked or basic.
    #[arg(long, default_value = "stacked")]
    variant: Variant,
    /// Disparity levels (multiple of 4).
    #[arg(long, default_value_t = 192)]
    max_disp: usize,
    /// Upsampling convention: true for the 2018 official weights, false for torch >= 1.x ones.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    align_corners: bool,
    /// Compute backend: flex (CPU, default), ndarray (feature `ndarray`), wgpu (feature `wgpu`).
    #[arg(long, default_value = "flex")]
    device: Backend,
    /// Run in horizontal strips of this many output rows: the memory of a strip instead of
    /// the whole image (results close to, not equal to, whole-image ones; README "Tiled
    /// inference").
    #[arg(long)]
    tile_rows: Option<usize>,
    /// Rows of context above and below each strip (with --tile-rows).
    #[arg(long, default_value_t = 64, requires = "tile_rows")]
    tile_overlap: usize,
}

impl ModelArgs {
    fn config(&self) -> PsmNetConfig {
        PsmNetConfig::new()
            .with_variant(self.variant)
            .with_max_disp(self.max_disp)
            .with_align_corners(self.align_corners)
    }

    fn load(&self) -> Result<StereoModel> {
        let device = self.device.device()?;
        let source = match self.weights.as_deref() {
            None => WeightsSource::Kitti2015,
            Some(p) if p == Path::new("kitti2015") => WeightsSource::Kitti2015,
            Some(p) if p == Path::new("guided-fs") => WeightsSource::GuidedFs,
            Some(p) if p == Path::new("guided") => WeightsSource::Guided,
            Some(p) => WeightsSource::File(p),
        };
        if self.variant == Variant::Basic && !matches!(source, WeightsSource::File(_)) {
            bail!("the bundled weights are for the stacked variant; pass --weights for basic")
        }
        let mut model = StereoModel::load(&self.config(), source, &device)?;
        model.tiling = self.tile_rows.map(|rows| Tiling {
            rows,
            overlap: self.tile_overlap,
        });
        Ok(model)
    }
}

/// Where to write a prediction.
#[derive(Args, Clone, Default)]
struct OutputArgs {
    /// Disparity as KITTI 16-bit PNG (d * 256). With a directory input: an output directory.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Disparity as PFM (float). With a directory input: an output directory.
    #[arg(long)]
    pfm: Option<PathBuf>,
    /// Colour-mapped disparity PNG. With a directory input: an output directory.
    #[arg(long)]
    color: Option<PathBuf>,
    /// Depth map (PFM float in the unit of --baseline, or 16-bit PNG in --depth-scale units).
    #[arg(long, requires_all = ["focal", "baseline"])]
    depth: Option<PathBuf>,
    /// Depth PNG value per unit of depth (1000 = millimetres when the baseline is in metres).
    #[arg(long, default_value_t = 1000.0)]
    depth_scale: f32,
}

/// Camera geometry, for depth output and depth-map hints.
#[derive(Args, Clone, Default)]
struct CameraArgs {
    /// Focal length in pixels.
    #[arg(long)]
    focal: Option<f32>,
    /// Stereo baseline; depth is in this unit.
    #[arg(long)]
    baseline: Option<f32>,
    /// Disparity offset of the principal points (Middlebury `doffs`): Z = f B / (d + doffs).
    #[arg(long, default_value_t = 0.0)]
    doffs: f32,
}

/// Sparse hints and the guidance parameters (full-resolution units; unset values take the
/// paper's inference-time defaults for each mode).
#[derive(Args, Clone, Default)]
struct GuidanceArgs {
    /// Sparse hints: KITTI 16-bit PNG (d * 256, 0 = none) or PFM (0 / NaN / inf = none).
    #[arg(long)]
    hints: Option<PathBuf>,
    /// Read --hints as a 16-bit depth PNG with this many units per depth unit (needs
    /// --focal and --baseline; disparity = f B / depth - doffs).
    #[arg(long, requires_all = ["focal", "baseline"])]
    hints_depth_scale: Option<f32>,
    /// Colour threshold of the expansion regions (0..255).
    #[arg(long, default_value_t = 15.0)]
    tau: f64,
    /// Arm length limit L of the expansion regions (px, anchor excluded).
    #[arg(long, default_value_t = 30)]
    length: usize,
    /// GSM height (default 10).
    #[arg(long)]
    k: Option<f64>,
    /// GSM width in px (default 1).
    #[arg(long)]
    c: Option<f64>,
    /// Gaussian height of expand / f / fs (default 20).
    #[arg(long)]
    h: Option<f64>,
    /// Gaussian width in px of expand / f / fs (default 1).
    #[arg(long)]
    w: Option<f64>,
    /// Distance sensitivity in px (f: 30, fs: 1).
    #[arg(long)]
    v: Option<f64>,
    /// fs floor (default 0.1).
    #[arg(long)]
    b: Option<f64>,
    /// Passage to the 1/4 grid: nearest or closest (default: nearest for gsm, closest else).
    #[arg(long)]
    downsample: Option<Downsample>,
    /// Map disparities to the exact quarter level of the trilinear upsampling instead of d/4.
    #[arg(long)]
    exact_levels: bool,
    /// Log-odds of the hint prior before the soft-argmin (0: off; default: what the
    /// checkpoint recorded, else off).
    #[arg(long)]
    prior_logit: Option<f64>,
    /// Width in px of the hint prior's Gaussian (default 1).
    #[arg(long)]
    prior_width: Option<f64>,
    /// Distance scale in px of the hint prior's log-odds (default 30).
    #[arg(long)]
    prior_dist: Option<f64>,
    /// Temperature of the network's distribution where the hint prior acts (default 1).
    #[arg(long)]
    prior_temp: Option<f64>,
    /// Log-odds of the hint prior's wide layer (a second expansion with --prior-wide-tau /
    /// --prior-wide-length for pixels the first misses; 0: off).
    #[arg(long)]
    prior_wide_logit: Option<f64>,
    /// Colour threshold of the wide layer (default 40).
    #[arg(long)]
    prior_wide_tau: Option<f64>,
    /// Arm length in px of the wide layer (default 60).
    #[arg(long)]
    prior_wide_length: Option<usize>,
    /// Drop hints further than this many px from the median of their same-colour
    /// neighbours before expansion (0: off; default: what the checkpoint recorded, else off).
    #[arg(long)]
    reject: Option<f64>,
    /// Neighbourhood radius in px of --reject (default: three mean hint spacings, 10 to 60).
    #[arg(long)]
    reject_radius: Option<usize>,
}

impl GuidanceArgs {
    fn config(&self, mode: GuidanceMode) -> GuidanceConfig {
        GuidanceConfig::new()
            .with_mode(mode)
            .with_tau(self.tau)
            .with_length(self.length)
            .with_k(self.k)
            .with_c(self.c)
            .with_h(self.h)
            .with_w(self.w)
            .with_v(self.v)
            .with_b(self.b)
            .with_downsample(self.downsample)
            .with_exact_levels(self.exact_levels)
            .with_prior_logit(self.prior_logit)
            .with_prior_width(self.prior_width)
            .with_prior_dist(self.prior_dist)
            .with_prior_temp(self.prior_temp)
            .with_prior_wide_logit(self.prior_wide_logit)
            .with_prior_wide_tau(self.prior_wide_tau)
            .with_prior_wide_length(self.prior_wide_length)
            .with_reject(self.reject)
            .with_reject_radius(self.reject_radius)
    }

    /// Reads the hint file, if any, checked against the image size and `max_disp`.
    fn read(&self, cam: &CameraArgs, max_disp: usize) -> Result<Option<SparseHints>> {
        let Some(path) = &self.hints else {
            return Ok(None);
        };
        let hints = match (self.hints_depth_scale, cam.focal, cam.baseline) {
            (Some(scale), Some(f), Some(b)) => {
                SparseHints::read_depth_png(path, scale, f, b, cam.doffs, max_disp)?
            }
            _ => SparseHints::read(path, max_disp)?,
        };
        Ok(Some(hints))
    }
}

#[derive(Args)]
struct InferArgs {
    /// Left image, a directory of left images, or a glob (quote it).
    #[arg(long)]
    left: String,
    /// Right image, directory or glob, matched to the left ones by sorted order.
    #[arg(long)]
    right: String,
    #[command(flatten)]
    output: OutputArgs,
    #[command(flatten)]
    camera: CameraArgs,
    #[command(flatten)]
    guidance: GuidanceArgs,
    /// Guidance mode used with --hints: none, gsm, expand, f or fs (default: what the weights
    /// recorded, with all its parameters; fs for weights that recorded none).
    #[arg(long = "guidance")]
    guidance_mode: Option<GuidanceMode>,
    #[command(flatten)]
    model: ModelArgs,
    /// Print one JSON object per pair on stdout.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct ExpandArgs {
    /// Left image (colour regions are grown on it).
    #[arg(long)]
    left: PathBuf,
    #[command(flatten)]
    guidance: GuidanceArgs,
    #[command(flatten)]
    camera: CameraArgs,
    /// Expanded disparity as KITTI 16-bit PNG (0 outside every region).
    #[arg(long)]
    out: PathBuf,
    /// Colour-mapped picture of the expanded map.
    #[arg(long)]
    color: Option<PathBuf>,
    /// Print one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct DemoArgs {
    /// Folder for the outputs (colour map, KITTI PNG).
    #[arg(long, default_value = "demo-output")]
    out_dir: PathBuf,
    /// Compute backend.
    #[arg(long, default_value = "flex")]
    device: Backend,
    /// Skip the second half (the bundled guided checkpoint with 5 % hints).
    #[arg(long)]
    no_guided: bool,
    /// Print one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct EvalArgs {
    /// Left image.
    #[arg(long)]
    left: PathBuf,
    /// Right image.
    #[arg(long)]
    right: PathBuf,
    /// Ground truth: KITTI 16-bit PNG (d * 256, 0 invalid) or PFM (0/inf invalid).
    #[arg(long)]
    gt: PathBuf,
    #[command(flatten)]
    guidance: GuidanceArgs,
    #[command(flatten)]
    camera: CameraArgs,
    /// Sample hints from the ground truth at this density (fraction of valid pixels).
    #[arg(long, conflicts_with = "hints")]
    hint_density: Option<f64>,
    /// Seed of the hint sampling (nested across densities).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Modes to compare, comma-separated: none, paste (expanded hints over the unguided
    /// output), guided (what the weights recorded, e.g. `--weights guided`), gsm, expand, f,
    /// fs (default: none without hints; with hints none, paste, guided when the weights
    /// recorded a guidance, gsm, expand, f, fs).
    #[arg(long, value_delimiter = ',')]
    modes: Vec<EvalMode>,
    /// How hints are sampled from the ground truth (with --hint-density / --densities):
    /// uniform, lidar:BEAMS (scan lines, parallax outliers at depth edges) or grid:WxH.
    #[arg(long, default_value = "uniform")]
    hint_pattern: HintPattern,
    /// Gaussian noise (px) added to every hint (seeded by --seed).
    #[arg(long, default_value_t = 0.0)]
    hint_noise: f64,
    /// Fraction of hints replaced by a uniform value over the ground truth's range.
    #[arg(long, default_value_t = 0.0)]
    hint_outliers: f64,
    /// Density sweep: sample hints at each density and compare the modes (writes --plot).
    #[arg(long, value_delimiter = ',', conflicts_with_all = ["hints", "hint_density"])]
    densities: Vec<f64>,
    /// PNG plot of EPE against density per mode (with --densities).
    #[arg(long, default_value = "eval_sweep.png")]
    plot: PathBuf,
    #[command(flatten)]
    model: ModelArgs,
    /// Print one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct ConvertArgs {
    /// Official PyTorch checkpoint (legacy pickle or zip format), or a training checkpoint
    /// (a run's `checkpoints/step_N` or `best` folder, or its `model.bpk`): its guidance is
    /// recorded in the output so that inference with hints uses the trained parameters.
    #[arg(long)]
    input: PathBuf,
    /// Output burn-native `.safetensors`.
    #[arg(long)]
    output: PathBuf,
    /// Network variant of the checkpoint.
    #[arg(long, default_value = "stacked")]
    variant: Variant,
    /// Print one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct TrainArgs {
    /// Training config (TOML), e.g. configs/quick_synthetic.toml.
    #[arg(long)]
    config: PathBuf,
    /// Run folder (default: runs/<name>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Continue from the latest checkpoint in the run folder.
    #[arg(long)]
    resume: bool,
    /// Override the number of steps of the config.
    #[arg(long)]
    steps: Option<u64>,
    /// Print one JSON object per log line on stdout instead of a progress bar.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct BenchArgs {
    /// Input sizes HxW (repeatable).
    #[arg(long, default_values = ["256x512"])]
    size: Vec<String>,
    /// Timed runs per size (after one warm-up).
    #[arg(long, default_value_t = 3)]
    runs: usize,
    /// Network variant.
    #[arg(long, default_value = "stacked")]
    variant: Variant,
    /// Disparity levels.
    #[arg(long, default_value_t = 192)]
    max_disp: usize,
    /// Compute backend.
    #[arg(long, default_value = "flex")]
    device: Backend,
    /// Also time sparsity expansion + 1/4 downsampling on the bundled Motorcycle pair
    /// (741x500) with 5 % hints sampled from its ground truth.
    #[arg(long)]
    expansion: bool,
    /// Also time the guided forward in this mode against the unguided one on the bundled
    /// Motorcycle pair, alternating (5 % hints).
    #[arg(long)]
    guided: Option<GuidanceMode>,
    /// Also time one supervised training step (forward, backward, Adam) at the first --size.
    #[arg(long)]
    train: bool,
    /// Also time an N x N fp32 matrix product (the CPU's practical peak, e.g. 2048).
    #[arg(long)]
    gemm: Option<usize>,
    /// Also time PSMNet's 3-D convolutions (forward, dX, dW at the 256x512 cost volume):
    /// burn-flex's ops against this crate's kernels.
    #[arg(long)]
    conv_ops: bool,
    /// Skip the plain forward benchmark (with --expansion / --guided / --train / --gemm).
    #[arg(long)]
    no_forward: bool,
    /// Print one JSON object per measurement on stdout.
    #[arg(long)]
    json: bool,
}

/// mimalloc's `purge_delay` option (`mi_option_purge_delay` in mimalloc 3's `mimalloc.h`).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Keeps freed memory mapped for reuse (unless `MIMALLOC_PURGE_DELAY` says otherwise): a
/// training step re-faults gigabytes of fresh zeroed pages otherwise (15.0 s against 21.7 s at
/// 256x512, peak RSS 4.2 against 3.6 GiB; README "Speed").
fn configure_allocator() {
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        // SAFETY: called once at the start of main, before any other thread exists.
        unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
    }
}

fn main() -> ExitCode {
    configure_allocator();
    guided_stereo::device::configure_cpu_threads();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Infer(a) => infer(a),
        Command::Demo(a) => demo(a),
        Command::Eval(a) => eval(a),
        Command::Convert(a) => convert(a),
        Command::Expand(a) => expand(a),
        Command::Bench(a) => bench(a),
        Command::Train(a) => train(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Expands a file, a directory (its PNG files) or a glob into a sorted list of files.
fn expand_inputs(spec: &str) -> Result<Vec<PathBuf>> {
    let p = Path::new(spec);
    let mut files: Vec<PathBuf> = if p.is_dir() {
        std::fs::read_dir(p)
            .with_context(|| format!("{spec}: cannot list directory"))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|f| f.is_file() && f.extension().is_some_and(|e| e.eq_ignore_ascii_case("png")))
            .collect()
    } else if p.exists() {
        vec![p.to_path_buf()]
    } else if spec.contains(['*', '?', '[']) {
        glob::glob(spec)
            .with_context(|| format!("{spec}: bad glob pattern"))?
            .filter_map(|r| r.ok())
            .filter(|f| f.is_file())
            .collect()
    } else {
        bail!("{spec}: no such file or directory");
    };
    files.sort();
    if files.is_empty() {
        bail!("{spec}: no images found");
    }
    Ok(files)
}

/// Output path for `input` inside `target` when several pairs are processed.
fn output_for(target: &Path, input: &Path, many: bool, ext: &str) -> Result<PathBuf> {
    if !many {
        return Ok(target.to_path_buf());
    }
    std::fs::create_dir_all(target)
        .with_context(|| format!("{}: cannot create output directory", target.display()))?;
    let stem = input
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into());
    Ok(target.join(format!("{stem}.{ext}")))
}

/// One output file of `infer`.
#[derive(Clone, Copy, PartialEq)]
enum Output {
    /// `--out`: KITTI 16-bit PNG.
    Kitti,
    /// `--pfm`.
    Pfm,
    /// `--color`.
    Color,
    /// `--depth`, PNG or PFM by its extension.
    Depth { png: bool },
}

impl Output {
    fn flag(self) -> &'static str {
        match self {
            Self::Kitti => "--out",
            Self::Pfm => "--pfm",
            Self::Color => "--color",
            Self::Depth { .. } => "--depth",
        }
    }
}

/// The files the outputs of `input` go to, or an error when two of them would be the same
/// file (they would overwrite each other): checked before the network runs.
fn plan_outputs(out: &OutputArgs, input: &Path, many: bool) -> Result<Vec<(Output, PathBuf)>> {
    let png = out
        .depth
        .as_deref()
        .is_some_and(|t| t.extension().is_some_and(|e| e.eq_ignore_ascii_case("png")));
    let planned: Vec<(Output, PathBuf)> = [
        (Output::Kitti, out.out.as_deref(), "png"),
        (Output::Pfm, out.pfm.as_deref(), "pfm"),
        (Output::Color, out.color.as_deref(), "png"),
        (
            Output::Depth { png },
            out.depth.as_deref(),
            if png { "png" } else { "pfm" },
        ),
    ]
    .into_iter()
    .filter_map(|(o, t, ext)| t.map(|t| (o, t, ext)))
    .map(|(o, t, ext)| Ok((o, output_for(t, input, many, ext)?)))
    .collect::<Result<_>>()?;
    for (i, (oa, pa)) in planned.iter().enumerate() {
        if let Some((ob, _)) = planned[..i].iter().find(|(_, pb)| pb == pa) {
            bail!(
                "{}: {} and {} would both write this file; give them different paths or directories",
                pa.display(),
                ob.flag(),
                oa.flag()
            );
        }
    }
    Ok(planned)
}

/// Writes `disp` to the files [`plan_outputs`] chose; returns their paths.
fn write_outputs(
    disp: &Disparity,
    out: &OutputArgs,
    cam: &CameraArgs,
    planned: Vec<(Output, PathBuf)>,
) -> Result<Vec<PathBuf>> {
    for (o, p) in &planned {
        match *o {
            Output::Kitti => disp.write_kitti_png(p)?,
            Output::Pfm => disp.write_pfm(p)?,
            Output::Color => disp.write_color(p, None)?,
            Output::Depth { png } => {
                // clap requires --focal and --baseline with --depth.
                let (Some(f), Some(b)) = (cam.focal, cam.baseline) else {
                    bail!("--depth needs --focal and --baseline");
                };
                let depth = disp.to_depth(f, b, cam.doffs);
                if png {
                    write_depth_png(&depth, out.depth_scale, p)?;
                } else {
                    depth.write_pfm(p)?;
                }
            }
        }
    }
    Ok(planned.into_iter().map(|(_, p)| p).collect())
}

/// A depth map as a 16-bit PNG of `z * scale`. A depth beyond 65535 / `scale` does not fit.
/// Decision: such pixels are written as 0, "no value" (as KITTI's maps mark missing depth),
/// and the count is reported on stderr, never a silently saturated 65535.
fn write_depth_png(depth: &Disparity, scale: f32, p: &Path) -> Result<()> {
    let limit = 65535.0 / scale;
    let beyond = depth
        .data
        .iter()
        .filter(|z| z.is_finite() && **z > limit)
        .count();
    if beyond > 0 {
        eprintln!(
            "{}: {beyond} pixels deeper than {limit:.3} (the 16-bit range at \
             --depth-scale {scale}) written as 0 = no value; use a PFM output for all of them",
            p.display()
        );
    }
    let scaled = Disparity::new(
        depth.width,
        depth.height,
        depth
            .data
            .iter()
            .map(|&z| {
                if z.is_finite() && z <= limit {
                    z * scale / 256.0
                } else {
                    f32::NAN
                }
            })
            .collect(),
    )?;
    // write_kitti_png multiplies by 256: the stored value is z * scale.
    Ok(scaled.write_kitti_png(p)?)
}

fn infer(a: InferArgs) -> Result<()> {
    let lefts = expand_inputs(&a.left)?;
    let rights = expand_inputs(&a.right)?;
    if lefts.len() != rights.len() {
        bail!(
            "{} left images ({}) but {} right images ({})",
            lefts.len(),
            a.left,
            rights.len(),
            a.right
        );
    }
    let out = &a.output;
    if out.out.is_none() && out.pfm.is_none() && out.color.is_none() && out.depth.is_none() {
        bail!("nothing to write: give --out, --pfm, --color or --depth");
    }
    let many = lefts.len() > 1 || Path::new(&a.left).is_dir();
    if a.guidance.hints.is_some() && many {
        bail!("--hints takes one hint file: use it with a single pair");
    }
    let hints = a.guidance.read(&a.camera, a.model.max_disp)?;
    let base = a.guidance.config(GuidanceMode::None);
    let mut model = a.model.load()?;
    let gcfg = match (&hints, a.guidance_mode) {
        (None, _) => base,
        (Some(_), None) => model.default_guidance(base),
        (Some(_), Some(m)) => model.resolve_guidance(base.with_mode(m)),
    };
    let layer = gcfg.init(&model.device)?;
    let bar = if many && !a.json {
        indicatif::ProgressBar::new(lefts.len() as u64).with_style(
            indicatif::ProgressStyle::with_template(
                "{bar:30} {pos}/{len} pairs, {elapsed} elapsed, ETA {eta} {msg}",
            )
            .expect("template"),
        )
    } else {
        indicatif::ProgressBar::hidden()
    };
    for (l, r) in lefts.iter().zip(&rights) {
        bar.set_message(l.display().to_string());
        let planned = plan_outputs(out, l, many)?;
        let (li, ri) = read_pair(l, r)?;
        if let Some(t) = model.fit_memory(li.height, li.width)? {
            eprintln!(
                "{}: the whole image would not fit the available memory: running in strips of {} rows (--tile-rows)",
                l.display(),
                t.rows
            );
        }
        if let (Some(h), Some(path)) = (&hints, &a.guidance.hints) {
            // Named here: the hint file is the one of the wrong size, not the pair.
            h.check_size(li.width, li.height)
                .with_context(|| format!("{}", path.display()))?;
        }
        let t = Instant::now();
        let disp = match &hints {
            Some(h) => model.predict_guided(&li, &ri, h, &layer, &gcfg),
            None => model.predict(&li, &ri),
        }
        .with_context(|| format!("pair {} / {}", l.display(), r.display()))?;
        let secs = t.elapsed().as_secs_f64();
        let written = write_outputs(&disp, out, &a.camera, planned)?;
        if a.json {
            println!(
                "{}",
                json!({"left": l, "right": r, "width": disp.width, "height": disp.height,
                       "seconds": secs, "written": written, "guidance": gcfg.mode.name(),
                       "hints": hints.as_ref().map(|h| h.count()),
                       "tile_rows": model.tiling.map(|t| t.rows),
                       "tile_overlap": model.tiling.map(|t| t.overlap),
                       "peak_rss_mib": guided_stereo::bench::peak_rss_mib()})
            );
        } else if !many {
            println!(
                "{}x{} in {secs:.2} s -> {}",
                disp.width,
                disp.height,
                written
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    if many && !a.json {
        println!("{} pairs done", lefts.len());
    }
    Ok(())
}

fn metrics_line(m: &Metrics) -> String {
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

fn eval(a: EvalArgs) -> Result<()> {
    let (l, r) = read_pair(&a.left, &a.right)?;
    let gt = Disparity::read(&a.gt)?;
    if (gt.width, gt.height) != (l.width, l.height) {
        bail!(
            "{}: ground truth is {}x{} but the images are {}x{}",
            a.gt.display(),
            gt.width,
            gt.height,
            l.width,
            l.height
        );
    }
    for &d in a.densities.iter().chain(&a.hint_density) {
        if !(d > 0.0 && d <= 1.0) {
            bail!("hint density {d} is not in (0, 1]");
        }
    }
    let file_hints = a.guidance.read(&a.camera, a.model.max_disp)?;
    if let Some(h) = &file_hints {
        h.check_size(l.width, l.height)
            .with_context(|| format!("{}", a.guidance.hints.as_ref().unwrap().display()))?;
    }
    let guided = file_hints.is_some() || a.hint_density.is_some() || !a.densities.is_empty();
    let noise = HintNoise {
        sigma: a.hint_noise,
        outliers: a.hint_outliers,
    };
    noise.validate()?;
    // Parameters are checked before the network runs.
    let base = a.guidance.config(GuidanceMode::None);
    base.validate()?;
    let unguided_only = |m: &EvalMode| *m == EvalMode::Net(GuidanceMode::None);
    let modes = if !a.modes.is_empty() {
        a.modes.clone()
    } else if guided {
        vec![
            EvalMode::Net(GuidanceMode::None),
            EvalMode::Paste,
            EvalMode::Guided,
            EvalMode::Net(GuidanceMode::Gsm),
            EvalMode::Net(GuidanceMode::Expand),
            EvalMode::Net(GuidanceMode::F),
            EvalMode::Net(GuidanceMode::Fs),
        ]
    } else {
        vec![EvalMode::Net(GuidanceMode::None)]
    };
    if !guided && !modes.iter().all(unguided_only) {
        bail!("guidance modes need hints: give --hints, --hint-density or --densities");
    }
    let mut model = a.model.load()?;
    if let Some(t) = model.fit_memory(l.height, l.width)? {
        eprintln!(
            "the whole image would not fit the available memory: running in strips of {} rows (--tile-rows)",
            t.rows
        );
    }
    // `guided` only where the weights recorded a guidance (explicitly asked: an error).
    let modes: Vec<EvalMode> = if a.modes.is_empty() && !model.has_guidance() {
        modes
            .into_iter()
            .filter(|m| *m != EvalMode::Guided)
            .collect()
    } else {
        modes
    };
    let pair = (&l, &r, &gt);

    let hints_at = |p: f64| -> Result<SparseHints> {
        let clean = a.hint_pattern.sample(&gt, p, a.seed)?;
        Ok(noise.apply(&clean, valid_range(&gt), a.model.max_disp, a.seed)?)
    };
    if !a.densities.is_empty() {
        return sweep(&a, &model, pair, &modes, &base, &hints_at);
    }
    let (hints, density) = match (file_hints, a.hint_density) {
        (Some(h), _) => (
            noise.apply(&h, valid_range(&gt), a.model.max_disp, a.seed)?,
            None,
        ),
        (None, Some(p)) => (hints_at(p)?, Some(p)),
        (None, None) => (SparseHints::empty(l.width, l.height), None),
    };
    let records = evaluate_modes(&model, pair, &hints, &modes, &base, density, None)?;
    if a.json {
        if !guided {
            // The plain form: one metrics object (epe, bad1 .. bad5, d1, valid_px).
            let mut v = serde_json::to_value(records[0].all)?;
            v["seconds"] = json!(records[0].seconds);
            println!("{v}");
        } else {
            println!(
                "{}",
                json!({"left": a.left, "gt": a.gt, "hints": hints.count(), "density": density,
                       "pattern": a.hint_pattern.to_string(), "noise": noise,
                       "seed": a.seed, "records": records})
            );
        }
    } else if !guided {
        println!(
            "{}  [{:.2} s]",
            metrics_line(&records[0].all),
            records[0].seconds
        );
    } else {
        print!("{}", table(&records));
    }
    Ok(())
}

fn sweep(
    a: &EvalArgs,
    model: &StereoModel,
    pair: (
        &guided_stereo::RgbImage,
        &guided_stereo::RgbImage,
        &Disparity,
    ),
    modes: &[EvalMode],
    base: &GuidanceConfig,
    hints_at: &dyn Fn(f64) -> Result<SparseHints>,
) -> Result<()> {
    let mut records: Vec<ModeRecord> = Vec::new();
    let bar = if a.json {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new((a.densities.len() * modes.len()) as u64).with_style(
            indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} runs, ETA {eta} {msg}")
                .expect("template"),
        )
    };
    // The unguided prediction does not depend on the density: run it once, if a row uses it.
    let unguided = if modes.iter().any(|m| m.needs_unguided()) {
        let t = Instant::now();
        let disp = model.predict(pair.0, pair.1)?;
        Some((disp, t.elapsed().as_secs_f64()))
    } else {
        None
    };
    for &p in &a.densities {
        let hints = hints_at(p)?;
        bar.set_message(format!("{:.1} %", p * 100.0));
        records.extend(evaluate_modes(
            model,
            pair,
            &hints,
            modes,
            base,
            Some(p),
            unguided.as_ref(),
        )?);
        bar.inc(modes.len() as u64);
    }
    bar.finish_and_clear();
    let series: Vec<Series> = modes
        .iter()
        .map(|m| Series {
            name: m.name().into(),
            points: records
                .iter()
                .filter(|r| r.mode == m.name())
                .map(|r| (100.0 * r.density.unwrap_or(0.0), r.all.epe))
                .collect(),
        })
        .collect();
    line_plot(
        &a.plot,
        &format!(
            "EPE vs hint density ({})",
            a.left.file_name().unwrap_or_default().to_string_lossy()
        ),
        "hint density (% of valid GT pixels)",
        "EPE (px)",
        &series,
        (800, 500),
    )?;
    if a.json {
        println!(
            "{}",
            json!({"left": a.left, "gt": a.gt, "seed": a.seed, "plot": a.plot,
                   "pattern": a.hint_pattern.to_string(), "records": records})
        );
    } else {
        print!("{}", table(&records));
        println!("plot: {}", a.plot.display());
    }
    Ok(())
}

fn expand(a: ExpandArgs) -> Result<()> {
    let left = read_rgb(&a.left)?;
    let hints = a
        .guidance
        .read(&a.camera, usize::MAX)?
        .context("--hints is required")?;
    hints
        .check_size(left.width, left.height)
        .with_context(|| format!("{}", a.guidance.hints.as_ref().unwrap().display()))?;
    let cfg = a.guidance.config(GuidanceMode::Fs);
    let t = Instant::now();
    let fields = full_fields(&left, &hints, &cfg)?;
    let secs = t.elapsed().as_secs_f64();
    let data: Vec<f32> = (0..fields.disp.len())
        .map(|i| {
            if fields.in_region(i) {
                fields.disp[i]
            } else {
                f32::NAN
            }
        })
        .collect();
    let map = Disparity::new(fields.width, fields.height, data)?;
    map.write_kitti_png(&a.out)?;
    if let Some(c) = &a.color {
        map.write_color(c, None)?;
    }
    let coverage = fields.region_px() as f64 / fields.disp.len() as f64;
    if a.json {
        println!(
            "{}",
            json!({"hints": hints.count(), "region_px": fields.region_px(), "coverage": coverage,
                   "tau": a.guidance.tau, "length": a.guidance.length, "seconds": secs,
                   "out": a.out, "color": a.color})
        );
    } else {
        println!(
            "{} hints expanded over {:.1} % of the image (tau {}, L {}) in {:.1} ms -> {}",
            hints.count(),
            100.0 * coverage,
            a.guidance.tau,
            a.guidance.length,
            secs * 1e3,
            a.out.display()
        );
    }
    Ok(())
}

/// The bundled demo pair (Middlebury 2014 Motorcycle, quarter size; see data/PROVENANCE.md).
const DEMO_LEFT: &[u8] = include_bytes!("../data/motorcycle/left.png");
const DEMO_RIGHT: &[u8] = include_bytes!("../data/motorcycle/right.png");
const DEMO_GT: &[u8] = include_bytes!("../data/motorcycle/disp_gt.png");

fn demo(a: DemoArgs) -> Result<()> {
    std::fs::create_dir_all(&a.out_dir)
        .with_context(|| format!("{}: cannot create directory", a.out_dir.display()))?;
    // The embedded files go through the same readers as user files.
    let (l, r, gt) = demo_pair()?;
    let t = Instant::now();
    let model = StereoModel::kitti2015(&a.device.device()?)?;
    let load_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let disp = model.predict(&l, &r)?;
    let secs = t.elapsed().as_secs_f64();
    let m = evaluate(&disp, &gt, None)?;
    let color = a.out_dir.join("motorcycle_disparity_color.png");
    let png = a.out_dir.join("motorcycle_disparity.png");
    disp.write_color(&color, None)?;
    disp.write_kitti_png(&png)?;
    if !a.json {
        println!(
            "Middlebury Motorcycle ({}x{}), official PSMNet KITTI 2015 weights on {}",
            l.width, l.height, a.device
        );
        println!("{}", metrics_line(&m));
        println!("inference {secs:.2} s (weights loaded in {load_s:.2} s)");
        println!("wrote {} and {}", color.display(), png.display());
    }
    let mut v = serde_json::to_value(m)?;
    v["seconds"] = json!(secs);
    v["load_seconds"] = json!(load_s);
    v["color"] = json!(color);
    v["disparity"] = json!(png);
    v["device"] = json!(a.device.to_string());
    if !a.no_guided {
        // The product's point: the guided model with a few accurate depth points, beside the
        // same network unguided and beside pasting the expanded hints over that (the simplest
        // thing a user could do instead). Hints: 5 % of the ground-truth pixels (seed 0).
        let hints = SparseHints::sample_from_gt(&gt, 0.05, 0)?;
        let guided = StereoModel::load(&PsmNetConfig::new(), WeightsSource::Guided, &model.device)?;
        let cfg = guided.default_guidance(GuidanceConfig::new());
        let layer = cfg.init(&guided.device)?;
        let t = Instant::now();
        let gd = guided.predict_guided(&l, &r, &hints, &layer, &cfg)?;
        let gsecs = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let unguided = guided.predict(&l, &r)?;
        let usecs = t.elapsed().as_secs_f64();
        let fields = guided_stereo::guidance::cross_expand(
            &l.to_rgb8(),
            &hints,
            cfg.tau as f32,
            cfg.length,
        )?;
        let pasted = guided_stereo::evaluation::paste(&unguided, &fields)?;
        let mut rows = serde_json::Map::new();
        if !a.json {
            println!(
                "\nguided checkpoint with {} hints (5 % of the ground truth), side by side:",
                hints.count()
            );
        }
        for (name, d, secs, what) in [
            (
                "unguided",
                &unguided,
                usecs,
                "the same network without hints",
            ),
            (
                "paste",
                &pasted,
                usecs,
                "expanded hints pasted over the unguided output",
            ),
            (
                "guided",
                &gd,
                gsecs,
                "hint prior before the soft-argmin, recommended settings",
            ),
        ] {
            let m = evaluate(d, &gt, None)?;
            let color = a.out_dir.join(format!("motorcycle_{name}_color.png"));
            let png = a.out_dir.join(format!("motorcycle_{name}.png"));
            d.write_color(&color, None)?;
            d.write_kitti_png(&png)?;
            if !a.json {
                println!("{name:>9}: {}  [{secs:.2} s] ({what})", metrics_line(&m));
            }
            let mut g = serde_json::to_value(m)?;
            g["seconds"] = json!(secs);
            g["color"] = json!(color);
            g["disparity"] = json!(png);
            rows.insert(name.into(), g);
        }
        if !a.json {
            println!(
                "wrote motorcycle_{{unguided,paste,guided}}[_color].png in {}",
                a.out_dir.display()
            );
        }
        let mut g = serde_json::Value::Object(rows);
        g["hints"] = json!(hints.count());
        g["guidance"] = serde_json::to_value(&cfg)?;
        v["guided"] = g;
    }
    if a.json {
        println!("{v}");
    }
    Ok(())
}

fn sha256_file(path: &Path) -> Result<String> {
    use sha2::Digest;
    let bytes = std::fs::read(path).with_context(|| format!("{}", path.display()))?;
    Ok(format!("{:x}", sha2::Sha256::digest(&bytes)))
}

fn convert(a: ConvertArgs) -> Result<()> {
    let step_dir = if a.input.is_dir() {
        Some(a.input.clone())
    } else if a.input.extension().is_some_and(|e| e == "bpk") {
        Some(a.input.parent().unwrap_or(Path::new(".")).to_path_buf())
    } else {
        None
    };
    if let Some(dir) = step_dir {
        let guidance = guided_stereo::train::export_checkpoint(&dir, &a.output)?;
        let sha = sha256_file(&a.output)?;
        if a.json {
            println!(
                "{}",
                json!({"input": a.input, "output": a.output, "guidance": guidance, "sha256_output": sha})
            );
        } else {
            println!(
                "{} -> {}\nsha256 output {sha}",
                a.input.display(),
                a.output.display()
            );
            if let Some(g) = guidance {
                println!("trained guidance recorded: {}", serde_json::to_string(&g)?);
            }
        }
        return Ok(());
    }
    let device = Backend::Flex.device()?;
    let net = PsmNetConfig::new().with_variant(a.variant).init(&device)?;
    let (net, report) = import_pytorch(net, &a.input)?;
    save_safetensors(&net, &a.output)?;
    let (sha_in, sha_out) = (sha256_file(&a.input)?, sha256_file(&a.output)?);
    if a.json {
        println!(
            "{}",
            json!({"input": a.input, "output": a.output, "tensors": report.applied,
                   "ignored": report.ignored, "parameters": report.parameters,
                   "sha256_input": sha_in, "sha256_output": sha_out})
        );
    } else {
        println!(
            "{} -> {}: {} tensors, {} parameters ({} keys ignored)\nsha256 input  {sha_in}\nsha256 output {sha_out}",
            a.input.display(),
            a.output.display(),
            report.applied,
            report.parameters,
            report.ignored
        );
    }
    Ok(())
}

fn parse_size(s: &str) -> Result<(usize, usize)> {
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

fn train(a: TrainArgs) -> Result<()> {
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;
    let mut cfg = guided_stereo::train::TrainConfig::read(&a.config)?;
    if let Some(s) = a.steps {
        cfg.steps = s;
    }
    let out = a.out.clone().unwrap_or_else(|| cfg.default_out());
    let mut trainer = guided_stereo::train::Trainer::new(cfg, &out, a.resume)?;
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || {
            if stop.swap(true, Ordering::SeqCst) {
                eprintln!("second Ctrl-C: exiting without saving");
                std::process::exit(130);
            }
            eprintln!("Ctrl-C: finishing the step, saving a checkpoint, then exiting");
        })
        .context("installing the Ctrl-C handler")?;
    }
    let total = trainer.cfg.steps;
    let bar = if a.json {
        indicatif::ProgressBar::hidden()
    } else {
        let b = indicatif::ProgressBar::new(total).with_style(
            indicatif::ProgressStyle::with_template(
                "{bar:30} step {pos}/{len} {msg} [{elapsed} elapsed, ETA {eta}]",
            )
            .expect("template"),
        );
        b.set_position(trainer.step);
        b
    };
    let json = a.json;
    let b2 = bar.clone();
    trainer.run(&stop, move |log| {
        if json {
            println!("{}", serde_json::to_string(log).unwrap_or_default());
            return;
        }
        match log.kind.as_str() {
            "train" => {
                b2.set_position(log.step);
                b2.set_message(format!(
                    "loss {:.4} lr {:.1e} {:.1} s/step",
                    log.loss.unwrap_or(f64::NAN),
                    log.lr.unwrap_or(f64::NAN),
                    log.seconds.unwrap_or(f64::NAN)
                ));
            }
            _ => b2.println(format!(
                "step {}: val EPE unguided {} guided {}",
                log.step,
                log.val_unguided
                    .map(|m| format!("{:.3}", m.epe))
                    .unwrap_or("-".into()),
                log.val_guided
                    .map(|m| format!("{:.3}", m.epe))
                    .unwrap_or("-".into())
            )),
        }
    })?;
    bar.finish_and_clear();
    if !a.json {
        println!(
            "{} at step {}/{}; run folder {}",
            if trainer.step < total {
                "stopped"
            } else {
                "done"
            },
            trainer.step,
            total,
            out.display()
        );
    }
    Ok(())
}

/// The bundled Motorcycle pair and its ground truth, decoded from the embedded PNGs by the
/// same decoders as user files.
fn demo_pair() -> Result<(guided_stereo::RgbImage, guided_stereo::RgbImage, Disparity)> {
    let origin = |name: &str| PathBuf::from(format!("<embedded data/motorcycle/{name}>"));
    let l = decode_rgb(DEMO_LEFT.to_vec(), &origin("left.png"))?;
    let r = decode_rgb(DEMO_RIGHT.to_vec(), &origin("right.png"))?;
    let gt = Disparity::decode_kitti_png(DEMO_GT.to_vec(), &origin("disp_gt.png"))?;
    Ok((l, r, gt))
}

fn bench(a: BenchArgs) -> Result<()> {
    let device = a.device.device()?;
    if !a.no_forward {
        let net = PsmNetConfig::new()
            .with_variant(a.variant)
            .with_max_disp(a.max_disp)
            .init(&device)?;
        for s in &a.size {
            let (h, w) = parse_size(s)?;
            net.check_input_size(h, w)?;
            let r = bench_forward(&net, h, w, a.runs, &a.device.to_string());
            if a.json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!(
                    "{:?} {}x{} D={} on {} ({} threads): min {:.2} s, median {:.2} s, {:.1} GFLOP -> {:.1} GFLOP/s (min), peak RSS {} MiB, load {:?} -> {:?}",
                    r.variant,
                    h,
                    w,
                    a.max_disp,
                    r.backend,
                    r.threads,
                    r.min_s,
                    r.median_s,
                    r.gflop,
                    r.gflops_at_min,
                    r.peak_rss_mib.map(|m| format!("{m:.0}")).unwrap_or("?".into()),
                    r.load_before,
                    r.load_after
                );
                let st = r.stages_s;
                println!(
                    "  stages: features {:.2} s, cost volume {:.2} s, aggregation {:.2} s, regression {:.2} s",
                    st.features, st.cost_volume, st.aggregation, st.regression
                );
            }
        }
    }
    if a.conv_ops {
        for r in guided_stereo::bench::bench_conv_ops(a.runs) {
            if a.json {
                println!("{}", json!({"mode": "conv-op", "result": r}));
            } else {
                for (i, name) in ["forward", "dX", "dW"].into_iter().enumerate() {
                    println!(
                        "{:<30} {:<8} {:>6.2} GFLOP  burn {:.3}/{:.3} s ({:.1} GFLOP/s)  ours {:.3}/{:.3} s ({:.1} GFLOP/s)  speed-up {:.2}x (median)",
                        r.layer,
                        name,
                        r.gflop,
                        r.burn_s[i][0],
                        r.burn_s[i][1],
                        r.gflop / r.burn_s[i][1],
                        r.ours_s[i][0],
                        r.ours_s[i][1],
                        r.gflop / r.ours_s[i][1],
                        r.burn_s[i][1] / r.ours_s[i][1]
                    );
                }
            }
        }
    }
    if let Some(n) = a.gemm {
        let g = guided_stereo::bench::bench_gemm(n, a.runs.max(5), &device);
        if a.json {
            println!("{}", json!({"mode": "gemm", "result": g}));
        } else {
            println!(
                "fp32 GEMM {n}x{n} on {} ({} threads): min {:.3} s, median {:.3} s -> {:.1} GFLOP/s (min), {:.1} (median)",
                a.device, g.threads, g.min_s, g.median_s, g.gflops_at_min, g.gflops_at_median
            );
        }
    }
    if a.train {
        let (h, w) = parse_size(&a.size[0])?;
        let t = guided_stereo::bench::bench_train_step(h, w, a.max_disp, a.runs)?;
        if a.json {
            println!("{}", json!({"mode": "train-step", "result": t}));
        } else {
            println!(
                "train step {}x{} D={} ({} threads): min {:.2} s, median {:.2} s, peak RSS {} MiB",
                h,
                w,
                t.max_disp,
                t.threads,
                t.min_s,
                t.median_s,
                t.peak_rss_mib
                    .map(|m| format!("{m:.0}"))
                    .unwrap_or("?".into())
            );
        }
    }
    if a.expansion || a.guided.is_some() {
        let (l, r, gt) = demo_pair()?;
        let hints = SparseHints::sample_from_gt(&gt, 0.05, 0)?;
        if a.expansion {
            let cfg = GuidanceConfig::new().with_mode(GuidanceMode::Fs);
            let e = guided_stereo::bench::bench_expansion(&l, &hints, &cfg, a.runs.max(10))?;
            if a.json {
                println!("{}", json!({"mode": "expansion", "result": e}));
            } else {
                println!(
                    "expansion + 1/4 downsampling {}x{}, {} hints, {} threads: min {:.2} ms, median {:.2} ms (coverage {:.1} %)",
                    e.width, e.height, e.hints, e.threads, e.min_ms, e.median_ms, 100.0 * e.coverage
                );
            }
        }
        if let Some(mode) = a.guided {
            let model = StereoModel::kitti2015(&device)?;
            let cfg = GuidanceConfig::new().with_mode(mode);
            let g = guided_stereo::bench::bench_guided(&model, &l, &r, &hints, &cfg, a.runs)?;
            if a.json {
                println!("{}", json!({"mode": "guided-vs-unguided", "result": g}));
            } else {
                println!(
                    "guided ({}) vs unguided forward {}x{}, {} threads: ratio min {:.3}, median {:.3} (unguided {:?} s, guided {:?} s); guidance work alone min {:.1} ms = {:.2} % of the unguided forward",
                    g.mode, g.width, g.height, g.threads, g.ratio_min, g.ratio_median, g.unguided_s, g.guided_s,
                    1e3 * guided_stereo::bench::min(&g.guidance_s), 100.0 * g.work_ratio_min
                );
            }
        }
    }
    Ok(())
}
