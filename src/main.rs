//! `guided-stereo`: the command-line tool, a thin layer over the library.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use serde_json::json;

use guided_stereo::bench::{bench_forward, forward_flop};
use guided_stereo::weights::{import_pytorch, save_safetensors};
use guided_stereo::{
    evaluate, read_pair, Backend, Disparity, Metrics, PsmNetConfig, StereoModel, Variant,
    WeightsSource,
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
    /// Times the evaluation forward pass (time, GFLOP/s, peak memory).
    Bench(BenchArgs),
}

/// Options that choose the network and its weights.
#[derive(Args, Clone)]
struct ModelArgs {
    /// Weights: burn `.safetensors` or an official PyTorch checkpoint (`.tar`/`.pth`/`.pt`).
    /// Default: the bundled official KITTI 2015 weights.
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
        let source = match &self.weights {
            Some(p) => WeightsSource::File(p),
            None if self.variant == Variant::Basic => {
                bail!("the bundled weights are for the stacked variant; pass --weights for basic")
            }
            None => WeightsSource::Kitti2015,
        };
        Ok(StereoModel::load(&self.config(), source, &device)?)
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
    /// Focal length in pixels (for --depth).
    #[arg(long)]
    focal: Option<f32>,
    /// Stereo baseline (for --depth); the depth comes out in this unit.
    #[arg(long)]
    baseline: Option<f32>,
    /// Disparity offset of the principal points (Middlebury `doffs`), for --depth.
    #[arg(long, default_value_t = 0.0)]
    doffs: f32,
    /// Depth PNG value per unit of depth (1000 = millimetres when the baseline is in metres).
    #[arg(long, default_value_t = 1000.0)]
    depth_scale: f32,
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
    model: ModelArgs,
    /// Print one JSON object per pair on stdout.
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
    model: ModelArgs,
    /// Print one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct ConvertArgs {
    /// Official PyTorch checkpoint (legacy pickle or zip format).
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
    /// Print one JSON object per size on stdout.
    #[arg(long)]
    json: bool,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Infer(a) => infer(a),
        Command::Demo(a) => demo(a),
        Command::Eval(a) => eval(a),
        Command::Convert(a) => convert(a),
        Command::Bench(a) => bench(a),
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

fn write_outputs(
    disp: &Disparity,
    out: &OutputArgs,
    input: &Path,
    many: bool,
) -> Result<Vec<PathBuf>> {
    let mut written = Vec::new();
    if let Some(t) = &out.out {
        let p = output_for(t, input, many, "png")?;
        disp.write_kitti_png(&p)?;
        written.push(p);
    }
    if let Some(t) = &out.pfm {
        let p = output_for(t, input, many, "pfm")?;
        disp.write_pfm(&p)?;
        written.push(p);
    }
    if let Some(t) = &out.color {
        let p = output_for(t, input, many, "png")?;
        disp.write_color(&p, None)?;
        written.push(p);
    }
    if let (Some(t), Some(f), Some(b)) = (&out.depth, out.focal, out.baseline) {
        let is_png = t.extension().is_some_and(|e| e.eq_ignore_ascii_case("png"));
        let p = output_for(t, input, many, if is_png { "png" } else { "pfm" })?;
        let depth = disp.to_depth(f, b, out.doffs);
        if is_png {
            let scaled = Disparity::new(
                depth.width,
                depth.height,
                depth
                    .data
                    .iter()
                    .map(|z| z * out.depth_scale / 256.0)
                    .collect(),
            )?;
            // write_kitti_png multiplies by 256: the stored value is z * depth_scale.
            scaled.write_kitti_png(&p)?;
        } else {
            depth.write_pfm(&p)?;
        }
        written.push(p);
    }
    Ok(written)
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
    let model = a.model.load()?;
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
        let (li, ri) = read_pair(l, r)?;
        let t = Instant::now();
        let disp = model
            .predict(&li, &ri)
            .with_context(|| format!("pair {} / {}", l.display(), r.display()))?;
        let secs = t.elapsed().as_secs_f64();
        let written = write_outputs(&disp, out, l, many)?;
        if a.json {
            println!(
                "{}",
                json!({"left": l, "right": r, "width": disp.width, "height": disp.height,
                       "seconds": secs, "written": written})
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
        "EPE {:.4} px  bad-1 {:.2} %  bad-2 {:.2} %  bad-3 {:.2} %  D1 {:.2} %  ({} valid px)",
        m.epe,
        100.0 * m.bad1,
        100.0 * m.bad2,
        100.0 * m.bad3,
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
    let model = a.model.load()?;
    let t = Instant::now();
    let disp = model.predict(&l, &r)?;
    let secs = t.elapsed().as_secs_f64();
    let m = evaluate(&disp, &gt, None)?;
    if a.json {
        let mut v = serde_json::to_value(m)?;
        v["seconds"] = json!(secs);
        println!("{v}");
    } else {
        println!("{}  [{secs:.2} s]", metrics_line(&m));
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
    let dir = tempfile_dir()?;
    let (lp, rp, gp) = (
        dir.join("left.png"),
        dir.join("right.png"),
        dir.join("disp_gt.png"),
    );
    std::fs::write(&lp, DEMO_LEFT)?;
    std::fs::write(&rp, DEMO_RIGHT)?;
    std::fs::write(&gp, DEMO_GT)?;
    let (l, r) = read_pair(&lp, &rp)?;
    let gt = Disparity::read(&gp)?;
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
    let _ = std::fs::remove_dir_all(&dir);
    if a.json {
        let mut v = serde_json::to_value(m)?;
        v["seconds"] = json!(secs);
        v["load_seconds"] = json!(load_s);
        v["color"] = json!(color);
        v["disparity"] = json!(png);
        v["device"] = json!(a.device.to_string());
        println!("{v}");
    } else {
        println!(
            "Middlebury Motorcycle ({}x{}), official PSMNet KITTI 2015 weights on {}",
            l.width, l.height, a.device
        );
        println!("{}", metrics_line(&m));
        println!("inference {secs:.2} s (weights loaded in {load_s:.2} s)");
        println!("wrote {} and {}", color.display(), png.display());
    }
    Ok(())
}

fn tempfile_dir() -> Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!("guided-stereo-demo-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("{}", dir.display()))?;
    Ok(dir)
}

fn sha256_file(path: &Path) -> Result<String> {
    use sha2::Digest;
    let bytes = std::fs::read(path).with_context(|| format!("{}", path.display()))?;
    Ok(format!("{:x}", sha2::Sha256::digest(&bytes)))
}

fn convert(a: ConvertArgs) -> Result<()> {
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

fn bench(a: BenchArgs) -> Result<()> {
    let device = a.device.device()?;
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
                forward_flop(a.variant, h, w, a.max_disp, net.spp_pools) / 1e9,
                r.gflops_at_min,
                r.peak_rss_mib.map(|m| format!("{m:.0}")).unwrap_or("?".into()),
                r.load_before,
                r.load_after
            );
        }
    }
    Ok(())
}
