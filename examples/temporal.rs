//! Steady video: the temporal prior (`inference/temporal.rs`) against frame-by-frame
//! inference on generated sequences with ground truth (generated scenes only: the data
//! policy keeps real scenes out of tuning).
//!
//! Three kinds of sequence: `pan` (the camera moves sideways: everything shifts by 0.03 px
//! per px of disparity per frame, slanted layers), `objects` (a still camera, the two nearest
//! layers moving by (3, 1) px per frame), `both`. For each, the scene's frames run through
//! the network frame by frame and with the previous frame's confident disparities as a weak
//! prior. Reported per mode: EPE over all pixels, EPE on the moving layers, and the flicker:
//! the mean frame-to-frame change of the signed error at the same surface point, over the
//! pixels of still layers visible in both frames (the generator knows where each point was).
//!
//!     cargo run --release --example temporal -- [--frames 6] [--size 160x320] [--seeds 2]
//!         [--weights guided|kitti2015] [--logit 12] [--stride 4] [--min-confidence 0.5] [--track 6]
//!         [--smoothing 0.8] [--gate 3] [--warm-start true] [--first-seed 0] [--hints 0]
//!         [--json F]
//!
//! `--hints P`: P % of each frame's ground-truth pixels as sensor hints (a new sample per
//! frame), in both modes: frame by frame with them alone, the stream with the previous
//! frame's hints added away from them (how the two combine: module `inference::temporal`).
//!
//! The flicker is also given per transition (frame 1 to 2, 2 to 3, ...; mean over the
//! scenes): the first shows what the warm start (`TemporalPrior::warm_start`) is for.

use guided_stereo::burn::prelude::*;
use guided_stereo::data::synthetic::{generate_sequence, SequenceMotion, SyntheticConfig};
use guided_stereo::guidance::SparseHints;
use guided_stereo::inference::confidence::DEFAULT_MEASURE;
use guided_stereo::inference::{HintGuidance, Stream, TemporalPrior};
use guided_stereo::{GuidanceConfig, PsmNetConfig, StereoModel, WeightsSource};

/// Per-mode sums over a sequence's frames.
#[derive(Default, Clone, Copy, serde::Serialize)]
struct Score {
    epe: f64,
    moving_epe: f64,
    flicker: f64,
    frames: usize,
    flicker_frames: usize,
    /// Flicker sums per transition index (0: frame 1 to 2), over the scenes.
    transitions: [f64; 16],
    /// Scenes that reached each transition.
    transition_counts: [usize; 16],
    moving_frames: usize,
    temporal_hints: f64,
}

fn arg<T: std::str::FromStr>(args: &[String], name: &str, default: T) -> T {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .map(|v| {
            v.parse()
                .unwrap_or_else(|_| panic!("{name}: bad value {v}"))
        })
        .unwrap_or(default)
}

