//! `guided-stereo demo`: the bundled Motorcycle pair through the bundled weights, unguided,
//! then the guided checkpoint beside pasting the expanded hints.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use serde_json::json;

use super::args::{metrics_line, PrecisionArgs};
use crate::eval::modes::SPARSIFICATION_STEPS;
use crate::eval::sparsification;
use crate::guidance::{GuidanceConfig, SparseHints};
use crate::io::calib::Calibration;
use crate::io::colormap::{ColorRange, Colormap};
use crate::io::image::decode_rgb;
use crate::io::legend::LegendScale;
use crate::io::pointcloud::{point_cloud, write_ply};
use crate::{evaluate, Backend, Disparity, PsmNetConfig, StereoModel, WeightsSource};

#[derive(Args)]
pub(crate) struct DemoArgs {
    /// Folder for the outputs (colour map, KITTI PNG).
    #[arg(long, default_value = "demo-output")]
    pub(crate) out_dir: PathBuf,
    /// Compute backend.
    #[arg(long, default_value = "flex")]
    pub(crate) device: Backend,
    /// Skip the second half (the bundled guided checkpoint with 5 % hints).
    #[arg(long)]
    pub(crate) no_guided: bool,
    #[command(flatten)]
    pub(crate) precision: PrecisionArgs,
    /// Print one JSON object on stdout.
    #[arg(long)]
    pub(crate) json: bool,
}

/// The bundled demo pair (Middlebury 2014 Motorcycle, quarter size; see data/PROVENANCE.md).
pub(crate) const DEMO_LEFT: &[u8] = include_bytes!("../../data/motorcycle/left.png");
pub(crate) const DEMO_RIGHT: &[u8] = include_bytes!("../../data/motorcycle/right.png");
pub(crate) const DEMO_GT: &[u8] = include_bytes!("../../data/motorcycle/disp_gt.png");
pub(crate) const DEMO_CALIB: &str = include_str!("../../data/motorcycle/calib.json");

pub(crate) fn demo(a: DemoArgs) -> Result<()> {
    std::fs::create_dir_all(&a.out_dir)
        .with_context(|| format!("{}: cannot create directory", a.out_dir.display()))?;
    // The embedded files go through the same readers as user files.
    let (l, r, gt) = demo_pair()?;
    let t = Instant::now();
    let precision = a.precision.apply()?;
    let model = StereoModel::kitti2015(&a.device.device()?)?;
    let load_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let pred = model.predict_confident(&l, &r, None)?;
    let secs = t.elapsed().as_secs_f64();
    let (disp, conf) = (&pred.disparity, &pred.confidence);
    let m = evaluate(disp, &gt, None)?;
    // The confidence, and what it is worth here: the EPE of the most confident half.
    let conf_png = a.out_dir.join("motorcycle_confidence.png");
    conf.write(&conf_png)?;
    let sp = sparsification(disp, conf, &gt, SPARSIFICATION_STEPS)?;
    let color = a.out_dir.join("motorcycle_disparity_color.png");
    let png = a.out_dir.join("motorcycle_disparity.png");
    // One colour scale for every picture, the ground truth's: they compare at a glance.
    let range = ColorRange::of(&gt.data, Colormap::Turbo);
    // The pair's own calibration (embedded, read like a user's file): the pictures' colour
    // bar in metres, the point cloud.
    let cal =
        Calibration::parse(DEMO_CALIB).map_err(|e| anyhow::anyhow!("embedded calib.json: {e}"))?;
    let legend = LegendScale::depth(&cal);
    disp.write_color(&color, Colormap::Turbo, range, Some(legend))?;
    disp.write_kitti_png(&png)?;
    // The same disparity in float (the 16-bit PNG rounds to 1/256 px).
    let pfm = a.out_dir.join("motorcycle_disparity.pfm");
    disp.write_pfm(&pfm)?;
    let ply = a.out_dir.join("motorcycle_points.ply");
    let points = point_cloud(disp, Some(conf), &l, &cal, None)?;
    write_ply(&ply, &points)?;
    if !a.json {
        println!(
            "Middlebury Motorcycle ({}x{}), official PSMNet KITTI 2015 weights on {}",
            l.width, l.height, a.device
        );
        println!("{}", metrics_line(&m));
        println!("inference {secs:.2} s (weights loaded in {load_s:.2} s)");
        println!(
            "wrote {}, {} and {}",
            color.display(),
            png.display(),
            pfm.display()
        );
        println!(
            "wrote {} (confidence: the most confident half of the pixels has {:.2}x the EPE of all)",
            conf_png.display(),
            sp.half_ratio
        );
        println!(
            "wrote {} ({} points with their confidence, millimetres, the pair's calib.json)",
            ply.display(),
            points.len()
        );
    }
    let mut v = serde_json::to_value(m)?;
    v["seconds"] = json!(secs);
    v["load_seconds"] = json!(load_s);
    v["color"] = json!(color);
    v["disparity"] = json!(png);
    v["disparity_pfm"] = json!(pfm);
    v["point_cloud"] = json!({"path": ply, "points": points.len(), "unit": cal.unit});
    v["confidence"] = json!({"path": conf_png, "half_ratio": sp.half_ratio, "auc": sp.auc,
                             "oracle_auc": sp.oracle_auc});
    v["device"] = json!(a.device.to_string());
    v["precision"] = json!(precision.name());
    v["conv3d"] = json!(crate::Conv3dAlgorithm::in_effect().name());
    v["isa"] = json!(crate::Isa::current().name());
    if !a.no_guided {
        v["guided"] = guided_half(&a, &model.device, (&l, &r, &gt), (range, legend))?;
    }
    if a.json {
        println!("{v}");
    }
    Ok(())
}

