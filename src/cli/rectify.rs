//! `guided-stereo rectify`: a raw pair and its calibration -> the rectified pair (OpenCV's
//! stereoRectify + initUndistortRectifyMap + remap), its rectified calibration, and the
//! alignment check before and after.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use serde_json::json;

use crate::io::rig::{file_names, RigFile};
use crate::read_pair;
use crate::rectify::{check_alignment, Rectifier};

#[derive(Args)]
pub(crate) struct RectifyArgs {
    /// Left raw image.
    #[arg(long)]
    left: PathBuf,
    /// Right raw image.
    #[arg(long)]
    right: PathBuf,
    /// Calibration: OpenCV stereoCalibrate YAML/XML (K1 D1 K2 D2 R T), Kalibr camchain.yaml,
    /// ROS camera_info (both cameras), or a rectified format (the pair passes unchanged).
    /// Repeat it for a calibration in two files; they are read as one, in order.
    #[arg(long, required = true)]
    calib: Vec<PathBuf>,
    /// The rectified left image (8-bit PNG).
    #[arg(long)]
    out_left: PathBuf,
    /// The rectified right image (8-bit PNG).
    #[arg(long)]
    out_right: PathBuf,
    /// The rectified camera as guided-stereo JSON (focal_px, cx_left_px, cy_px, doffs_px,
    /// baseline in the calibration's unit, unit), which `--calib` of infer reads for the
    /// rectified pair.
    #[arg(long)]
    out_calib: Option<PathBuf>,
    /// Free scaling, as OpenCV's alpha: 0 keeps only pixels both raw images see (no black
    /// borders), 1 keeps every raw pixel; negative: the cameras' mean focal length.
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    alpha: f64,
    /// Disparities searched by the alignment check (pixels).
    #[arg(long, default_value_t = 192)]
    max_disp: usize,
    /// Print one JSON object on stdout: R1 R2 P1 P2 Q, the rectified camera, the check.
    #[arg(long)]
    json: bool,
}

pub(crate) fn rectify(a: RectifyArgs) -> Result<()> {
    let rig = RigFile::read(&a.calib)?;
    let (l, r) = read_pair(&a.left, &a.right)?;
    let rc = Rectifier::new(&rig, l.width, l.height, a.alpha)
        .map_err(|m| anyhow::anyhow!("{}: {m}", file_names(&a.calib)))?;
    let before = check_alignment(&l, &r, a.max_disp);
    let (lr, rr) = rc.rectify(&l, &r)?;
    let after = check_alignment(&lr, &rr, a.max_disp);
    lr.write_png(&a.out_left)?;
    rr.write_png(&a.out_right)?;
    if let Some(p) = &a.out_calib {
        let c = rc.calibration;
        let v = json!({"focal_px": c.focal, "cx_left_px": c.cx, "cy_px": c.cy,
                       "doffs_px": c.doffs, "baseline": c.baseline, "unit": c.unit});
        crate::io::atomic::write_atomic(p, format!("{v:#}\n").as_bytes())
            .with_context(|| format!("{}: cannot write", p.display()))?;
    }
    if let Some(w) = after.warning() {
        eprintln!("warning: after rectification: {w}");
    }
    if a.json {
        println!(
            "{}",
            json!({"left": a.left, "right": a.right, "width": l.width, "height": l.height,
                   "rectification": rc.summary(), "check_before": before, "check_after": after,
                   "written": [a.out_left, a.out_right], "calib_written": a.out_calib})
        );
    } else {
        let v = |x: Option<f64>| x.map_or("n/a".into(), |v| format!("{v:.2} px"));
        println!(
            "{}x{} rectified ({}): focal {:.3} px, baseline {:.6}{}, vertical misalignment {} \
             ({} matches) -> {} ({} matches) -> {}, {}",
            l.width,
            l.height,
            rc.source,
            rc.calibration.focal,
            rc.calibration.baseline,
            rc.calibration
                .unit
                .map(|u| format!(" {u}"))
                .unwrap_or_default(),
            v(before.vertical_px),
            before.matches,
            v(after.vertical_px),
            after.matches,
            a.out_left.display(),
            a.out_right.display()
        );
    }
    Ok(())
}