fn main() -> guided_stereo::Result<()> {
    guided_stereo::device::configure_cpu_threads();
    let args: Vec<String> = std::env::args().collect();
    let frames: usize = arg(&args, "--frames", 6);
    let seeds: u64 = arg(&args, "--seeds", 2);
    // Scenes 9000 + first-seed .. : a later range checks settings chosen on the first ones.
    let first_seed: u64 = arg(&args, "--first-seed", 0);
    let size: String = arg(&args, "--size", "160x320".to_string());
    let (h, w) = size
        .split_once('x')
        .map(|(a, b)| (a.parse().unwrap(), b.parse().unwrap()))
        .expect("--size HxW");
    let weights: String = arg(&args, "--weights", "guided".to_string());
    let hint_percent: f64 = arg(&args, "--hints", 0.0);
    let d = TemporalPrior::default();
    let prior = TemporalPrior {
        min_confidence: arg(&args, "--min-confidence", d.min_confidence),
        stride: arg(&args, "--stride", d.stride),
        logit: arg(&args, "--logit", d.logit),
        track_radius: arg(&args, "--track", d.track_radius),
        smoothing: arg(&args, "--smoothing", d.smoothing),
        gate: arg(&args, "--gate", d.gate),
        warm_start: arg(&args, "--warm-start", d.warm_start),
    };
    prior.validate()?;
    let json: Option<String> = args
        .iter()
        .position(|a| a == "--json")
        .and_then(|i| args.get(i + 1).cloned());
    let device = Device::flex();
    let source = match weights.as_str() {
        "guided" => WeightsSource::Guided,
        "kitti2015" => WeightsSource::Kitti2015,
        other => panic!("--weights {other}: guided or kitti2015"),
    };
    let model = StereoModel::load(&PsmNetConfig::new(), source, &device)?;
    let base = model.default_guidance(GuidanceConfig::new());
    let sensor = model.guidance(base.clone())?;
    let cfg = SyntheticConfig::video(w, h);
    let kinds = [
        (
            "pan",
            SequenceMotion {
                camera: 0.03,
                movers: 0,
                speed: (0.0, 0.0),
            },
        ),
        (
            "objects",
            SequenceMotion {
                camera: 0.0,
                movers: 2,
                speed: (3.0, 1.0),
            },
        ),
        ("both", SequenceMotion::PAN_AND_OBJECTS),
    ];
    let mut rows = Vec::new();
    for (kind, motion) in kinds {
        let mut scores = [Score::default(); 2];
        for seed in first_seed..first_seed + seeds {
            let seq = generate_sequence(&cfg, 9000 + seed, frames, motion);
            for (m, score) in scores.iter_mut().enumerate() {
                // Frame by frame (m = 0), or with the previous frame's prior (m = 1).
                let mut stream = Stream::new(&model, (m == 1).then_some((prior, &base)))?;
                let mut prev_err: Option<Vec<f32>> = None;
                for (t, f) in seq.iter().enumerate() {
                    let (l, r, gt) = (&f.pair.left, &f.pair.right, &f.pair.disparity);
                    let hints = (hint_percent > 0.0)
                        .then(|| {
                            SparseHints::sample_from_gt(
                                gt,
                                hint_percent / 100.0,
                                seed * 1000 + t as u64,
                            )
                        })
                        .transpose()?;
                    let user = hints.as_ref().map(|hints| HintGuidance {
                        hints,
                        guidance: &sensor,
                    });
                    let frame =
                        stream.next(&model, l, r, user, Some(DEFAULT_MEASURE), model.band)?;
                    let (disp, hints) = (frame.estimate.disparity, frame.temporal_hints);
                    let err: Vec<f32> =
                        disp.data.iter().zip(&gt.data).map(|(d, g)| d - g).collect();
                    score.epe += err.iter().map(|e| e.abs() as f64).sum::<f64>() / err.len() as f64;
                    score.frames += 1;
                    score.temporal_hints += hints.map_or(0.0, |n| n as f64);
                    let moving: Vec<f64> = err
                        .iter()
                        .zip(&f.moving)
                        .filter(|(_, &m)| m)
                        .map(|(e, _)| e.abs() as f64)
                        .collect();
                    if !moving.is_empty() {
                        score.moving_epe += moving.iter().sum::<f64>() / moving.len() as f64;
                        score.moving_frames += 1;
                    }
                    if let Some(pe) = &prev_err {
                        let (mut sum, mut n) = (0.0, 0usize);
                        for (i, p) in f.previous.iter().enumerate() {
                            if let (Some((px, py)), false) = (p, f.moving[i]) {
                                let j = py.round() as usize * w + px.round() as usize;
                                sum += (err[i] - pe[j]).abs() as f64;
                                n += 1;
                            }
                        }
                        if n > 0 {
                            score.flicker += sum / n as f64;
                            score.flicker_frames += 1;
                            // Transition t - 1 (frame t to t + 1, counted from 1).
                            if let (Some(f), Some(c)) = (
                                score.transitions.get_mut(t - 1),
                                score.transition_counts.get_mut(t - 1),
                            ) {
                                *f += sum / n as f64;
                                *c += 1;
                            }
                        }
                    }
                    prev_err = Some(err);
                }
            }
        }
        let mean = |s: &Score| {
            serde_json::json!({
                "epe": s.epe / s.frames as f64,
                "moving_epe": s.moving_epe / s.moving_frames.max(1) as f64,
                "flicker": s.flicker / s.flicker_frames.max(1) as f64,
                "temporal_hints_per_frame": s.temporal_hints / s.frames as f64,
                "flicker_per_transition": s.transitions.iter().zip(&s.transition_counts)
                    .take_while(|(_, &n)| n > 0).map(|(f, &n)| f / n as f64).collect::<Vec<_>>(),
            })
        };
        let (a, b) = (mean(&scores[0]), mean(&scores[1]));
        let per = |v: &serde_json::Value| {
            v["flicker_per_transition"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| format!("{:.3}", x.as_f64().unwrap()))
                .collect::<Vec<_>>()
                .join(" ")
        };
        println!(
            "{kind:8} frame-by-frame: EPE {:.4}  moving EPE {:.4}  flicker {:.4}   temporal: EPE {:.4}  moving EPE {:.4}  flicker {:.4} ({:.0} hints/frame)",
            a["epe"].as_f64().unwrap(),
            a["moving_epe"].as_f64().unwrap(),
            a["flicker"].as_f64().unwrap(),
            b["epe"].as_f64().unwrap(),
            b["moving_epe"].as_f64().unwrap(),
            b["flicker"].as_f64().unwrap(),
            b["temporal_hints_per_frame"].as_f64().unwrap(),
        );
        println!(
            "{:8} flicker per transition: frame by frame {}   temporal {}",
            "",
            per(&a),
            per(&b)
        );
        rows.push(
            serde_json::json!({"kind": kind, "motion": motion, "frame_by_frame": a, "temporal": b}),
        );
    }
    let out = serde_json::json!({"weights": weights, "prior": prior, "frames": frames, "seeds": seeds,
                                 "hint_percent": hint_percent,
                                 "size": [h, w], "scene": cfg, "rows": rows});
    if let Some(p) = json {
        std::fs::write(&p, format!("{out:#}\n")).expect("write --json");
    }
    Ok(())
}
