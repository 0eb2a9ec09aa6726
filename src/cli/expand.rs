//! `guided-stereo expand`: sparsity expansion of hints over the left image.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use serde_json::json;

use super::args::{CameraArgs, HintArgs};
use crate::guidance::{full_fields, GuidanceMode};
use crate::io::colormap::Colormap;
use crate::{read_rgb, Disparity};

#[derive(Args)]
pub(crate) struct ExpandArgs {
    /// Left image (colour regions are grown on it).
    #[arg(long)]
    pub(crate) left: PathBuf,
    #[command(flatten)]
    pub(crate) hints: HintArgs,
    #[command(flatten)]
    pub(crate) camera: CameraArgs,
    /// Expanded disparity as KITTI 16-bit PNG (0 outside every region).
    #[arg(long)]
    pub(crate) out: PathBuf,
    /// Colour-mapped picture of the expanded map.
    #[arg(long)]
    pub(crate) color: Option<PathBuf>,
    /// Print one JSON object on stdout.
    #[arg(long)]
    pub(crate) json: bool,
}

pub(crate) fn expand(a: ExpandArgs) -> Result<()> {
    let left = read_rgb(&a.left)?;
    let hints = a
        .hints
        .read(&a.camera.camera()?, usize::MAX)?
        .context("--hints is required")?;
    hints
        .check_size(left.width, left.height)
        .with_context(|| format!("{}", a.hints.path.as_ref().unwrap().display()))?;
    let cfg = a.hints.config(GuidanceMode::Fs);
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
        map.write_color(c, Colormap::Turbo, None, None)?;
    }
    let coverage = fields.region_px() as f64 / fields.disp.len() as f64;
    if a.json {
        println!(
            "{}",
            json!({"hints": hints.count(), "region_px": fields.region_px(), "coverage": coverage,
                   "tau": a.hints.guidance.tau, "length": a.hints.guidance.length, "seconds": secs,
                   "out": a.out, "color": a.color})
        );
    } else {
        println!(
            "{} hints expanded over {:.1} % of the image (tau {}, L {}) in {:.1} ms -> {}",
            hints.count(),
            100.0 * coverage,
            a.hints.guidance.tau,
            a.hints.guidance.length,
            secs * 1e3,
            a.out.display()
        );
    }
    Ok(())
}
