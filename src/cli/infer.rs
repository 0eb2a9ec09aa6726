//! `guided-stereo infer`: disparity (and depth) for a pair, or for directories / globs of pairs.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use serde_json::json;

use super::args::{
    needs_camera, rectification_report, CameraArgs, HintArgs, ModelArgs, OutputArgs,
};
use crate::guidance::GuidanceMode;
use crate::inference::confidence::{check_min_confidence, confidence_filter, DEFAULT_MEASURE};
use crate::inference::lr_check::{check_threshold, left_right_check};
use crate::inference::{HintGuidance, TemporalPrior};
use crate::io::calib::Calibration;
use crate::io::legend::LegendScale;
use crate::io::pointcloud::{point_cloud, write_ply};
use crate::{read_pair, Confidence, Disparity, RgbImage};

#[derive(Args)]
pub(crate) struct InferArgs {
    /// Left image, a directory of left images, or a glob (quote it).
    #[arg(long)]
    pub(crate) left: String,
    /// Right image, directory or glob. Directories are matched by file name (a name on one
    /// side only is an error that names it); globs by sorted order.
    #[arg(long)]
    pub(crate) right: String,
    /// Process only slice I of N (0 <= I < N) of the sorted pairs: pair k belongs to slice
    /// k mod N. For a cluster's job arrays (Slurm `--array=0-(N-1)`, Kubernetes indexed jobs,
    /// GNU parallel); the slices of 0..N cover every pair once.
    #[arg(long, value_name = "I/N")]
    pub(crate) shard: Option<Shard>,
    /// Left-right check: also compute the right view's disparity (unguided: hints belong to
    /// the left view) and invalidate the pixels where |d_L(x) - d_R(x - d_L(x))| > T px
    /// (occlusions, flying pixels): 0 in the KITTI PNG, inf in the PFM (the Middlebury
    /// convention), no point in the PLY. Costs a second forward.
    #[arg(long, value_name = "T")]
    pub(crate) lr_check: Option<f32>,
    /// Invalidate the pixels whose confidence (see --confidence) is below C, in [0, 1], as
    /// the left-right check does: 0 in the KITTI PNG, inf in the PFM, no point in the PLY.
    #[arg(long, value_name = "C")]
    pub(crate) min_confidence: Option<f32>,
    /// The pairs are the frames of a video, in sorted order: each frame after the first
    /// takes the previous frame's confident disparities as a weak prior (steadier output
    /// where the images are ambiguous; module `inference::temporal`). Not with --shard.
    #[arg(long, conflicts_with = "shard")]
    pub(crate) sequence: bool,
    /// Each pair runs twice, the second time with the first pass's confident disparities as
    /// weak hints (the --sequence warm start on every pair alone): twice the time, more
    /// accurate without hints or with sparse ones (README "Sparse guidance").
    #[arg(long, conflicts_with = "sequence")]
    pub(crate) refine: bool,
    /// --sequence: log-odds of the previous-frame prior (weaker than a sensor's hints).
    #[arg(long, default_value_t = TemporalPrior::default().logit, requires = "sequence")]
    pub(crate) temporal_logit: f64,
    /// --sequence: grid step in px of the previous-frame hints.
    #[arg(long, default_value_t = TemporalPrior::default().stride, requires = "sequence")]
    pub(crate) temporal_stride: usize,
    /// --sequence: previous-frame pixels below this confidence give no hint.
    #[arg(long, default_value_t = TemporalPrior::default().min_confidence, requires = "sequence")]
    pub(crate) temporal_min_confidence: f32,
    /// --sequence: motion compensation, px: each previous-frame hint comes from where its
    /// patch was in the previous left image, searched this far (0: the pixel's own).
    #[arg(long, default_value_t = TemporalPrior::default().track_radius, requires = "sequence")]
    pub(crate) temporal_track_radius: usize,
    /// --sequence: output smoothing, the previous output's weight where this frame's
    /// disparity agrees with it within --temporal-gate px (0: off).
    #[arg(long, default_value_t = TemporalPrior::default().smoothing, requires = "sequence")]
    pub(crate) temporal_smoothing: f32,
    /// --sequence: largest disagreement (px) with the previous output that is smoothed.
    #[arg(long, default_value_t = TemporalPrior::default().gate, requires = "sequence")]
    pub(crate) temporal_gate: f32,
    /// --sequence: run the first frame twice, the second time with the first pass's
    /// confident disparities as its prior, as later frames get their predecessor's (one
    /// forward more per sequence; without it the change from the first to the second frame
    /// is the sequence's largest).
    #[arg(long, default_value_t = TemporalPrior::default().warm_start, action = clap::ArgAction::Set, requires = "sequence", value_name = "BOOL")]
    pub(crate) temporal_warm_start: bool,
    /// Skip a pair whose outputs all exist already (every output is written atomically, so
    /// an existing file is complete): a job that was stopped resumes where it was.
    #[arg(long)]
    pub(crate) skip_existing: bool,
    #[command(flatten)]
    pub(crate) output: OutputArgs,
    #[command(flatten)]
    pub(crate) camera: CameraArgs,
    #[command(flatten)]
    pub(crate) hints: HintArgs,
    /// Guidance mode used with --hints: none, gsm, expand, f or fs (default: what the weights
    /// recorded, with all its parameters; for weights that recorded none, such as the
    /// official ones, the bundled guided checkpoint's: the hint prior, mode none).
    #[arg(long = "guidance")]
    pub(crate) guidance_mode: Option<GuidanceMode>,
    #[command(flatten)]
    pub(crate) model: ModelArgs,
    /// Print one JSON object per pair on stdout.
    #[arg(long)]
    pub(crate) json: bool,
}

