//! `guided-stereo eval`: scores predictions against ground truth, one row per guidance mode
//! beside the simple alternatives (the unguided network, pasting the expanded hints,
//! completing the hints alone); density sweeps; hints restricted to a sensor's region.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use serde_json::json;

use super::args::{metrics_line, rectification_report, CameraArgs, HintArgs, ModelArgs};
use crate::eval::{evaluate_modes, table, EvalMode, ModeRecord};
use crate::guidance::patterns::{valid_range, HintNoise, HintPattern, HintRegion};
use crate::guidance::{GuidanceConfig, GuidanceMode, SparseHints};
use crate::io::plot::{line_plot, Series};
use crate::{read_pair, Disparity, StereoModel};

#[derive(Args)]
pub(crate) struct EvalArgs {
    /// Left image.
    #[arg(long)]
    pub(crate) left: PathBuf,
    /// Right image.
    #[arg(long)]
    pub(crate) right: PathBuf,
    /// Ground truth: KITTI 16-bit PNG (d * 256, 0 invalid) or PFM (0/inf invalid).
    #[arg(long)]
    pub(crate) gt: PathBuf,
    #[command(flatten)]
    pub(crate) hints: HintArgs,
    #[command(flatten)]
    pub(crate) camera: CameraArgs,
    /// Sample hints from the ground truth at this density (fraction of valid pixels).
    #[arg(long, conflicts_with = "hints")]
    pub(crate) hint_density: Option<f64>,
    /// Seed of the hint sampling (nested across densities).
    #[arg(long, default_value_t = 0)]
    pub(crate) seed: u64,
    /// Modes to compare, comma-separated: none, paste (expanded hints over the unguided
    /// output), complete (the hints completed alone, no stereo: IP-Basic), guided (what the
    /// weights recorded, e.g. `--weights guided`; weights that recorded none, the guided
    /// checkpoint's: the hint prior), gsm, expand, f, fs (default: none without hints; with
    /// hints all of them).
    #[arg(long, value_delimiter = ',')]
    pub(crate) modes: Vec<EvalMode>,
    /// How hints are sampled from the ground truth (with --hint-density / --densities):
    /// uniform, lidar:BEAMS (scan lines, parallax outliers at depth edges) or grid:WxH.
    #[arg(long, default_value = "uniform")]
    pub(crate) hint_pattern: HintPattern,
    /// Gaussian noise (px) added to every hint (seeded by --seed).
    #[arg(long, default_value_t = 0.0)]
    pub(crate) hint_noise: f64,
    /// Fraction of hints replaced by a uniform value over the ground truth's range.
    #[arg(long, default_value_t = 0.0)]
    pub(crate) hint_outliers: f64,
    /// Keep only the hints inside this part of the image, as a sensor that covers part of
    /// it: rows:FROM:TO (a forward LiDAR's band, e.g. rows:0.4:1 for the lower 60 %),
    /// cols:FROM:TO or box:X0:Y0:X1:Y1, fractions of the image, or holes:COUNT:RADIUS[:SEED]
    /// for dropouts of whole areas (the image but COUNT random discs of RADIUS times the
    /// height, e.g. holes:12:0.08). Sampled hints keep their density inside it; every row is
    /// then also scored inside and outside it.
    #[arg(long)]
    pub(crate) hint_region: Option<HintRegion>,
    /// Score every row also inside and outside this part of the image (same syntax as
    /// --hint-region, which it defaults to) without restricting the hints: full coverage
    /// scored on the rows a partial run covers.
    #[arg(long)]
    pub(crate) score_region: Option<HintRegion>,
    /// Density sweep: sample hints at each density and compare the modes (writes --plot).
    #[arg(long, value_delimiter = ',', conflicts_with_all = ["hints", "hint_density"])]
    pub(crate) densities: Vec<f64>,
    /// PNG plot of EPE against density per mode (with --densities).
    #[arg(long, default_value = "eval_sweep.png")]
    pub(crate) plot: PathBuf,
    /// PNG plot of the sparsification curves: EPE of the most confident pixels against the
    /// fraction kept, per network row, with each row's oracle (pixels removed by their true
    /// error). The curves are in the --json output with or without it.
    #[arg(long, value_name = "PNG", conflicts_with = "densities")]
    pub(crate) sparsification: Option<PathBuf>,
    #[command(flatten)]
    pub(crate) model: ModelArgs,
    /// Print one JSON object on stdout.
    #[arg(long)]
    pub(crate) json: bool,
}