/// The demo's second half: the guided model with a few accurate depth points, beside the same
/// network unguided and beside pasting the expanded hints over that (the simplest thing a
/// user could do instead), each written in the first half's colours; its `--json` object.
fn guided_half(
    a: &DemoArgs,
    device: &burn::prelude::Device,
    (l, r, gt): (&crate::RgbImage, &crate::RgbImage, &Disparity),
    (range, legend): (Option<ColorRange>, LegendScale),
) -> Result<serde_json::Value> {
    // The product's point: the guided model with a few accurate depth points, beside the
    // same network unguided and beside pasting the expanded hints over that (the simplest
    // thing a user could do instead). Hints: 5 % of the ground-truth pixels (seed 0).
    let hints = SparseHints::sample_from_gt(gt, 0.05, 0)?;
    let guided = StereoModel::load(&PsmNetConfig::new(), WeightsSource::Guided, device)?;
    let guidance = guided.guidance(guided.default_guidance(GuidanceConfig::new()))?;
    let cfg = &guidance.config;
    let t = Instant::now();
    let gd = guided.predict_guided(l, r, &hints, &guidance)?;
    let gsecs = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let unguided = guided.predict(l, r)?;
    let usecs = t.elapsed().as_secs_f64();
    let fields = crate::guidance::cross_expand(&l.to_rgb8(), &hints, cfg.tau as f32, cfg.length)?;
    let pasted = crate::eval::paste(&unguided, &fields)?;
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
        let m = evaluate(d, gt, None)?;
        let color = a.out_dir.join(format!("motorcycle_{name}_color.png"));
        let png = a.out_dir.join(format!("motorcycle_{name}.png"));
        d.write_color(&color, Colormap::Turbo, range, Some(legend))?;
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
    g["guidance"] = serde_json::to_value(cfg)?;
    Ok(g)
}

/// The bundled Motorcycle pair and its ground truth, decoded from the embedded PNGs by the
/// same decoders as user files.
pub(crate) fn demo_pair() -> Result<(crate::RgbImage, crate::RgbImage, Disparity)> {
    let origin = |name: &str| PathBuf::from(format!("<embedded data/motorcycle/{name}>"));
    let l = decode_rgb(DEMO_LEFT.to_vec(), &origin("left.png"))?;
    let r = decode_rgb(DEMO_RIGHT.to_vec(), &origin("right.png"))?;
    let gt = Disparity::decode_kitti_png(DEMO_GT.to_vec(), &origin("disp_gt.png"))?;
    Ok((l, r, gt))
}