/// `--shard I/N`: slice `index` of `count`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Shard {
    pub(crate) index: usize,
    pub(crate) count: usize,
}

impl std::str::FromStr for Shard {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let bad = || format!("'{s}': expected I/N with 0 <= I < N, e.g. 0/4");
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count) = (
            i.trim().parse().map_err(|_| bad())?,
            n.trim().parse().map_err(|_| bad())?,
        );
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Self { index, count })
    }
}

impl Shard {
    /// The pairs of this slice: pair k belongs to slice k mod count.
    fn slice<T>(self, all: Vec<T>) -> Vec<T> {
        all.into_iter()
            .enumerate()
            .filter(|(k, _)| k % self.count == self.index)
            .map(|(_, p)| p)
            .collect()
    }
}

/// The left and right files of `--left` / `--right`, paired: directories by file name (an
/// unmatched name is an error that names it), otherwise by sorted order (equal counts).
pub(crate) fn pair_inputs(left: &str, right: &str) -> Result<Vec<(PathBuf, PathBuf)>> {
    let (lefts, rights) = (expand_inputs(left)?, expand_inputs(right)?);
    if Path::new(left).is_dir() && Path::new(right).is_dir() {
        let name = |p: &PathBuf| p.file_name().map(|n| n.to_os_string());
        let by_name: std::collections::BTreeMap<_, _> =
            rights.iter().map(|r| (name(r), r.clone())).collect();
        let left_names: std::collections::BTreeSet<_> = lefts.iter().map(name).collect();
        if let Some(r) = rights.iter().find(|r| !left_names.contains(&name(r))) {
            bail!("{}: no left image of this name in {left}", r.display());
        }
        return lefts
            .into_iter()
            .map(|l| match by_name.get(&name(&l)) {
                Some(r) => Ok((l, r.clone())),
                None => bail!("{}: no right image of this name in {right}", l.display()),
            })
            .collect();
    }
    if lefts.len() != rights.len() {
        bail!(
            "{} left images ({left}) but {} right images ({right})",
            lefts.len(),
            rights.len(),
        );
    }
    Ok(lefts.into_iter().zip(rights).collect())
}