impl EvalArgs {
    /// The region every row is also scored inside and outside: `--score-region`, else
    /// `--hint-region`.
    fn score_region(&self) -> Option<HintRegion> {
        self.score_region.or(self.hint_region)
    }

    /// The noise `--hint-noise` and `--hint-outliers` put on the hints.
    fn noise(&self) -> HintNoise {
        HintNoise {
            sigma: self.hint_noise,
            outliers: self.hint_outliers,
        }
    }
}

pub(crate) fn eval(a: EvalArgs) -> Result<()> {
    if a.camera.rectify {
        bail!(
            "eval scores against ground truth in the pair's own frame: rectify the pair (and \
             its ground truth) first, with `guided-stereo rectify`"
        );
    }
    let (l, r, gt, file_hints) = read_inputs(&a)?;
    let region = a.hint_region;
    let guided = file_hints.is_some() || a.hint_density.is_some() || !a.densities.is_empty();
    let noise = a.noise();
    noise.validate()?;
    // Parameters are checked before the network runs.
    let base = a.hints.config(GuidanceMode::None);
    base.validate()?;
    let unguided_only = |m: &EvalMode| *m == EvalMode::Net(GuidanceMode::None);
    if !guided && !a.modes.iter().all(unguided_only) {
        bail!("guidance modes need hints: give --hints, --hint-density or --densities");
    }
    if region.is_some() && !guided {
        bail!("--hint-region restricts hints: give --hints, --hint-density or --densities");
    }
    let mut model = a.model.load()?;
    if let Some(t) = model.fit_memory(l.height, l.width)? {
        eprintln!(
            "the whole image would not fit the available memory: running in strips of {} rows (--tile-rows)",
            t.rows
        );
    }
    let modes = if a.modes.is_empty() {
        EvalMode::defaults(guided)
    } else {
        a.modes.clone()
    };
    let pair = (&l, &r, &gt);
    let rectification = rectification_report(&a.camera, &l, &r, a.model.max_disp, None, &a.left);

    let hints_at = |p: f64| -> Result<SparseHints> {
        let mut clean = a.hint_pattern.sample(&gt, p, a.seed)?;
        if let Some(r) = region {
            clean = r.apply(&clean);
        }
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
    let records = evaluate_modes(
        &model,
        pair,
        &hints,
        &modes,
        &base,
        density,
        None,
        a.score_region().as_ref(),
    )?;
    if let Some(plot) = &a.sparsification {
        sparsification_plot(plot, &a.left, &records)?;
    }
    print_records(&a, &records, &hints, density, guided, rectification)
}

/// The pair, its ground truth (of the pair's size) and the hint file (restricted to
/// `--hint-region`, of the pair's size), with the densities checked.
fn read_inputs(
    a: &EvalArgs,
) -> Result<(
    crate::RgbImage,
    crate::RgbImage,
    Disparity,
    Option<SparseHints>,
)> {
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
    let file_hints = a.hints.read(&a.camera.camera()?, a.model.max_disp)?;
    let file_hints = file_hints.map(|h| match a.hint_region {
        Some(r) => r.apply(&h),
        None => h,
    });
    if let Some(h) = &file_hints {
        h.check_size(l.width, l.height)
            .with_context(|| format!("{}", a.hints.path.as_ref().unwrap().display()))?;
    }
    Ok((l, r, gt, file_hints))
}

/// The records of one density: `--json` (the plain metrics object without hints), or the
/// metrics line / mode table, then the sparsification table.
fn print_records(
    a: &EvalArgs,
    records: &[ModeRecord],
    hints: &SparseHints,
    density: Option<f64>,
    guided: bool,
    rectification: serde_json::Value,
) -> Result<()> {
    let (noise, region) = (a.noise(), a.hint_region);
    if a.json {
        if !guided {
            // The plain form: one metrics object (epe, bad1 .. bad5, d1, valid_px), its
            // time and its confidence's sparsification curve.
            let mut v = serde_json::to_value(records[0].all)?;
            v["seconds"] = json!(records[0].seconds);
            v["precision"] = json!(crate::Precision::current().name());
            v["conv3d"] = json!(crate::Conv3dAlgorithm::in_effect().name());
            v["isa"] = json!(crate::Isa::current().name());
            v["sparsification"] = json!(records[0].sparsification);
            v["rectification"] = rectification;
            println!("{v}");
        } else {
            println!(
                "{}",
                json!({"left": a.left, "gt": a.gt, "hints": hints.count(), "density": density,
                       "precision": crate::Precision::current().name(),
                       "conv3d": crate::Conv3dAlgorithm::in_effect().name(),
                       "isa": crate::Isa::current().name(),
                       "pattern": a.hint_pattern.to_string(), "noise": noise,
                       "region": region.map(|r| r.to_string()),
                       "score_region": a.score_region().map(|r| r.to_string()),
                       "seed": a.seed, "records": records, "rectification": rectification})
            );
        }
    } else if !guided {
        println!(
            "{}  [{:.2} s]",
            metrics_line(&records[0].all),
            records[0].seconds
        );
    } else {
        print!("{}", table(records));
    }
    if !a.json {
        print!("{}", sparsification_table(records));
        if let Some(plot) = &a.sparsification {
            println!("plot: {}", plot.display());
        }
    }
    Ok(())
}

/// The sparsification figures of each network row as a Markdown table.
fn sparsification_table(records: &[ModeRecord]) -> String {
    let mut s = String::from(
        "\nconfidence | EPE of the most confident half / EPE of all | AUC | oracle AUC\n",
    );
    for r in records {
        if let Some(sp) = &r.sparsification {
            s.push_str(&format!(
                "{} | {:.3} | {:.3} | {:.3}\n",
                r.mode.name(),
                sp.half_ratio,
                sp.auc,
                sp.oracle_auc
            ));
        }
    }
    s
}

/// `eval --sparsification`: each network row's curve and its oracle, EPE against the
/// percentage of pixels kept.
fn sparsification_plot(
    path: &std::path::Path,
    left: &std::path::Path,
    records: &[ModeRecord],
) -> Result<()> {
    let mut series = Vec::new();
    for r in records {
        if let Some(sp) = &r.sparsification {
            let pts = |y: &[f64]| {
                sp.kept
                    .iter()
                    .map(|k| 100.0 * k)
                    .zip(y.iter().copied())
                    .collect()
            };
            series.push(Series {
                name: r.mode.name().into(),
                points: pts(&sp.epe),
            });
            series.push(Series {
                name: format!("{} oracle", r.mode.name()),
                points: pts(&sp.oracle),
            });
        }
    }
    line_plot(
        path,
        &format!(
            "Sparsification ({})",
            left.file_name().unwrap_or_default().to_string_lossy()
        ),
        "pixels kept, most confident first (%)",
        "EPE of the kept pixels (px)",
        &series,
        (800, 500),
    )?;
    Ok(())
}

pub(crate) fn sweep(
    a: &EvalArgs,
    model: &StereoModel,
    pair: (&crate::RgbImage, &crate::RgbImage, &Disparity),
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
        let disp = model.predict_confident(pair.0, pair.1, None)?;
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
            a.score_region().as_ref(),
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
                .filter(|r| r.mode == *m)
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
                   "precision": crate::Precision::current().name(),
                       "conv3d": crate::Conv3dAlgorithm::in_effect().name(),
                   "isa": crate::Isa::current().name(),
                   "pattern": a.hint_pattern.to_string(),
                   "noise": a.noise(),
                   "region": a.hint_region.map(|r| r.to_string()),
                   "score_region": a.score_region().map(|r| r.to_string()),
                   "records": records})
        );
    } else {
        print!("{}", table(&records));
        println!("plot: {}", a.plot.display());
    }
    Ok(())
}