/// Expands a file, a directory (its PNG files) or a glob into a sorted list of files.
pub(crate) fn expand_inputs(spec: &str) -> Result<Vec<PathBuf>> {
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
pub(crate) fn output_for(target: &Path, input: &Path, many: bool, ext: &str) -> Result<PathBuf> {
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
pub(crate) enum Output {
    /// `--out`: KITTI 16-bit PNG.
    Kitti,
    /// `--pfm`.
    Pfm,
    /// `--color`.
    Color,
    /// `--depth`, PNG or PFM by its extension.
    Depth { png: bool },
    /// `--ply`.
    Ply,
    /// `--confidence`, PNG or PFM by its extension.
    Confidence { png: bool },
}

impl Output {
    pub(crate) fn flag(self) -> &'static str {
        match self {
            Self::Kitti => "--out",
            Self::Pfm => "--pfm",
            Self::Color => "--color",
            Self::Depth { .. } => "--depth",
            Self::Ply => "--ply",
            Self::Confidence { .. } => "--confidence",
        }
    }
}

/// The files the outputs of `input` go to, or an error when two of them would be the same
/// file (they would overwrite each other): checked before the network runs.
pub(crate) fn plan_outputs(
    out: &OutputArgs,
    input: &Path,
    many: bool,
) -> Result<Vec<(Output, PathBuf)>> {
    let is_png = |t: Option<&Path>| {
        t.is_some_and(|t| t.extension().is_some_and(|e| e.eq_ignore_ascii_case("png")))
    };
    let png = is_png(out.depth.as_deref());
    // A directory of confidence maps holds PNG files (the PFM name needs a file target).
    let conf_png = many || is_png(out.confidence.as_deref());
    let planned: Vec<(Output, PathBuf)> = [
        (Output::Kitti, out.out.as_deref(), "png"),
        (Output::Pfm, out.pfm.as_deref(), "pfm"),
        (Output::Color, out.color.as_deref(), "png"),
        (
            Output::Depth { png },
            out.depth.as_deref(),
            if png { "png" } else { "pfm" },
        ),
        (Output::Ply, out.ply.as_deref(), "ply"),
        (
            Output::Confidence { png: conf_png },
            out.confidence.as_deref(),
            if conf_png { "png" } else { "pfm" },
        ),
    ]
    .into_iter()
    .filter_map(|(o, t, ext)| t.map(|t| (o, t, ext)))
    .map(|(o, t, ext)| {
        // A file named for another format would silently hold this one (`--out D.pfm` is a
        // KITTI PNG): refused. Depth and confidence take their format from the name.
        let fixed = matches!(o, Output::Kitti | Output::Pfm | Output::Color | Output::Ply);
        if let (false, true, Some(e)) = (many, fixed, t.extension().and_then(|e| e.to_str())) {
            if !e.eq_ignore_ascii_case(ext) {
                bail!(
                    "{}: {} writes a .{ext} file, not .{e} (name it .{ext}; PFM floats: --pfm, \
                     KITTI 16-bit PNG: --out)",
                    t.display(),
                    o.flag()
                );
            }
        }
        Ok((o, output_for(t, input, many, ext)?))
    })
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

/// Writes `disp` (and its confidence, which `--confidence` needs and the PLY carries when
/// given) to the files [`plan_outputs`] chose; returns their paths.
pub(crate) fn write_outputs(
    disp: &Disparity,
    confidence: Option<&Confidence>,
    left: &RgbImage,
    out: &OutputArgs,
    cam: Option<&Calibration>,
    planned: Vec<(Output, PathBuf)>,
) -> Result<Vec<PathBuf>> {
    for (o, p) in &planned {
        match *o {
            Output::Kitti => disp.write_kitti_png(p)?,
            Output::Pfm => disp.write_pfm(p)?,
            Output::Color => {
                // The legend in depth when the camera is known, else in pixels.
                let legend = out
                    .legend
                    .then(|| cam.map_or(LegendScale::Disparity, LegendScale::depth));
                disp.write_color(p, out.colormap, out.color_range, legend)?
            }
            Output::Ply => {
                let c = cam.with_context(|| needs_camera("--ply"))?;
                write_ply(p, &point_cloud(disp, confidence, left, c, out.max_depth)?)?;
            }
            Output::Depth { png } => {
                let c = cam.with_context(|| needs_camera("--depth"))?;
                let depth = disp.to_depth(c.focal as f32, c.baseline as f32, c.doffs as f32);
                if png {
                    write_depth_png(&depth, out.depth_scale, p)?;
                } else {
                    depth.write_pfm(p)?;
                }
            }
            Output::Confidence { .. } => confidence
                .context("the confidence was not computed")?
                .write(p)?,
        }
    }
    Ok(planned.into_iter().map(|(_, p)| p).collect())
}

/// A depth map as a 16-bit PNG of `z * scale`. A depth beyond 65535 / `scale` does not fit.
/// Decision: such pixels are written as 0, "no value" (as KITTI's maps mark missing depth),
/// and the count is reported on stderr, never a silently saturated 65535.
pub(crate) fn write_depth_png(depth: &Disparity, scale: f32, p: &Path) -> Result<()> {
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

pub(crate) fn infer(a: InferArgs) -> Result<()> {
    let all = pair_inputs(&a.left, &a.right)?;
    let many = all.len() > 1 || Path::new(&a.left).is_dir();
    let pairs = match a.shard {
        Some(s) => s.slice(all),
        None => all,
    };
    let want_confidence = check_flags(&a, many)?;
    let mut job = Job::new(&a, want_confidence)?;
    let bar = progress_bar(many && !a.json, pairs.len());
    let mut skipped = 0;
    for (l, r) in &pairs {
        bar.set_message(l.display().to_string());
        let planned = plan_outputs(&a.output, l, many)?;
        if a.skip_existing && planned.iter().all(|(_, p)| p.is_file()) {
            skipped += 1;
            // A frame not computed gives the next one no prior (it starts afresh).
            job.stream.forget();
            if a.json {
                let written: Vec<_> = planned.iter().map(|(_, p)| p).collect();
                println!(
                    "{}",
                    json!({"left": l, "right": r, "skipped": true, "written": written})
                );
            }
        } else {
            let frame = job.frame(l, r, planned)?;
            if a.json {
                println!("{}", frame.to_json(&job, l, r));
            } else if !many {
                println!("{}", frame.summary());
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    if many && !a.json {
        let shard = a
            .shard
            .map(|s| format!(" (slice {}/{})", s.index, s.count))
            .unwrap_or_default();
        println!(
            "{} pairs done{shard}, {skipped} skipped (outputs already there)",
            pairs.len() - skipped
        );
    }
    Ok(())
}

/// Checks the flags before anything is read: something to write, the thresholds, the
/// camera where an output needs it, one hint file for one pair. Returns whether the
/// confidence is needed (an output or the filter uses it; it comes from the same softmax
/// as the disparity, no second forward).
fn check_flags(a: &InferArgs, many: bool) -> Result<bool> {
    let out = &a.output;
    if out.none_given() {
        bail!("nothing to write: give --out, --pfm, --color, --depth, --ply or --confidence");
    }
    if let Some(t) = a.lr_check {
        check_threshold(t).with_context(|| format!("--lr-check {t}"))?;
    }
    if let Some(c) = a.min_confidence {
        check_min_confidence(c).with_context(|| format!("--min-confidence {c}"))?;
    }
    if a.hints.path.is_some() && many {
        bail!("--hints takes one hint file: use it with a single pair");
    }
    Ok(out.confidence.is_some() || out.ply.is_some() || a.min_confidence.is_some())
}

/// A hidden bar unless `shown`.
fn progress_bar(shown: bool, len: usize) -> indicatif::ProgressBar {
    if !shown {
        return indicatif::ProgressBar::hidden();
    }
    indicatif::ProgressBar::new(len as u64).with_style(
        indicatif::ProgressStyle::with_template(
            "{bar:30} {pos}/{len} pairs, {elapsed} elapsed, ETA {eta} {msg}",
        )
        .expect("template"),
    )
}

/// What stays the same from pair to pair: the model, the guidance, the camera, the user's
/// hints, the stream (the previous frame) and the rectification maps of the last size.
struct Job<'a> {
    a: &'a InferArgs,
    model: crate::StereoModel,
    guidance: crate::guidance::Guidance,
    camera: super::args::Camera<'a>,
    hints: Option<crate::guidance::SparseHints>,
    stream: crate::inference::Stream,
    rectifier: Option<crate::rectify::Rectifier>,
    want_confidence: bool,
}

impl<'a> Job<'a> {
    /// Reads the camera (checked before the network runs; its principal point defaults to
    /// each image's centre, so the calibration itself is made per pair) and the hints, loads
    /// the model and builds the guidance and the stream.
    fn new(a: &'a InferArgs, want_confidence: bool) -> Result<Self> {
        let camera = a.camera.camera()?;
        for (flag, wanted) in [
            ("--depth", a.output.depth.is_some()),
            ("--ply", a.output.ply.is_some()),
        ] {
            if wanted {
                camera.check_given(flag)?;
            }
        }
        let hints = a.hints.read(&camera, a.model.max_disp)?;
        let base = a.hints.config(GuidanceMode::None);
        let model = a.model.load()?;
        // The mode of --guidance, else what the weights recommend: the user's hints' and the
        // previous frame's guidance.
        let hinted = match a.guidance_mode {
            Some(m) => base.clone().with_mode(m),
            None => model.default_guidance(base.clone()),
        };
        let guidance = model.guidance(match &hints {
            Some(_) => hinted.clone(),
            None => base,
        })?;
        // --sequence: the previous frame's prior, with the guidance the weights recommend
        // and weak log-odds (the CLI takes user hints for single pairs only); --refine: the
        // same prior, every pair a first frame (`Job::frame` forgets the one before).
        let temporal = (a.sequence || a.refine).then_some(TemporalPrior {
            min_confidence: a.temporal_min_confidence,
            stride: a.temporal_stride,
            logit: a.temporal_logit,
            track_radius: a.temporal_track_radius,
            smoothing: a.temporal_smoothing,
            gate: a.temporal_gate,
            warm_start: a.temporal_warm_start || a.refine,
        });
        let stream = crate::inference::Stream::new(&model, temporal.map(|t| (t, &hinted)))?;
        Ok(Self {
            a,
            model,
            guidance,
            camera,
            hints,
            stream,
            rectifier: None,
            want_confidence,
        })
    }

    /// One pair: read, rectified where asked, checked for rows that do not line up, run
    /// through the stream, filtered, written to `planned`.
    fn frame(&mut self, l: &Path, r: &Path, planned: Vec<(Output, PathBuf)>) -> Result<Frame> {
        let a = self.a;
        let (li, ri) = read_pair(l, r)?;
        // The maps are made once per image size, not per pair.
        if self.rectifier.as_ref().map(|rc| rc.size) != Some((li.width, li.height)) {
            self.rectifier = self.camera.rectifier(li.width, li.height)?;
        }
        let (li, ri) = match &self.rectifier {
            Some(rc) => rc.rectify(&li, &ri)?,
            None => (li, ri),
        };
        let rectification = rectification_report(
            &a.camera,
            &li,
            &ri,
            a.model.max_disp,
            self.rectifier.as_ref(),
            l,
        );
        if let Some(t) = self.model.fit_memory(li.height, li.width)? {
            eprintln!(
                "{}: the whole image would not fit the available memory: running in strips of {} rows (--tile-rows)",
                l.display(),
                t.rows
            );
        }
        if let (Some(h), Some(path)) = (&self.hints, &a.hints.path) {
            // Named here: the hint file is the one of the wrong size, not the pair.
            h.check_size(li.width, li.height)
                .with_context(|| format!("{}", path.display()))?;
        }
        if a.refine {
            // Every pair alone: the warm start's two passes, no previous frame.
            self.stream.forget();
        }
        let t = Instant::now();
        let user = self.hints.as_ref().map(|h| HintGuidance {
            hints: h,
            guidance: &self.guidance,
        });
        let measure = self.want_confidence.then_some(DEFAULT_MEASURE);
        let frame = self
            .stream
            .next(&self.model, &li, &ri, user, measure, self.model.band)
            .with_context(|| format!("pair {} / {}", l.display(), r.display()))?;
        let estimate = frame.estimate;
        let (disp, filtered) = self.filters(
            &li,
            &ri,
            estimate.disparity,
            &estimate.confidence,
            &estimate.band,
        )?;
        let seconds = t.elapsed().as_secs_f64();
        if filtered.confidence.is_some() || filtered.lr.is_some() {
            // The filtered pixels give the next frame no hint.
            self.stream.remember(disp.clone());
        }
        let cal = self.camera.calibration(li.width, li.height)?;
        let written = write_outputs(
            &disp,
            estimate.confidence.as_ref(),
            &li,
            &a.output,
            cal.as_ref(),
            planned,
        )?;
        let mean_confidence = estimate
            .confidence
            .as_ref()
            .map(|c| c.data.iter().map(|&v| v as f64).sum::<f64>() / c.data.len() as f64);
        Ok(Frame {
            size: (disp.width, disp.height),
            seconds,
            written,
            filtered,
            mean_confidence,
            rectification,
            band: estimate.band,
            hints: estimate.hints,
            pinned_px: estimate.pinned_px,
            temporal_hints: frame.temporal_hints,
        })
    }

    /// `--min-confidence` and `--lr-check` on the frame's disparity: the kept disparity and
    /// the fraction each invalidated.
    fn filters(
        &self,
        li: &RgbImage,
        ri: &RgbImage,
        disp: Disparity,
        confidence: &Option<Confidence>,
        band: &crate::BandReport,
    ) -> Result<(Disparity, Filtered)> {
        let share = |dropped: usize, d: &Disparity| dropped as f64 / d.data.len() as f64;
        let (disp, conf_dropped) = match (self.a.min_confidence, confidence) {
            (Some(min), Some(c)) => {
                let (kept, dropped) = confidence_filter(&disp, c, min)?;
                let f = share(dropped, &disp);
                (kept, Some(f))
            }
            _ => (disp, None),
        };
        let (disp, lr_dropped) = match self.a.lr_check {
            Some(threshold) => {
                // The right view searches the left view's band.
                let same = crate::BandChoice::Range {
                    min: band.band.start() as f32,
                    max: (band.band.end() - 1) as f32,
                };
                let right = self.model.predict_right_band(li, ri, same)?;
                let (kept, dropped) = left_right_check(&disp, &right, threshold)?;
                let f = share(dropped, &disp);
                (kept, Some(f))
            }
            None => (disp, None),
        };
        Ok((
            disp,
            Filtered {
                confidence: conf_dropped,
                lr: lr_dropped,
            },
        ))
    }
}

/// Fractions of the pixels the filters invalidated, where they ran.
struct Filtered {
    confidence: Option<f64>,
    lr: Option<f64>,
}

/// What one pair gave, for the report.
struct Frame {
    size: (usize, usize),
    seconds: f64,
    written: Vec<PathBuf>,
    filtered: Filtered,
    mean_confidence: Option<f64>,
    rectification: serde_json::Value,
    band: crate::BandReport,
    hints: Option<crate::guidance::HintReport>,
    pinned_px: usize,
    temporal_hints: Option<usize>,
}

impl Frame {
    /// The `--json` line of the pair.
    fn to_json(&self, job: &Job<'_>, l: &Path, r: &Path) -> serde_json::Value {
        let model = &job.model;
        json!({"left": l, "right": r, "width": self.size.0, "height": self.size.1,
               "seconds": self.seconds, "written": self.written,
               "guidance": job.guidance.config.mode.name(),
               "precision": crate::Precision::current().name(),
               "conv3d": crate::Conv3dAlgorithm::in_effect().name(),
               "isa": crate::Isa::current().name(),
               "hints": job.hints.as_ref().map(|h| h.count()),
               "hints_kept": self.hints.map(|c| c.kept),
               "hint_noise_px": self.hints.and_then(|c| c.noise_px),
               "hint_wide_reach_px": self.hints.and_then(|c| c.wide_reach_px),
               "hints_tilted": self.hints.and_then(|c| c.tilted),
               "hint_prior_temp": self.hints.and_then(|c| c.prior_temp),
               "hint_slope_radius_px": self.hints.and_then(|c| c.slope_radius_px),
               "guided_area": job.guidance.config.guided_area.map(|a| a.to_string()),
               "tile_rows": model.tiling.map(|t| t.rows), "lr_invalidated": self.filtered.lr,
               "confidence_invalidated": self.filtered.confidence,
               "mean_confidence": self.mean_confidence,
               "tile_overlap": model.tiling.map(|t| t.overlap),
               "rectification": self.rectification,
               "band": self.band.to_json(),
               "median": model.median.map(|m| m.to_string()),
               "pin": model.pin, "pinned_px": self.pinned_px,
               "temporal_hints": self.temporal_hints,
               "peak_rss_mib": crate::inference::memory::peak_rss_mib()})
    }

    /// The one-line summary of a single pair.
    fn summary(&self) -> String {
        let lr = self
            .filtered
            .lr
            .map(|f| format!(" (left-right check: {:.1} % invalidated)", 100.0 * f))
            .unwrap_or_default()
            + &self
                .filtered
                .confidence
                .map(|f| format!(" (confidence filter: {:.1} % invalidated)", 100.0 * f))
                .unwrap_or_default();
        let written: Vec<String> = self
            .written
            .iter()
            .map(|p| p.display().to_string())
            .collect();
        format!(
            "{}x{} in {:.2} s{lr} -> {}",
            self.size.0,
            self.size.1,
            self.seconds,
            written.join(", ")
        )
    }
}
